"""End to end: ``mavtune tune`` / ``demo`` / ``analyze`` as processes against the SITL process over UDP.

The SITL is started here as a user would in another terminal (``python -m
sitl --link udpin:127.0.0.1:0 --speed 10``); the assistant is the installed
CLI (``python -m cli``). Parameters are read back over MAVLink
with the assistant's own link after each run.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import time
from pathlib import Path

import pytest

from assistant.link import Link
from assistant.params import ParamClient
from assistant.vehicles.hover import HoverProfile
from contract import AXES, hover_param_names
from sitl.process import SitlProcess
from testkit.zygote import CliProcess
from testkit.zygote import run as cli_run

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = {  # sitl/param_table.py DEFAULT_GAINS, as PID2DOF fields
    "roll": {"Kp": 30.0, "Ti": 4.0, "Td": 0.8, "beta": 1.0, "gamma": 0.0, "N": 0.05, "alpha": 0.0, "tau": 0.0},
    "pitch": {"Kp": 30.0, "Ti": 4.0, "Td": 0.8, "beta": 1.0, "gamma": 0.0, "N": 0.05, "alpha": 0.0, "tau": 0.0},
}


def _cli(*args):
    return [str(a) for a in args]


def _env():
    return dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")


def _read_gains(port):
    with Link(f"udpout:127.0.0.1:{port}") as link:
        link.wait_vehicle(5.0)
        return ParamClient(link).get_many(hover_param_names(AXES))


def _default_params(sim_port):
    values = _read_gains(sim_port)
    return values


def _check_tune_json(out, log_dir):
    assert out["state"] == "done", out.get("abort_reason")
    kept = 0
    for axis in AXES:
        o = out["axes"][axis]
        for key in ("model", "design", "before", "after", "decision"):
            assert key in o, (axis, key)
        assert o["model"]["fit_r2"] > 0.95, o["model"]
        decision = o["decision"]["decision"]
        # skipped only when the design itself predicts no gain (then pushing it would only be reverted)
        assert decision in ("kept", "reverted") or (
            decision == "skipped" and "predicts no improvement" in o["decision"]["reason"]), o["decision"]
        if decision == "kept":
            kept += 1
            before, after, predicted = o["before"]["IAE_d"], o["after"]["IAE_d"], o["predicted"]["IAE_d"]
            assert after < before, (axis, before, after)
            # issue 5 "done when": within 25 % of the design's prediction
            assert abs(after - predicted) <= 0.25 * predicted, (axis, after, predicted)
    assert kept >= 1
    for key in ("log", "backup", "report"):
        assert Path(out[key]).is_file(), key
        assert Path(out[key]).parent == Path(log_dir)
    # docs/architecture.md budget: the tests of a full 3-axis tune incl. re-test fit in 30 s of vehicle time
    assert out["vehicle_test_s"] <= 30.0, out["vehicle_test_s"]
    return kept


# The tunes run against a logging SITL: their test data come from its downloaded log, which a loaded
# machine cannot lose (from 100 Hz telemetry a busy CI lost samples and the axes were skipped).
def _tune(port, log_dir, *extra, timeout=200):
    run = cli_run(_cli("tune", "--connect", f"udpout:127.0.0.1:{port}", "--json", "--log-dir", log_dir, *extra), timeout=timeout, env=_env(), cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    return run, json.loads(run.stdout)  # exactly one JSON object on stdout


@pytest.fixture(scope="module")
def two_tunes(tmp_path_factory):
    """Two full 3-axis tunes in a row against one SITL, the first with the default (robust) design
    and its report, the second (design not under test: --no-robust) from where the first left the rig.
    The tests below only read these results."""
    dirs = [tmp_path_factory.mktemp(f"run{k}") for k in range(2)]
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path_factory.mktemp("sitl"))]) as sim:
        before = _read_gains(sim.port)
        first = _tune(sim.port, dirs[0], "--yes")
        after_first = _read_gains(sim.port)
        second = _tune(sim.port, dirs[1], "--yes", "--no-report", "--no-robust")
        after_second = _read_gains(sim.port)
    return {"dirs": dirs, "before": before, "runs": [first[0], second[0]], "outs": [first[1], second[1]],
            "after": [after_first, after_second]}


def test_tune_against_a_sitl_started_by_hand(two_tunes):
    out, before, after = two_tunes["outs"][0], two_tunes["before"], two_tunes["after"][0]
    _check_tune_json(out, two_tunes["dirs"][0])
    # the report has, per axis, the step responses, the model fit and the loop Bode plot
    report = Path(out["report"]).read_text()
    # (the T trade-off only for a design that searched T: the paper method; ude-opt has none)
    assert report.count("data:image/png;base64,") == sum(3 + bool(out["axes"][a]["design"].get("search"))
                                                         for a in AXES)
    assert all(f"<h2>{axis}</h2>" in report for axis in AXES)
    # one name per margin: the table's columns are the Bode titles' (assistant.report.bode_title)
    assert report.count("<th>GM lower</th>") == len(AXES) and report.count("<th>GM upper</th>") == len(AXES)
    assert "TV_hold (V/s)" in report and "predicted without sensor noise" in report  # measured TV >> predicted, said why
    # every axis holds what the session decided: the design when kept, the original when reverted
    for axis in AXES:
        o = out["axes"][axis]
        want = o["design"] if o["decision"]["decision"] == "kept" else o["original"]
        pushed = HoverProfile().gains_to_params(axis, {k: want[k] for k in DEFAULTS["roll"]})
        for name, value in pushed.items():
            assert after[name] == pytest.approx(value, rel=1e-6), name  # float32 storage
    assert before != after
    # the backup holds the gains from before the tune
    backup = json.loads(Path(out["backup"]).read_text())["params"]
    assert backup == before


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    """One dry run of roll and pitch (design not under test: --no-robust; pitch with an Ms bound of its own); its log
    is analyzed below."""
    log_dir = tmp_path_factory.mktemp("dry")
    with SitlProcess(["--speed", "10", "--log-dir", str(log_dir / "sitl")]) as sim:
        before = _read_gains(sim.port)
        run, out = _tune(sim.port, log_dir, "--dry-run", "--axes", "roll,pitch", "--no-report", "--no-robust",
                         "--ms-max", "pitch=1.6")
        after = _read_gains(sim.port)
    return {"log_dir": log_dir, "before": before, "after": after, "out": out}


def test_dry_run_changes_nothing(dry_run):
    out = dry_run["out"]
    for axis in ("roll", "pitch"):
        assert out["axes"][axis]["decision"]["decision"] == "dry-run"
        assert out["axes"][axis]["design"]["Kp"] > 0
    assert dry_run["after"] == dry_run["before"]


def test_an_axis_bound_of_its_own_is_its_design_and_gate_rule(dry_run):
    from tuning.search import margins_of_ms

    axes = dry_run["out"]["axes"]
    roll, pitch = axes["roll"]["constraints"], axes["pitch"]["constraints"]
    assert roll["ms_max"] == 1.4 and pitch["ms_max"] == 1.6  # the default for roll, pitch's own
    # the floors the Ms implies come with it (the hover's PM 30 deg and GM 2 lowered to Ms 1.6's; roll's kept)
    pm, gm = margins_of_ms(1.6)
    assert pitch["pm_min_deg"] == pytest.approx(min(30.0, pm)) and pitch["gm_min"] == pytest.approx(min(2.0, gm))
    assert roll["pm_min_deg"] == 30.0 and roll["gm_min"] == 2.0
    # each design keeps its own bound (the design's own tolerance, 2e-3) and the gate checked that one
    assert axes["roll"]["design"]["Ms"] <= 1.4 * 1.002 and axes["pitch"]["design"]["Ms"] <= 1.6 * 1.002
    assert axes["pitch"]["design"]["Ms"] > 1.4 * 1.002  # it used the room: the bound reached the design
    assert not axes["pitch"]["gate"], axes["pitch"]["gate"]


def _start_tune(port, log_dir, *extra, report=False):
    # The zygote's child gets Python's Ctrl-C handler whatever this process inherited (a background job
    # of a non-interactive shell, `bash -c 'pytest &'`, starts with SIGINT ignored), as from a terminal.
    return CliProcess(_cli("tune", "--connect", f"udpout:127.0.0.1:{port}", "--yes", "--json",
                           *(() if report else ("--no-report",)), "--log-dir", log_dir, *extra), env=_env(), cwd=ROOT)


def _wait_for_phase(proc, phase, timeout=120.0):
    """Read the tune's stderr (raw fd, so communicate() later loses nothing) until a line names ``phase``."""
    text = ""
    deadline = time.monotonic() + timeout
    fd = proc.stderr.fileno()
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while time.monotonic() < deadline and proc.poll() is None:
            if not sel.select(0.05):
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            text += chunk.decode("utf-8", errors="replace")
            if any(line.rstrip().endswith(f": {phase}") for line in text.splitlines()):
                return text
    raise AssertionError(f"phase {phase!r} not reached: {text[-800:]}")


def test_sigint_during_retest_restores_the_original_gains(tmp_path):
    # At --speed 4 the roll re-test lasts about 4 s of wall clock after its phase line: the signal,
    # sent on that line, lands inside it even when this process is descheduled for seconds.
    with SitlProcess(["--speed", "4", "--no-log"]) as sim:
        original = _read_gains(sim.port)
        proc = _start_tune(sim.port, tmp_path, "--axes", "roll", "--no-robust")
        try:
            _wait_for_phase(proc, "re-test")  # the tuned gains are on the vehicle now
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode != 0
        assert "Traceback" not in err
        assert "original gains restored" in err, err[-2000:]
        doc = json.loads(out)
        assert doc["state"] == "aborted" and "interrupted" in doc["abort_reason"] and doc["restored"] is True
        assert _read_gains(sim.port) == original  # read back over MAVLink: every gain as before


def test_sitl_killed_mid_tune_gives_a_clean_error(tmp_path):
    # A logging SITL: the test data come from its log, which a loaded machine cannot lose (from
    # telemetry the axis could be skipped, and nothing pushed to meet the dead link). A dead vehicle
    # can only exhaust the restore budget: 5 s of it tell as much as the default 40.
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path / "sitl")]) as sim:
        proc = _start_tune(sim.port, tmp_path, "--axes", "roll", "--restore-budget", "5")
        try:
            # design takes seconds of wall time: killing the vehicle then makes the push meet a dead link
            _wait_for_phase(proc, "design")
            sim.proc.send_signal(signal.SIGKILL)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode not in (0, None) and proc.returncode > 0
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert len(lines) == 1, err[-2000:]
    assert "heartbeat" in lines[0] or "link" in lines[0], lines[0]
    # the vehicle is gone, so nothing could be restored and the message says so
    assert "NOT RESTORED" in lines[0] or "restored" in lines[0]
    doc = json.loads(out)
    assert doc["state"] == "aborted"


def test_demo_tunes_the_three_axes(tmp_path):
    # the default (robust) design is under test in two_tunes; here the command is
    run = cli_run(_cli("demo", "--json", "--no-robust", "--log-dir", tmp_path),
                         timeout=200, env=_env(), cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout)
    _check_tune_json(out, tmp_path)
    assert out["simulator"]["links"][0].startswith("udpin:127.0.0.1:")
    assert Path(out["simulator"]["log"]).is_file()  # the simulator's own log, closed cleanly


def test_analyze_the_example_log_needs_no_vehicle(tmp_path):
    example = ROOT / "logs" / "example-hover.mcap"
    assert example.is_file(), "logs/example-hover.mcap is committed (python -m sitl.example writes it)"
    run = cli_run(_cli("analyze", example, "--json", "--no-robust", "--log-dir", tmp_path),
                         timeout=120, env=_env(), cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout)
    assert Path(out["report"]).is_file()
    # the example log steps roll and pitch only: those identify and get a design; yaw is reported unidentified
    identified = [a for a, o in out["axes"].items() if "error" not in o]
    assert {"roll", "pitch"} <= set(identified), out
    assert "not identified" in out["axes"]["yaw"]["error"]
    for axis in identified:
        o = out["axes"][axis]
        # the SITL's roll/pitch are calibrated to 0.1/s^2 e^{-0.12 s} (sitl tests): within 15 %
        if axis in ("roll", "pitch"):
            assert o["model"]["b0"] == pytest.approx(0.1, rel=0.15)
        assert o["design"]["Kp"] > 0 and o["tests"], o


def _run_json(*args, timeout=120):
    run = cli_run(_cli(*args, "--json"), timeout=timeout, env=_env(), cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout)


def test_params_cli_backup_set_restore(tmp_path):
    with SitlProcess(["--speed", "10", "--no-log"]) as sim:
        url = f"udpout:127.0.0.1:{sim.port}"
        backup = tmp_path / "b.json"
        saved = _run_json("params", "backup", "--file", backup, "--connect", url)["params"]
        assert len(saved) == 24 and Path(backup).is_file()
        assert _run_json("params", "set", "HOV_RLL_KP=55", "HOV_YAW_TI=3", "--connect", url)["params"] == {
            "HOV_RLL_KP": 55.0, "HOV_YAW_TI": 3.0}
        refused = cli_run(_cli("params", "set", "HOV_RLL_KP=5000", "--connect", url), timeout=60, env=_env(), cwd=ROOT)
        assert refused.returncode == 2 and "HOV_RLL_KP" in refused.stderr and not refused.stdout
        _run_json("params", "restore", "--file", backup, "--connect", url)
        assert _read_gains(sim.port) == saved


def test_analyze_reads_the_log_of_a_dry_run(dry_run, tmp_path):
    tune = dry_run["out"]
    out = _run_json("analyze", tune["log"], "--no-report", "--no-robust", "--log-dir", tmp_path)
    for axis in ("roll", "pitch"):
        online, offline = tune["axes"][axis]["model"], out["axes"][axis]["model"]
        # the same samples (the session's own MCAP): b0 within 5 %, L within 0.02 s (different fit windows)
        assert offline["b0"] == pytest.approx(online["b0"], rel=0.05)
        assert offline["L"] == pytest.approx(online["L"], abs=0.02)
        (test,) = [x for x in out["axes"][axis]["tests"] if x["t_dist"] is not None]
        # the test found in the log scores like the session measured it: IAE_d within 5 %
        # (the session cuts its window to the plan; the log's window runs to the set-point change)
        assert test["IAE_d"] == pytest.approx(tune["axes"][axis]["before"]["IAE_d"], rel=0.05)


def test_two_tunes_in_a_row_against_one_running_sitl(two_tunes):
    """After the first tune disarms, the rig rests on its stops (roll/pitch -0.65 rad) and yaw is
    wherever it drifted: the second tune must level it, step relative to where it is, and complete."""
    outs, after = two_tunes["outs"], two_tunes["after"][1]
    for out in outs:
        assert out["state"] == "done", out["abort_reason"]
    # the second tune started from the first one's result
    for axis in AXES:
        first, second = outs[0]["axes"][axis], outs[1]["axes"][axis]
        assert second["original"] == pytest.approx(
            first["gains"] if first["decision"]["decision"] == "kept" else first["original"], rel=1e-6)
        want = second["gains"] if second["decision"]["decision"] == "kept" else second["original"]
        for name, value in HoverProfile().gains_to_params(axis, want).items():
            assert after[name] == pytest.approx(value, rel=1e-6), name
        assert second["on_vehicle"] in ("designed", "original")
    # the identified models agree: the second test was a test of the same rig, not of a rig on its stops
    for axis in AXES:
        b0 = [o["axes"][axis]["model"]["b0"] for o in outs]
        assert b0[1] == pytest.approx(b0[0], rel=0.15), (axis, b0)  # 15 %: two tests under different gains


def test_sigint_while_the_report_is_written_says_which_gains_are_on(tmp_path):
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path / "sitl")]) as sim:
        proc = _start_tune(sim.port, tmp_path, "--axes", "roll", "--no-robust", report=True)
        try:
            _wait_for_phase(proc, "report")
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        after = _read_gains(sim.port)
    assert "Traceback" not in err
    doc = json.loads(out)
    assert doc["state"] == "done"
    # The signal goes on the phase line, before the report imports matplotlib and draws four
    # plots (seconds of CPU): it lands inside the report, and the summary must say so.
    assert "interrupted" in doc, ("the signal missed the report", err[-1500:])
    assert proc.returncode == 130
    assert "report" in doc["interrupted"] and "on the vehicle: roll:" in err
    assert doc.get("report") is None
    o = doc["axes"]["roll"]
    held = o["gains"] if o["decision"]["decision"] == "kept" else o["original"]
    assert doc["on_vehicle"]["roll"] == ("designed" if o["decision"]["decision"] == "kept" else "original")
    for name, value in HoverProfile().gains_to_params("roll", held).items():
        assert after[name] == pytest.approx(value, rel=1e-6), name


def test_without_a_terminal_nothing_is_pushed_and_the_summary_says_why(tmp_path):
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path / "sitl")]) as sim:
        before = _read_gains(sim.port)
        run = cli_run(_cli("tune", "--connect", f"udpout:127.0.0.1:{sim.port}", "--json", "--axes", "roll",
                                  "--no-robust", "--no-report", "--log-dir", tmp_path),
                             timeout=200, env=_env(), cwd=ROOT)
        assert run.returncode == 0, run.stderr[-3000:]
        out = json.loads(run.stdout)
        assert _read_gains(sim.port) == before
    d = out["axes"]["roll"]["decision"]
    assert d["decision"] == "not-asked" and "not a terminal" in d["reason"] and "declined" not in d["reason"]
    # what would have been asked: old -> new, the predicted change and the margins
    assert "Kp 30 ->" in run.stderr and "predicted IAE_d" in run.stderr and "margins PM" in run.stderr
    assert out["on_vehicle"] == {"roll": "original"}
