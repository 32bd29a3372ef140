"""Messages a new user meets: one correct, self-consistent message per case (issue 23).

Each test states the message it checks. The CLI runs as real processes (``python -m cli``,
or the batch runner of testkit.cli_runs where only the message is judged); the vehicle
cases run against the SITL process over UDP on loopback.
"""

from __future__ import annotations

import re
import time

import pytest

from assistant.evaluation import KeepCriteria, Measured, decide, ms_advice
from sitl.process import SitlProcess
from testkit.cli_runs import one_line_error_problems, run_cli, run_cli_batch
from testkit.faultproxy import free_udp_port
from testkit.zygote import run as cli_run

MODEL = ["--num", "0.1", "--den", "1", "0", "0", "--delay", "0.12"]  # paper Section VI hover axis


# --- advice never suggests what is already in force -------------------------------------------

@pytest.mark.parametrize("current, bound", [(1.4003, 1.4), (1.4049, 1.4), (1.81, 1.4), (2.5, 1.4), (2.5, 2.0),
                                            (1.2001, 1.2)])
def test_ms_advice_never_suggests_the_bound_in_force(current, bound):
    text = ms_advice(current, bound)
    shown = float(re.search(r"have Ms ([0-9.]+)", text).group(1))
    assert shown > bound, text  # the Ms printed is visibly above the bound it is said to be above
    suggested = re.search(r"--ms-max ([0-9.]+)", text)
    assert suggested and float(suggested.group(1)) > bound, text
    if "at that robustness" in text:
        assert float(suggested.group(1)) >= current, text  # a design at that bound may be as robust as the gains


def test_ms_advice_is_silent_when_the_gains_are_within_the_bound():
    assert ms_advice(1.39, 1.4) == "" and ms_advice(1.4, 1.4) == ""


# --- "kept" shows the tolerances it applied -----------------------------------------------------

def _m(IAE, IAE_d, TV_hold, overshoot=0.0, settling=3.0):
    return Measured(IAE=IAE, ITAE=1.0, RMSE=0.3, TV=10.0, IAE_d=IAE_d, overshoot_pct=overshoot, settling_s=settling,
                    TV_hold=TV_hold)


def test_kept_line_shows_the_tolerances_applied_when_tracking_and_effort_got_worse():
    # The README's roll row: set-point IAE 1.349 -> 1.544 (+14 %), TV_hold 11.9 -> 31.9 (x2.7), kept.
    d = decide(_m(1.349, 0.0865, 11.9), _m(1.544, 0.06021, 31.9), _m(1.5, 0.05994, None), KeepCriteria())
    assert d.decision == "kept"
    assert "set-point IAE 1.349 -> 1.544 rad·s (+14%, within +25%)" in d.reason, d.reason
    assert "effort TV_hold 11.9 -> 31.9 V/s (x2.7, within x4)" in d.reason, d.reason
    assert "IAE_d 0.0865 -> 0.06021 rad·s/V" in d.reason and "(limit 25%)" in d.reason, d.reason


def test_kept_on_the_shape_says_the_iae_was_beyond_and_which_tolerance_held():
    d = decide(_m(1.349, 0.0865, 11.9), _m(1.8, 0.06021, 20.0, overshoot=1.0, settling=3.1),
               _m(1.5, 0.05994, None, settling=3.0), KeepCriteria())
    assert d.decision == "kept"
    assert "(+33%, beyond +25%)" in d.reason and "shape within tolerance" in d.reason, d.reason
    assert "limit +5 points" in d.reason and "limit 3.75 s" in d.reason, d.reason


# --- the report names the same gain margins in its plot and its table ---------------------------

def test_bode_title_names_the_gain_margins_as_the_table_does():
    from assistant.report import bode_title
    from identification import PlantModel
    from tuning import PID2DOF
    from tuning.margins import loop_margins

    m = loop_margins(PlantModel.double_integrator(0.1, 0.12), PID2DOF(Kp=33.07, Ti=1.667, Td=0.6484, N=0.06655))
    title = bode_title("roll", {"PM_deg": m.pm_deg, "DM_s": m.dm_s, "GM_lower": m.gm_lower, "GM_upper": m.gm_upper,
                                "Ms": m.ms})
    # the table's cells: GM lower and GM upper with .3g
    assert f"GM lower {m.gm_lower:.3g}" in title and f"GM upper {m.gm_upper:.3g}" in title, title
    assert m.gm_lower < 1 < m.gm_upper


# --- design / evaluate --------------------------------------------------------------------------

def test_design_prints_one_peak_effort_with_its_unit():
    run = run_cli(["design", *MODEL, "--settling", "3"])
    assert run.returncode == 0, run.stderr[-1500:]
    assert run.stdout.count("peak effort") == 1, run.stdout
    assert re.search(r"peak effort=[0-9.]+ V \(step 1\)", run.stdout), run.stdout


@pytest.fixture(scope="module")
def batched(tmp_path_factory):
    """The option cases judged by their message only, in one batch (imports paid once)."""
    dead = f"udpout:127.0.0.1:{free_udp_port()}"
    cases = {
        "amplitude": ["tune", "--connect", dead, "--connect-timeout", "0.5", "--amplitude-deg", "1000", "--json"],
        "num-huge": ["design", "--num", "1e300", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3", "--json"],
        "num-tiny": ["design", "--num", "1e-300", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3", "--json"],
        "evaluate-huge": ["evaluate", "--num", "1e300", "--den", "1", "0", "0", "--pid", "Kp=1,Ti=1", "--json"],
        "warm-up": ["tune", "--connect", dead, "--connect-timeout", "0.5", "--json"],  # imports pymavlink
        "no-heartbeat": ["tune", "--connect", dead, "--connect-timeout", "3", "--json"],
    }
    runs = run_cli_batch(list(cases.values()), workers=1, cwd=tmp_path_factory.mktemp("messages"))
    return dict(zip(cases, runs))


def test_amplitude_beyond_the_envelope_is_refused_in_degrees(batched):
    run = batched["amplitude"]
    assert not one_line_error_problems(run), run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert "--amplitude-deg" in last and "1000 deg" in last and "20 deg" in last and "rad" not in last, last


@pytest.mark.parametrize("case, value", [("num-huge", "1e+300"), ("num-tiny", "1e-300"), ("evaluate-huge", "1e+300")])
def test_a_plant_gain_out_of_range_is_refused_with_the_range(batched, case, value):
    run = batched[case]
    assert not one_line_error_problems(run), run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert f"b0 = {value}" in last and "1e-06..1e+06" in last and "--num" in last, last


def test_no_heartbeat_is_said_after_the_time_it_names(batched):
    """"no heartbeat within 3 s" arrives after 3 s, not after two waits (the profile's and the session's)."""
    run = batched["no-heartbeat"]
    assert not one_line_error_problems(run), run.stderr
    assert "within 3 s" in run.stderr, run.stderr
    assert 3.0 <= run.wall_s < 3.0 + 2.5, run.wall_s  # one wait; 2.5 s for a busy machine (two waits: >= 6 s)


# --- against the SITL: an unknown parameter, a wrong profile --------------------------------------

@pytest.fixture(scope="module")
def sitl():
    with SitlProcess(["--speed", "10", "--no-log"]) as sim:
        yield sim


def _timed(args):
    t0 = time.monotonic()
    run = cli_run([*args], timeout=120)
    return run, time.monotonic() - t0


def test_an_unknown_parameter_is_named_at_once(sitl):
    url = f"udpout:127.0.0.1:{sitl.port}"
    known, known_s = _timed(["params", "get", "HOV_RLL_KP", "--connect", url])
    assert known.returncode == 0, known.stderr
    run, wall = _timed(["params", "get", "HOV_RLL_KPP", "--connect", url])
    assert run.returncode == 2 and not run.stdout, run.stderr
    assert "no such parameter on the vehicle: HOV_RLL_KPP (did you mean HOV_RLL_KP" in run.stderr, run.stderr
    # one 1 s wait and the 24-parameter list, not 10 growing retries (26 s)
    assert wall < known_s + 6.0, (wall, known_s)
    refused, _ = _timed(["params", "set", "NOPE=3", "--connect", url])
    assert refused.returncode == 2 and "no such parameter on the vehicle: NOPE" in refused.stderr, refused.stderr


def test_a_wrong_vehicle_profile_is_named_before_anything_runs(sitl, tmp_path):
    run, wall = _timed(["tune", "--connect", f"udpout:127.0.0.1:{sitl.port}", "--vehicle", "arducopter", "--yes",
                        "--json", "--log-dir", str(tmp_path)])
    assert run.returncode == 2 and not run.stdout, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert "--vehicle arducopter" in last and "is hover" in last and "--vehicle hover or auto" in last, last
    assert "511" not in run.stderr
    assert not list(tmp_path.iterdir())  # nothing backed up, logged or changed


# --- --help says what the command does ------------------------------------------------------------

def test_help_texts_match_their_commands():
    params = run_cli(["params", "--help"])
    assert "HOV_" in params.stdout and "ATC_" in params.stdout, params.stdout
    demo = run_cli(["demo", "--help"])
    assert demo.returncode == 0 and "--vehicle" not in demo.stdout and "--no-fly" not in demo.stdout, demo.stdout
    tune = run_cli(["tune", "--help"])
    assert "--vehicle" in tune.stdout and "--restore-budget" in tune.stdout, tune.stdout
    sitl = run_cli(["sitl", "--help"])
    assert sitl.returncode == 0 and sitl.stdout.startswith("usage: mavtune sitl "), sitl.stdout[:200]
