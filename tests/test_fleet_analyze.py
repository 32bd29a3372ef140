"""Every readable log gives a report: ``mavtune analyze`` on a real PX4 flight without step tests exits 0 and says
why no model was identified and which test to fly; the flight summary's numbers are checked against first principles."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from identification import StepData
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
ULG = ROOT / ".." / "shared" / "data" / "px4" / "px4-flight-auav-x21.ulg"
needs_ulg = pytest.mark.skipif(not ULG.is_file(), reason=f"PX4 ULog not found at {ULG}")


def _analyze(*args, cwd=ROOT):
    return cli_run(["analyze", *map(str, args)], cwd=cwd, timeout=300)


@needs_ulg
def test_px4_flight_without_steps_exits_0_with_a_report_of_why_and_what_to_fly(tmp_path):
    run = _analyze(ULG, "--json", "--log-dir", tmp_path)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    flight = out["flight"]
    assert flight["kind"] == "ulog" and flight["identified"] == []
    for axis in ("roll", "pitch", "yaw"):
        f = flight["axes"][axis]
        assert f["why_not_identified"].startswith("not identified:")  # the identification's own reason
        assert "step" in f["test"] and axis in f["test"]
        assert f["gains"]["P"] > 0 and f["gains"]["I"] > 0  # MC_<AX>RATE_P/I of the log's parameters
        assert f["margins"] is None and f["margins_note"] == "no model identified"
        tr = f["tracking"]
        assert tr["unit"] == "rad/s" and 0 < tr["rms"] <= tr["max_abs"]
        sp = f["spectrum"]
        # actuator_controls_0 at ~48 Hz (the data README): welch's bins reach Nyquist, ~24 Hz
        assert 40 < sp["fs_hz"] < 56 and abs(sp["f_hz"][-1] - sp["fs_hz"] / 2) < 1e-6
        assert 0 < sp["rms_above"] < sp["rms"]
    html = Path(out["report"]).read_text(encoding="utf-8")
    assert "not identified" in html and "Test to fly" in html and "rate spectra" in html
    text = _analyze(ULG, "--no-report", "--log-dir", tmp_path)  # the human output says the same
    assert text.returncode == 0 and text.stdout.count("to identify") == 3, text.stdout + text.stderr


def test_rate_spectrum_finds_a_vibration_line_and_its_rms():
    """A 1 kHz-sampled rate with a 0.05 rad/s amplitude line at 80 Hz plus white noise: Welch's peak at 80 Hz and the
    band RMS of the line, a/sqrt(2) = 0.0354 rad/s, within 10 % (white noise of 0.001 rad/s adds under 1 %)."""
    from assistant.loghealth import rate_spectrum, tracking_error

    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 0.001)
    y = 0.05 * np.sin(2 * np.pi * 80 * t) + rng.normal(0, 0.001, t.size)
    data = StepData(t, np.zeros_like(t), y, r=np.zeros_like(t), loop="rate")
    sp = rate_spectrum(data)
    assert abs(sp["peak_hz"] - 80) <= 500 / 128  # one bin of nperseg 256 at 1 kHz
    assert sp["rms_above"] == pytest.approx(0.05 / math.sqrt(2), rel=0.10)
    tr = tracking_error(data)
    assert tr["rms"] == pytest.approx(np.sqrt(np.mean(y**2)))


def test_hover_log_reports_margins_of_the_gains_in_force(tmp_path):
    """The example hover log's gains are the SITL defaults it never changes: no /params, so no margins; a corpus log
    sets its gains as a GCS would and gets PM/GM/Ms with the true delay (python-control through loop_margins)."""
    from testkit.fleet_corpus import make_hover_fleet, record_hover
    import random

    v = make_hover_fleet(1, random.Random(3))[0]
    log = tmp_path / "hover00_20260301-090000.mcap"
    record_hover(log, v, 0, seed=1)
    run = _analyze(log, "--json", "--no-report", "--log-dir", tmp_path)
    assert run.returncode == 0, run.stderr
    flight = json.loads(run.stdout)["flight"]
    roll = flight["axes"]["roll"]
    assert roll["gains"]["Kp"] == v.gains["RLL"]["KP"]
    m = roll["margins"]
    # docs/sitl.md: the default gains on 0.1/s^2 e^{-0.12 s} have PM about 40 deg and GM 3.8; this rig is within
    # 3 % of that b0 and Kp is at most 38/30 of the default: PM 30-50 deg, a stable loop.
    assert m["stable"] and 30 < m["PM_deg"] < 50 and m["GM"] > 2


def test_a_readable_log_with_nothing_to_identify_is_a_report_not_an_error(tmp_path):
    """testkit.bad_files' constant.csv (no excitation): identify refuses it, analyze reports it with the reason."""
    from testkit.bad_files import build_corpus

    _good, bad = build_corpus(tmp_path / "corpus", huge_mb=1)
    constant = next(b.path for b in bad if b.name == "constant.csv")
    run = _analyze(constant, "--json", "--no-report", "--log-dir", tmp_path)
    assert run.returncode == 0, run.stderr
    roll = json.loads(run.stdout)["flight"]["axes"]["roll"]
    assert roll["why_not_identified"].startswith("not identified:")
    assert roll["tracking"] is None  # no set-point column: no tracking error, said by its absence
    assert roll["spectrum"]["rms"] == 0.0  # a constant angle has no rate
