"""A lost link cannot strand the real PX4: its data-link failsafe lands it, mavtune restores every parameter.

The firmware (SIH at speed factor 5; found as in ``tests/test_px4_tune.py``, skipped without it) talks to
``mavtune tune`` through the fault proxy (``testkit.faultproxy``: the proxy is the GCS link's first sender,
so PX4 answers it), and this test watches PX4's heartbeats on the API link (PX4 sends to 14540+N; the
test only listens there, sending no heartbeat of its own, so that only mavtune is a ground station the
failsafe can miss). ``NAV_DLL_ACT`` 3 (land) is set first with ``mavtune params set``, as a user would;
``COM_DL_LOSS_T`` is the firmware's 10 s, which PX4's startup script multiplies by the speed factor (the peer
README): 10 s of wall clock. The cut starts at a vehicle event, the ``re-test`` phase line mavtune prints after
pushing the roll gains, and lasts 16 s of wall clock: past the failsafe and the landing from 2.5 m (~9 s of
vehicle time, under 2 s of wall clock), within mavtune's default 40 s restore budget.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from assistant.params import read_backup
from assistant.vehicles.px4.parameters import param_names
from assistant.vehicles.px4.peer import Px4Peer
from assistant.vehicles.px4.vehicle import TEST_PARAMS
from testkit.faultproxy import FaultProxy
from testkit.px4 import requires_px4, set_datalink_failsafe
from testkit.fault_sessions import tune_cut_at_retest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [requires_px4, pytest.mark.timeout(900)]
SPEED = 5.0
GCS_PORT_BASE = 18570  # PX4 instance N's GCS link (the peer README's port table)
API_PORT_BASE = 14540  # where its API link sends
CUT_WALL_S = 16.0
AUTO, LAND = 4, 6  # PX4 custom_mode main mode and its AUTO sub mode


class Watcher:
    """PX4's heartbeats on the API link, received only: ``(monotonic s, main mode, sub mode, armed)``."""

    def __init__(self, port: int, lifetime_s: float) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=253)
        self.beats: list[tuple[float, int, int, bool]] = []
        self._stop = threading.Event()
        self._end = time.monotonic() + lifetime_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set() and time.monotonic() < self._end:
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcComponent() == 1:
                mode = int(msg.custom_mode)
                self.beats.append((time.monotonic(), (mode >> 16) & 0xFF, (mode >> 24) & 0xFF,
                                   bool(msg.base_mode & 128)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()


def _claim(proxy: FaultProxy) -> None:
    """One HEARTBEAT through the proxy at once: PX4's GCS link answers the first address that sends to it for the
    rest of its life (the peer README), so the proxy's vehicle side takes it before anything else can."""
    import socket

    mav = mavutil.mavlink.MAVLink(None, srcSystem=255)
    packet = mav.heartbeat_encode(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                  mavutil.mavlink.MAV_STATE_ACTIVE).pack(mav)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(packet, ("127.0.0.1", proxy.client_port))


def _why_no_push(stdout: str) -> str:
    """The session JSON's per-axis outcome (its decision, gate and design notes), for a failure message."""
    try:
        axes = json.loads(stdout).get("axes", {})
    except ValueError:
        return (stdout or "")[-2000:]
    def outcome(o: dict) -> dict:
        design = o.get("design") if isinstance(o.get("design"), dict) else {}
        return {"decision": o.get("decision"), "gate": o.get("gate"), "design_notes": design.get("notes")}

    return json.dumps({a: outcome(o or {}) for a, o in axes.items()}, default=str)[:4000]


def _same(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def test_cut_at_the_retest_lands_by_failsafe_and_restores(tmp_path):
    from tests.test_px4_tune import ALL_MC, _read_other_link

    with Px4Peer(SPEED, run_dir=tmp_path / "px4") as peer:
        set_datalink_failsafe(peer)
        watcher = Watcher(API_PORT_BASE + peer.instance, lifetime_s=800.0)
        proxy = FaultProxy(vehicle=("127.0.0.1", GCS_PORT_BASE + peer.instance), lifetime=800.0)
        _claim(proxy)
        try:
            # --ms-max 3: at the default 1.4 nothing beats PX4's defaults and no gains would be pushed (docs/px4.md);
            # --noise-max 0.9, 1.5x the defaults' noise gain (0.59-0.60 on SIH's roll): room for gains that differ
            # (held to the defaults' noise, the search once ended on the defaults themselves: nothing to push)
            run = tune_cut_at_retest(["tune", "--connect", f"udpout:127.0.0.1:{proxy.client_port}", "--yes", "--json",
                                      "--no-report", "--axes", "roll", "--ms-max", "3", "--noise-max", "0.9",
                                      "--log-dir", str(tmp_path),
                                      "--connect-timeout", "30"], proxy, CUT_WALL_S, cwd=str(ROOT), timeout=780)
        finally:
            proxy.close()
            watcher.close()
        cut, rc, err = run.cut, run.rc, run.stderr
        assert cut, (f"the session never reached its re-test (proxy {proxy.counters()}): {err[-2000:]}\n"
                     f"why no push, per axis: {_why_no_push(run.stdout)}")
        assert "Traceback" not in err, err[-2000:]
        out = json.loads(run.stdout)
        assert out["state"] == "aborted" and rc != 0, (out["state"], err[-1500:])
        # PX4's own failsafe landed it: AUTO.LAND while the link was cut (nobody but the firmware could command it)
        during = [(main, sub, armed) for wall, main, sub, armed in watcher.beats if cut["wall"] < wall < cut["wall"] + CUT_WALL_S]
        assert (AUTO, LAND, True) in during, during[:40]
        # mavtune waited for the link, found the vehicle landing or landed, and restored everything
        assert out["restored"] is True, (out["abort_reason"], err[-1500:])
        assert out["link"]["lost"] and out["link"]["back"], out["link"]
        assert out["failsafe"]["NAV_DLL_ACT"] == 3, out["failsafe"]
        backup = read_backup(out["backup"])
        pushed = out["axes"]["roll"]["design"]["px4"]["params"]
        assert any(not _same(pushed[n], backup[n]) for n in pushed), "the push changed nothing: no restore tested"
        names = sorted(set(ALL_MC) | set(TEST_PARAMS))
        values, armed = _read_other_link(peer, names)
    assert not armed, "still armed after the session"
    wrong = {n: (values[n], backup[n]) for n in names if not _same(values[n], backup[n])}
    assert not wrong, wrong
    assert all(s["state"] == "original" for s in out["parameters"].values()), out["parameters"]
    assert set(param_names("roll")) <= set(out["parameters"]), sorted(out["parameters"])
