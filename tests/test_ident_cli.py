"""``mavtune identify`` by its entry point (and once as a child process): one JSON object on stdout, one-line errors,
plots, strict."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from identification import PlantModel
from testkit.cli_runs import run_main
from testkit.closedloop import RIG_B0, RIG_L, RIG_PID, simulate

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, stdin=None, timeout=120):
    # the command's own entry point in this process (see testkit.cli_runs.run_main); the child process
    # is exercised by test_identify_as_a_child_process below
    proc = run_main(args, stdin=stdin, cwd=ROOT)
    return proc.returncode, proc.stdout, proc.stderr


def test_identify_as_a_child_process(rig_csv):
    proc = subprocess.run([sys.executable, "-m", "cli", "identify", str(rig_csv), "--json"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)  # stdout is exactly one JSON object


@pytest.fixture(scope="module")
def rig_csv(tmp_path_factory):
    data = simulate(RIG_B0, RIG_L, t_end=40.0, noise_std=math.radians(0.02), bias=0.2, pid=RIG_PID, seed=21)
    path = tmp_path_factory.mktemp("cli") / "rig.csv"
    rows = np.column_stack([data.t, data.u, data.y, data.r])
    np.savetxt(path, rows, delimiter=",", header="t,u,y,r", comments="", fmt="%.17g")
    return path


def test_identify_json(rig_csv):
    code, out, err = _run("identify", str(rig_csv), "--json")
    assert code == 0, err
    result = json.loads(out)  # exactly one JSON object on stdout
    roll = result["axes"]["roll"]
    for key in ("b0", "L", "b0_ci", "L_ci", "fit_r2", "structure", "warnings"):
        assert key in roll
    np.testing.assert_allclose(roll["b0"], RIG_B0, rtol=0.03)  # issue tolerance
    np.testing.assert_allclose(roll["L"], RIG_L, atol=0.010)
    assert roll["b0_ci"][0] < roll["b0"] < roll["b0_ci"][1]
    model = PlantModel.from_dict(roll)
    assert model.structure.value == "di" and model.b0 == roll["b0"]
    assert "identify roll" in err  # progress on stderr


def test_identify_pipes_into_design(rig_csv):
    code, out, err = _run("identify", str(rig_csv), "--json")
    assert code == 0, err
    code, design_out, err = _run("design", "--model-file", "-", "--settling", "3", "--json", stdin=out)
    assert code == 0, err
    design = json.loads(design_out)
    assert design["Kp"] > 0 and design["Ti"] > 0


def test_identify_window_structure_and_plot(rig_csv, tmp_path):
    png = tmp_path / "fit.png"
    code, out, err = _run("identify", str(rig_csv), "--window", "0.5:20.5", "--structure", "auto", "--plot", str(png), "--json")
    assert code == 0, err
    roll = json.loads(out)["axes"]["roll"]
    assert roll["window"] == [0.5, 20.5]
    assert roll["extra"]["structure_choice"] == "di" and "BIC" in roll["extra"]["reason"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_strict_fails_on_a_warning(rig_csv):
    # Delay search capped below the true 0.12 s: a warning, and with --strict a non-zero exit.
    code, out, _ = _run("identify", str(rig_csv), "--delay-max", "0.08", "--json")
    assert code == 0 and any("search bound" in w for w in json.loads(out)["axes"]["roll"]["warnings"])
    code, out, err = _run("identify", str(rig_csv), "--delay-max", "0.08", "--strict", "--json")
    assert code != 0 and out == ""
    lines = err.strip().splitlines()  # progress lines, then the one-line error last
    assert lines[-1].startswith("mavtune identify: error:") and "search bound" in lines[-1]
    assert sum("error" in line for line in lines) == 1 and "Traceback" not in err


@pytest.mark.parametrize(
    "content, args, match",
    [
        (b"", (), "empty"),
        (b"a,b\n1,2\n3,4\n", (), "missing column"),
        (bytes(range(256)) * 8, (), "not a recognised log format"),
        (b"\x89MCAP0\r\n" + b"\x01" * 50, (), "MCAP"),
        (b"t,u,y\n0,1,0\n0.01,1,0\n", ("--window", "5:1"), "window"),
        (b"t,u,y\n0,1,0\n0.01,1,0\n", ("--plot", "x.pdf"), "png"),
    ],
)
def test_bad_input_is_one_line(tmp_path, content, args, match):
    path = tmp_path / "bad.log"
    path.write_bytes(content)
    code, out, err = _run("identify", str(path), "--json", *args)
    assert code != 0 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and match in lines[0] and "Traceback" not in err, err


def test_identify_open_loop_step_of_example2(tmp_path):
    """Issue 21's case: the paper's Example 2 ``1/(s+1)^4``, 160 s at 50 Hz, a unit step at 8 s, 0.5 % noise on y.
    ``--structure auto`` returned a double integrator with two phantom input changes; a plain least-squares fit
    reaches R^2 0.998 (FOPTD) and 0.9994 (SOPTD): the fit must come within 0.5 % of it, settle (positive gain,
    static gain 1 within 2 %), report no input change and its unmodelled-lag bound."""
    from testkit.openloop import step_test

    data = step_test([1.0], np.poly([-1.0] * 4), t_end=160.0, dt=0.02, t_step=8.0, seed=1)
    path = tmp_path / "ex2.csv"
    np.savetxt(path, np.column_stack([data.t, data.u, data.y]), delimiter=",", header="t,u,y", comments="", fmt="%.17g")
    common = ("--delay-max", "10", "--no-u-limit", "--json")
    code, out, err = _run("identify", str(path), "--structure", "auto", *common, timeout=600)
    assert code == 0, err
    roll = json.loads(out)["axes"]["roll"]
    assert roll["structure"] in ("foptd", "soptd"), roll["extra"]["reason"]
    assert roll["b0"] > 0 and roll["a0"] > 0 and abs(roll["b0"] / roll["a0"] - 1.0) < 0.02
    assert roll["disturbances"] == []
    assert roll["fit_r2"] >= 0.998 - 0.005
    assert roll["unmodelled"]["kind"] == "lag" and roll["unmodelled"]["tau"] is not None
    # the box `design --robust` holds: each interval with the other parameters held, about the fit, within its own
    box = roll["extra"]["box_ci"]
    assert box["b0"][0] < roll["b0"] < box["b0"][1] and box["L"][0] <= roll["L"] < box["L"][1]
    assert box["b0"][1] - box["b0"][0] <= 1.01 * (roll["b0_ci"][1] - roll["b0_ci"][0])
    code, out, err = _run("identify", str(path), "--structure", "foptd", "--disturbances", "0", *common, timeout=600)
    assert code == 0, err
    roll = json.loads(out)["axes"]["roll"]
    assert roll["fit_r2"] >= 0.998 - 0.005 and roll["b0"] > 0  # was R^2 0.67
    assert roll["unmodelled"]["significant"] and roll["unmodelled"]["tau"] > 0.05  # an FOPTD of a 4th-order process
    # the contract with tuning: the design holds its Ms over the weight W = tau_u s/(tau_u s + 1) the file carries
    tau_u = roll["unmodelled"]["tau"]
    assert roll["unmodelled"]["weight"] == [[tau_u, 0.0], [tau_u, 1.0]] and "unmodelled" not in roll["extra"]
    code, out, err = _run("design", "--model-file", "-", "--settling", "20", "--json", stdin=json.dumps(roll))
    assert code == 0, err
    held = json.loads(out)["optimization"]["unmodelled"]
    assert held["weight"] == [[tau_u, 0.0], [tau_u, 1.0]] and held["source"] == "model file", held
    # the lens: |G_ref/G| <= max(1, k) (the richer fit's lags only attenuate), held by the design as given
    assert roll["unmodelled"]["gain_max"] == max(1.0, roll["unmodelled"]["gain_ratio"]) == held["gain_max"], held
    assert held["phase_lag_max"] == roll["unmodelled"]["phase_lag_max"], held
