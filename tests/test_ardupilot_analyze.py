"""``mavtune analyze`` of a real ArduCopter DataFlash log: rate loops identified, ATC_* proposed.

The log (shared/data/ardupilot-sitl, found beside the repository) was flown on the SITL quad with
the default gains; its README gives the rate plant identified from RATE.ROut -> RATE.R:
b0 ≈ 311 per unit output (rad/s², as the body rate is converted to rad/s), a0 ≈ 2.1 /s, L ≈ 12 ms.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from assistant.ardupilot_model import check_ranges
from testkit.cli_runs import run_main
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT.parent / "shared" / "data" / "ardupilot-sitl" / "copter-steps-trim.BIN"
pytestmark = pytest.mark.skipif(not BIN.is_file(), reason=f"ArduPilot DataFlash log not found at {BIN}")


@pytest.fixture(scope="module")
def proposal():
    from assistant.vehicles.arducopter.analysis import propose_atc

    return propose_atc(BIN)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_rate_plant_as_documented(proposal, axis):
    m = proposal[axis]["model"]
    assert m["fit_r2"] > 0.99
    assert abs(m["b0"] - 311.0) < 0.05 * 311.0  # 5 %
    assert abs(m["a0"] - 2.1) < 0.5
    assert abs(m["L"] - 0.012) < 0.003  # 400 Hz samples: the delay to within about one period


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_proposal_in_range_with_margins(proposal, axis):
    o = proposal[axis]
    assert check_ranges(o["proposed"]) == [] and o["problems"] == []
    # the gate of `mavtune tune` on the loop the firmware would run
    assert o["margins_proposed"]["PM_deg"] >= 30 and o["margins_proposed"]["DM_s"] >= 0.005
    # the log's own gains: angle-loop integral I*ATC_ANG_P = 0.61 /s; the proposal's is larger
    ax = "RLL" if axis == "roll" else "PIT"
    p, c = o["proposed"], o["current"]
    assert p[f"ATC_RAT_{ax}_I"] * p[f"ATC_ANG_{ax}_P"] > c[f"ATC_RAT_{ax}_I"] * c[f"ATC_ANG_{ax}_P"]


# --- `mavtune analyze` agrees with itself (issue 20), on the full .BIN and the .tlog of the same flight --------
DATA = ROOT.parent / "shared" / "data" / "ardupilot-sitl"
FULL_BIN, TLOG = DATA / "copter-steps.BIN", DATA / "copter-steps.tlog"
ARMED_AT = 42.95  # the README's timeline: armed (GUIDED), boot time s
_HOVER_FIELDS = ("Kp", "Ti", "Td")


def _analyze(log: Path, tmp: Path) -> tuple[dict, str, str]:
    """The JSON, the text and the HTML report of one log (two runs of the CLI, as a user would: the JSON
    one a child process, the text one the command's entry point in this process, its imports paid)."""
    if not log.is_file():
        pytest.skip(f"{log.name} not found at {log}")
    args = ["analyze", str(log), "--log-dir", str(tmp)]
    proc = cli_run([*args, "--json"],
                          timeout=240, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-1500:]
    text = run_main(args, cwd=ROOT)
    assert text.returncode == 0, text.stderr[-1500:]
    out = json.loads(proc.stdout)
    return out, text.stdout, Path(out["report"]).read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def full_bin(tmp_path_factory):
    return _analyze(FULL_BIN, tmp_path_factory.mktemp("bin"))


@pytest.fixture(scope="module")
def tlog(tmp_path_factory):
    return _analyze(TLOG, tmp_path_factory.mktemp("tlog"))


def test_bin_one_proposal_alike_in_text_json_and_report(full_bin):
    out, text, page = full_bin
    assert out["vehicle"] == "arducopter"
    proposed = {a: o["proposed"] for a, o in out["arducopter"].items() if isinstance(o, dict) and o.get("proposed")}
    assert set(proposed) == {"roll", "pitch"}
    for axis, o in out["axes"].items():  # the per-axis entries point at it: no second (hover-format) proposal
        assert "design" not in o, (axis, o.get("design"))
        assert not any(f"{k}=" in line for line in text.splitlines() if line.startswith(f"{axis}:") for k in _HOVER_FIELDS)
    for axis, params in proposed.items():
        line = next(ln for ln in text.splitlines() if ln.startswith(f"arducopter {axis}: "))
        for name, value in params.items():  # the same values at the text's precision, in the text and the report
            assert f"{name}={value:.4g}" in line, (name, line)
            assert re.search(rf"<tr><td>{name}</td><td>[^<]*</td><td>{re.escape(format(value, '.4g'))}</td></tr>", page), name
    assert "proposed nothing" not in text and "proposed nothing" not in page
    yaw = next(ln for ln in text.splitlines() if ln.startswith("yaw:"))
    assert "no arducopter proposal" in yaw  # says why, where the JSON does
    assert "error" in out["arducopter"]["yaw"]


def test_bin_delay_shown_is_the_designs_with_its_parts(full_bin):
    out, text, page = full_bin
    for axis in ("roll", "pitch"):
        o = out["arducopter"][axis]
        d = o["delay"]
        # the design's delay is the fit's pure delay and the hold's half period of the 400 Hz loop (1.25 ms)
        assert d["design_s"] == pytest.approx(d["fit_s"] + d["hold_s"], abs=1e-12)
        assert d["hold_s"] == pytest.approx(0.5 / 400.0, rel=0.01)
        assert o["model"]["L"] == pytest.approx(d["design_s"], abs=1e-12)  # what the design and margins used
        assert out["axes"][axis]["delay"] == pytest.approx(d, abs=1e-4)  # the axis summary: the same figure
        shown = f"L={d['design_s']:.4f} s (fit {d['fit_s']:.4f} + hold {d['hold_s']:.4f})"
        assert shown in next(ln for ln in text.splitlines() if ln.startswith(f"{axis}:")), shown
        assert shown in next(ln for ln in text.splitlines() if ln.startswith(f"arducopter {axis}:")), shown
        assert f"{d['design_s']:.4f} s (fit {d['fit_s']:.4f} s + hold {d['hold_s']:.4f} s)" in page


def test_tlog_of_an_arducopter_gets_no_hover_gains(tlog):
    out, text, page = tlog
    assert out["vehicle"] == "arducopter"  # from the tlog's HEARTBEAT (ARDUPILOTMEGA, QUADROTOR)
    for axis, o in out["axes"].items():
        assert "design" not in o, (axis, o.get("design"))
    for k in _HOVER_FIELDS:
        assert f"{k}=" not in text and f"<th>{k}</th>" not in page, k
    assert "error" in out["arducopter"] and "too slow" in out["arducopter"]["error"]


def test_tlog_too_slow_for_the_rate_loop_says_so(tlog):
    out, text, page = tlog
    assert "delay designed for" not in page  # nothing is designed on a delay the data did not measure
    # the rule: a delay is seen to one sample period; the fit's L below it (here 0, the bound) is not measured.
    # The tlog streams ATTITUDE/PID_TUNING at 50 Hz (20 ms), the rate loop's delay is ~12 ms (the .BIN's fit)
    for axis in ("roll", "pitch"):
        o = out["axes"][axis]
        assert "too slow" in o.get("error", ""), o.get("error")
        assert "20 ms" in o["error"] and "50 Hz" in o["error"] and "delay" not in o
        assert f"{axis}: not identified: too slow" in text
        advice = out["flight"]["axes"][axis]["test"]
        assert "ATTITUDE_FAST" in advice  # fly for the on-board log, not the same 50 Hz telemetry again


def test_only_armed_flight_is_scored(tlog, full_bin):
    for out in (tlog[0], full_bin[0]):
        for axis, o in out["axes"].items():
            assert all(s["t_step"] >= ARMED_AT for s in o["tests"]), (axis, [s["t_step"] for s in o["tests"]])
    # the README's timeline: the +30 and -30 deg/s yaw-rate steps (72.06, 76.06 s) start a test each; before
    # this fix the heading settling on the ground (2.6, 4.5, 5.9 s, before arming at 42.95 s) was scored instead
    yaw = tlog[0]["axes"]["yaw"]["tests"]
    assert [round(s["t_step"]) for s in yaw] == [72, 76], [s["t_step"] for s in yaw]
