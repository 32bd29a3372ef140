"""Nothing left behind: after each of the four outcomes of ``mavtune tune`` on the real ArduCopter firmware
(a kept tune, a reverted tune, a ``--dry-run`` and an abort by Ctrl-C mid-flight) every parameter the tune
may touch reads back, over a second connection, equal to what it read before the run and to the backup file.

The set read back: every ``ATC_*`` of the three axes (gains, filters, shared ``ATC_INPUT_TC``), the test's
own (``GCS_PID_MASK``, ``SIM_ENGINE_FAIL``, ``SIM_ENGINE_MUL``, the take-off's and landing's ``LAND_ALT_LOW``,
``TKOFF_SLEW_TIME``, ``WPNAV_SPEED_UP``, ``WPNAV_ACCEL_Z``: ``TEST_PARAMS``), the log bits (``LOG_BITMASK``) and the
system-identification mode's ``SID_*`` (the default disturbance test writes them; the reverted run flies
the SITL's ``SIM_ENGINE_*`` torque step instead); then the whole parameter list, whose only changes may be the values
the firmware writes itself. One SITL serves the four runs (module fixture, SPEEDUP 5 as in
tests/test_ardupilot_tune.py), roll only to keep the CPU down; a run the firmware refuses to arm for an internal
error it latched (it clears it only when rebooted; seen beside two CPU burners) is flown again, once, on a fresh
firmware process, with a warning. The firmware is found at
$MAVTUNE_ARDUCOPTER or <repo>/../shared/peers/arducopter; without it these tests skip.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import warnings
from pathlib import Path

import pytest

from assistant.ardupilot_model import param_names
from assistant.link import Link
from assistant.params import ParamClient, read_backup
from assistant.vehicles.arducopter.flight import LATCHED_ERROR
from assistant.vehicles.arducopter.sitl import ArduCopterSitl
from assistant.vehicles.arducopter.vehicle import TEST_PARAMS
from testkit.arducopter import requires_arducopter, set_gcs_failsafe
from testkit.cli_runs import watch_child
from testkit.zygote import CliProcess

ROOT = Path(__file__).resolve().parents[1]
pytestmark = requires_arducopter
SPEEDUP = 5.0
SID = ("SID_AXIS", "SID_MAGNITUDE", "SID_F_START_HZ", "SID_F_STOP_HZ", "SID_T_FADE_IN", "SID_T_REC", "SID_T_FADE_OUT")
WATCHED = sorted({n for a in ("roll", "pitch", "yaw") for n in param_names(a)} | set(TEST_PARAMS)
                 | {"LOG_BITMASK"} | set(SID))
# Written by the firmware itself, not by mavtune: the sensors' IDs, calibration and ground references it
# learns after boot (INS_*, BARO*_GND_*, COMPASS_DEC from the GPS fix), the learned hover throttle, the
# flight statistics and the mission's item count (home is item 0, stored at arming).
FIRMWARE_WRITES = ("INS_", "BARO", "COMPASS_DEC", "MOT_THST_HOVER", "STAT_", "MIS_TOTAL")
RUN_TIMEOUT_S = 240.0  # wall ceiling of one run (~30 s idle at SPEEDUP 5)


# LATCHED_ERROR, the firmware's own latch: seen in runs of the suite beside two CPU burners (at the third or last
# outcome's arming). It refuses every arming until the firmware reboots, whatever the parameters.


class Firmware:
    """The module's ArduCopter SITL, started again (a fresh firmware process, its default parameters) only
    by :meth:`restart`, for a latched internal error."""

    def __init__(self) -> None:
        self.sitl: ArduCopterSitl | None = None
        self.restarts: list[str] = []

    def start(self) -> ArduCopterSitl:
        self.sitl = ArduCopterSitl(SPEEDUP).__enter__()
        set_gcs_failsafe(self.sitl.connect_url, SPEEDUP)  # as a user must before mavtune flies (the peer's default is off)
        return self.sitl

    def stop(self) -> None:
        if self.sitl is not None:
            self.sitl.stop()
            self.sitl = None

    def restart(self, why: str) -> ArduCopterSitl:
        self.restarts.append(why)
        self.stop()
        return self.start()


@pytest.fixture(scope="module")
def firmware():
    fw = Firmware()
    fw.start()
    try:
        yield fw
    finally:
        fw.stop()


def _connect(sitl: ArduCopterSitl) -> Link:
    link = Link(sitl.connect_url, lost_after=5.0)
    link.open()
    link.wait_vehicle(10.0)
    return link


def _read(sitl: ArduCopterSitl, *, full: bool = False) -> tuple[dict[str, float], dict[str, float], bool]:
    """The watched parameters, the whole list (``full``) and whether armed, over a connection of our own."""
    with _connect(sitl) as link:
        hb = link.wait("HEARTBEAT", timeout=5.0)
        client = ParamClient(link)
        everything = client.list(timeout=60.0) if full else {}
        return client.get_many(WATCHED), everything, bool(hb.base_mode & 128)


def _tune(sitl: ArduCopterSitl, log_dir: Path, *extra: str, interrupt_on: str | None = None,
          nth: int = 1) -> tuple[int, dict, str]:
    """``mavtune tune --axes roll --yes --json`` as a child; ``interrupt_on``: Ctrl-C (SIGINT) at the
    ``nth`` stderr line containing it."""
    cmd = ["tune", "--connect", sitl.connect_url, "--axes", "roll", "--yes", "--json", "--no-report", "--log-dir",
           str(log_dir), *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    proc = CliProcess(cmd, cwd=str(ROOT), env=env)
    sent = threading.Event()
    seen = [0]

    def on_line(line: str) -> None:  # the phase lines: the abort is triggered by what the tune says it does
        seen[0] += bool(interrupt_on) and interrupt_on in line
        if interrupt_on and seen[0] == nth and not sent.is_set():
            proc.send_signal(signal.SIGINT)
            sent.set()

    out, stderr, timed_out = watch_child(proc, on_line, RUN_TIMEOUT_S)
    if timed_out:
        pytest.fail(f"tune {' '.join(extra)} did not end within {RUN_TIMEOUT_S:g} s: {stderr[-1500:]}")
    if interrupt_on and LATCHED_ERROR not in stderr:
        assert sent.is_set(), f"no {interrupt_on!r} line #{nth}: {stderr[-1500:]}"
    assert out.strip(), f"no JSON (rc {proc.returncode}): {stderr[-1500:]}"
    return proc.returncode, json.loads(out), stderr


def _same(a: float, b: float) -> bool:
    return a == b  # float32 values read back from the same firmware: equal exactly


def _check_nothing_left(sitl, before: dict[str, float], full_before: dict[str, float], out: dict) -> None:
    after, full_after, armed = _read(sitl, full=True)
    assert not armed, "still armed after the run"
    changed = {n: (before[n], after[n]) for n in WATCHED if not _same(after[n], before[n])}
    assert not changed, f"left behind (before, after): {changed}"
    backup = read_backup(out["backup"])
    assert set(TEST_PARAMS) | {"ATC_RAT_RLL_P"} <= set(backup)
    wrong = {n: (v, after[n]) for n, v in backup.items() if n in after and not _same(after[n], v)}
    assert not wrong, f"differs from the backup (backup, after): {wrong}"
    others = {n: (v, full_after.get(n)) for n, v in full_before.items()
              if full_after.get(n) != v and not n.startswith(FIRMWARE_WRITES)}
    assert not others, f"other parameters changed: {others}"


def _kept_design(out: dict) -> dict[str, float]:
    return dict(out["axes"]["roll"]["design"]["arducopter"]["params"])


def _outcome(fw: Firmware, log_dir: Path, *extra: str, before: tuple[dict, dict], interrupt_on: str | None = None,
             nth: int = 1) -> tuple[int, dict, str, tuple[dict, dict]]:
    """One outcome's tune; when the firmware has latched an internal error (it cannot arm), once more on a
    fresh firmware process, whose parameters are read again as the outcome's before (the same defaults)."""
    assert fw.sitl is not None
    rc, out, err = _tune(fw.sitl, log_dir, *extra, interrupt_on=interrupt_on, nth=nth)
    if rc != 0 and LATCHED_ERROR in err and not fw.restarts:
        line = next(ln for ln in err.splitlines() if LATCHED_ERROR in ln)
        warnings.warn(f"the firmware latched an internal error; this outcome flown again on a fresh firmware: {line}",
                      stacklevel=2)
        sitl = fw.restart(line)
        b, f, _ = _read(sitl, full=True)
        before = (b, f)
        rc, out, err = _tune(sitl, log_dir.with_name(log_dir.name + "-again"), *extra, interrupt_on=interrupt_on, nth=nth)
    return rc, out, err, before


def test_four_outcomes_leave_nothing_behind(firmware, tmp_path):
    assert firmware.sitl is not None
    b, f, _ = _read(firmware.sitl, full=True)
    assert b["SIM_ENGINE_FAIL"] == 0
    base = (b, f)
    # 1. --dry-run: flies both tests' parts (the SYSID disturbance test included), pushes nothing
    rc, out, err, base = _outcome(firmware, tmp_path / "dry", "--dry-run", before=base)
    assert rc == 0 and out["axes"]["roll"]["decision"]["decision"] == "dry-run", (out.get("abort_reason"), err[-1500:])
    assert "SYSID mixer chirp" in err  # the SID_* test was flown
    _check_nothing_left(firmware.sitl, *base, out)

    # 2. reverted: a keep tolerance no re-test can meet (the measured IAE_d within 1e-9 of the prediction),
    # with the SITL's SIM_ENGINE_* torque step as the disturbance test
    rc, out, err, base = _outcome(firmware, tmp_path / "revert", "--max-prediction-error", "1e-9",
                                  "--disturbance-test", "engine", before=base)
    o = out["axes"]["roll"]
    assert rc == 0 and o["decision"]["decision"] == "reverted", (o["decision"], err[-1500:])
    assert "torque step" in err  # the SIM_ENGINE_* step was flown
    assert o.get("after"), o  # it was pushed and re-tested
    _check_nothing_left(firmware.sitl, *base, out)

    # 3. abort: Ctrl-C as the re-test's step begins (the second step line: the designed gains on, in the air)
    rc, out, err, base = _outcome(firmware, tmp_path / "abort", interrupt_on=": step", nth=2, before=base)
    assert out["axes"]["roll"].get("design"), out["axes"]["roll"]  # it was designed and pushed before the Ctrl-C
    assert rc != 0 and out["state"] == "aborted", (rc, out.get("abort_reason"), err[-1500:])
    _check_nothing_left(firmware.sitl, *base, out)

    # 4. kept: the designed ATC_* stay; everything else reads as before
    rc, out, err, base = _outcome(firmware, tmp_path / "kept", before=base)
    before, full = base
    assert rc == 0 and out["axes"]["roll"]["decision"]["decision"] == "kept", (out["axes"]["roll"]["decision"], err[-1500:])
    design = _kept_design(out)
    after, full_after, armed = _read(firmware.sitl, full=True)
    assert not armed
    for name, want in design.items():
        assert after[name] == pytest.approx(want, rel=1e-6, abs=1e-9), (name, after[name], want)
    untouched = {n: (before[n], after[n]) for n in WATCHED if n not in design and not _same(after[n], before[n])}
    assert not untouched, f"left behind (before, after): {untouched}"
    others = {n: (v, full_after.get(n)) for n, v in full.items()
              if n not in design and full_after.get(n) != v and not n.startswith(FIRMWARE_WRITES)}
    assert not others, f"other parameters changed: {others}"
