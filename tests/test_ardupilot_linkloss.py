"""A lost link cannot strand the real ArduCopter: its own failsafe lands it, mavtune restores or says what it holds.

The firmware (SITL, SPEEDUP 5; found as in ``tests/test_ardupilot_tune.py``, skipped without it)
talks to ``mavtune tune`` through the fault proxy on SERIAL1 (``udpclient``), and to this test on
SERIAL0 (TCP) as system 254, so that only mavtune (system 255, ``MAV_GCS_SYSID``) is the GCS its
failsafe watches. The cut starts at a vehicle event, the ``re-test`` phase line mavtune prints after
pushing the roll gains, never at a wall-clock guess. ``FS_GCS_ENABLE`` 5 (land) is set first with
``mavtune params set``, as a user would, with ``FS_GCS_TIMEOUT`` 25 s: 5 s of wall clock at SPEEDUP 5
(see :mod:`testkit.arducopter`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest

from assistant.link import Link
from assistant.params import ParamClient, read_backup
from assistant.vehicles.arducopter.flight import COPTER_MODES
from assistant.vehicles.arducopter.sitl import ArduCopterSitl
from testkit.arducopter import requires_arducopter, set_gcs_failsafe
from testkit.faultproxy import FaultProxy
from testkit.fault_sessions import tune_cut_at_retest
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [requires_arducopter, pytest.mark.timeout(400)]
SPEEDUP = 5.0
OBSERVER_SYSID = 254  # not MAV_GCS_SYSID: this connection must not keep the GCS failsafe from firing
# 10 m down at LAND_SPEED 0.5 m/s after FS_GCS_TIMEOUT 25 s, and the landing detector's ~2 s: ~30 s of
# vehicle time; 90 s leaves room for a slow descent above LAND_ALT_LOW.
LAND_BUDGET_VEHICLE_S = 90.0


def _same(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


class Observer:
    """The test's own connection (SERIAL0): heartbeats (vehicle time, mode, armed) and parameter reads."""

    def __init__(self, url: str) -> None:
        self.link = Link(url, source_system=OBSERVER_SYSID, lost_after=10.0).open()
        self.link.wait_vehicle(15.0)
        self.beats: list[tuple[float, float, int, bool]] = []  # (monotonic, vehicle s, custom_mode, armed)
        self._t = 0.0
        self.link.add_listener(self._on)
        self.link.command_long(511, [30, 1e5], timeout=0.5)  # SET_MESSAGE_INTERVAL: ATTITUDE at 10 Hz, its vehicle clock

    def _on(self, msg) -> None:
        if msg.get_type() == "ATTITUDE":
            self._t = msg.time_boot_ms / 1000.0
        elif msg.get_type() == "HEARTBEAT":
            self.beats.append((time.monotonic(), self._t, int(msg.custom_mode), bool(msg.base_mode & 128)))

    def wait_disarmed(self, wall_ceiling: float = 120.0) -> None:
        """Until a disarmed HEARTBEAT, within LAND_BUDGET_VEHICLE_S of vehicle time (and a wall ceiling)."""
        t0 = None
        end = time.monotonic() + wall_ceiling
        while time.monotonic() < end:
            hb = self.link.wait("HEARTBEAT", timeout=5.0)
            t0 = self._t if t0 is None else t0
            if not hb.base_mode & 128:
                return
            assert self._t - t0 < LAND_BUDGET_VEHICLE_S, f"still armed {self._t - t0:.0f} s of vehicle time later"
        raise AssertionError(f"still armed after {wall_ceiling:g} s of wall clock")

    def params(self, names: list[str]) -> dict[str, float]:
        return ParamClient(self.link).get_many(names)

    def close(self) -> None:
        self.link.close()


def _tune_with_cut(tmp_path: Path, cut_s: float | None, *extra: str):
    """``mavtune tune`` (roll) through the proxy; the link cut at the re-test for ``cut_s`` s (None: for good)."""
    proxy = FaultProxy(None, lifetime=380)
    sitl = ArduCopterSitl(SPEEDUP, extra_args=["--serial1", f"udpclient:127.0.0.1:{proxy.vehicle_port}"]).__enter__()
    observer = Observer(sitl.connect_url)  # SERIAL0: boots the firmware
    set_gcs_failsafe(proxy.client_url, SPEEDUP)
    run = tune_cut_at_retest(["tune", "--connect", proxy.client_url, "--yes", "--json", "--no-report", "--axes", "roll",
                              "--log-dir", str(tmp_path), "--hover-between", *extra],  # the cut is mid-flight: never landed
                             proxy, cut_s, cwd=str(ROOT), timeout=300)
    return {"proxy": proxy, "sitl": sitl, "observer": observer, "rc": run.rc, "stdout": run.stdout,
            "stderr": run.stderr, "cut": run.cut}


def _close(run) -> None:
    run["observer"].close()
    run["proxy"].close()
    run["sitl"].__exit__(None, None, None)


def _landed_by_failsafe(run) -> None:
    """A LAND heartbeat came while the link was cut (no one but the firmware could command it)."""
    t_cut = run["cut"]["wall"]
    modes = [(m, armed) for wall, _, m, armed in run["observer"].beats if wall > t_cut]
    assert (COPTER_MODES["LAND"], True) in modes, modes[:40]


def test_cut_of_10s_mid_flight_lands_and_restores(tmp_path):
    run = _tune_with_cut(tmp_path, 10.0)
    try:
        err = run["stderr"]
        assert run["cut"], f"the session never reached its re-test: {err[-2000:]}"
        assert "Traceback" not in err, err[-2000:]
        out = json.loads(run["stdout"])
        assert out["state"] == "aborted" and run["rc"] != 0, (out["state"], err[-1500:])
        _landed_by_failsafe(run)
        # mavtune waited for the link, found the vehicle landing or landed, and restored everything
        assert out["restored"] is True, (out["abort_reason"], err[-1500:])
        assert out["link"]["lost"] and out["link"]["back"] and out["link"]["restored_after_loss"], out["link"]
        assert out["failsafe"]["FS_GCS_ENABLE"] == 5 and out["failsafe"]["lands"], out["failsafe"]
        run["observer"].wait_disarmed()
        backup = read_backup(out["backup"])
        pushed = out["axes"]["roll"]["design"]["arducopter"]["params"]
        assert any(not _same(pushed[n], backup[n]) for n in pushed), "the push changed nothing: no restore tested"
        now = run["observer"].params(sorted(backup))
        wrong = {n: (now[n], backup[n]) for n in backup if not _same(now[n], backup[n])}
        assert not wrong, wrong  # every ATC_* and the test's own (GCS_PID_MASK, SIM_ENGINE_*)
        assert all(s["state"] == "original" for s in out["parameters"].values()), out["parameters"]
    finally:
        _close(run)


def test_cut_for_good_lands_reports_and_the_command_restores(tmp_path):
    run = _tune_with_cut(tmp_path, None, "--restore-budget", "10")
    try:
        err = run["stderr"]
        assert run["cut"], f"the session never reached its re-test: {err[-2000:]}"
        assert "Traceback" not in err, err[-2000:]
        out = json.loads(run["stdout"])
        assert run["rc"] != 0 and out["state"] == "aborted" and out["restored"] is False, (out["abort_reason"], err[-1500:])
        assert "did not come back within the 10 s restore budget" in out["abort_reason"], out["abort_reason"]
        command = out["restore_command"]
        assert command and command in err, (command, err[-1500:])  # the last stderr line says how to finish
        _landed_by_failsafe(run)
        run["observer"].wait_disarmed()
        # per parameter, what the vehicle holds by the last confirmed values: the truth, read straight
        state = out["parameters"]
        backup = read_backup(out["backup"])
        assert set(state) == set(backup), sorted(set(state) ^ set(backup))
        now = run["observer"].params(sorted(backup))
        for name, s in state.items():
            assert s["value"] is not None and _same(s["value"], now[name]), (name, s, now[name])
            assert s["state"] == ("original" if _same(now[name], backup[name]) else "changed"), (name, s, backup[name])
        assert any(s["state"] == "changed" for s in state.values()), state
        changed = [n for n, s in state.items() if s["state"] == "changed"]
        assert all(n in out["abort_reason"] for n in changed), out["abort_reason"]
        # the link repaired, the printed command (through the same proxy) puts everything back
        run["proxy"].restore()
        argv = command.split()
        assert argv[:3] == ["mavtune", "params", "restore"], argv
        proc = cli_run([*argv[1:]], timeout=120,
                              cwd=str(ROOT))
        assert proc.returncode == 0, proc.stderr[-1500:]
        now = run["observer"].params(sorted(backup))
        wrong = {n: (now[n], backup[n]) for n in backup if not _same(now[n], backup[n])}
        assert not wrong, wrong
    finally:
        _close(run)


def test_refuses_to_fly_without_a_gcs_failsafe_unless_a_pilot_is_on_the_sticks(tmp_path):
    """The peer as it boots (FS_GCS_ENABLE 0): one line naming the parameter, its value and the command; the override flies."""
    from assistant.vehicles.arducopter.profile import ArduCopterProfile
    from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle

    with ArduCopterSitl(SPEEDUP) as sitl:
        url = sitl.connect_url
        proc = cli_run(["tune", "--connect", url, "--yes", "--json", "--log-dir",
                               str(tmp_path)], timeout=120, cwd=str(ROOT))
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode != 0 and proc.stdout == "" and len(lines) == 1, (proc.returncode, proc.stderr[-1500:])
        assert "FS_GCS_ENABLE is 0" in lines[0] and f"`mavtune params set FS_GCS_ENABLE=5 --connect {url}`" in lines[0], lines
        assert "--pilot-on-sticks" in lines[0] and "Traceback" not in proc.stderr
        assert not list(tmp_path.glob("backup-*.json")), "refused before the backup: nothing read, nothing changed"
        said: list[str] = []
        vehicle = ArduCopterVehicle(Link(url, lost_after=5.0), tmp_path / "backup.json", profile=ArduCopterProfile(),
                                    pilot_on_sticks=True, on_phase=said.append)
        try:
            vehicle.connect()  # the same check passes, and says why
            assert vehicle.failsafe is not None and vehicle.failsafe.value == 0 and not vehicle.failsafe.lands
            assert any("--pilot-on-sticks" in s for s in said), said
            assert vehicle.summary()["failsafe"]["pilot_on_sticks"] is True
        finally:
            vehicle.close()
