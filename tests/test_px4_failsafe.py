"""PX4 (the real firmware, SIH): mavtune refuses to fly until NAV_DLL_ACT lands or returns the vehicle.

The peer boots with ``NAV_DLL_ACT`` 0 (data-link failsafe off). No flight: the refusal comes at
connect, before the backup; after the user's ``mavtune params set NAV_DLL_ACT=3`` the same check
passes. Skipped without the peer (``$MAVTUNE_PX4`` or ``<repo>/../shared/peers/px4``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from assistant.link import Link
from assistant.vehicles.px4.peer import Px4Peer
from testkit.px4 import API_PORT_BASE, requires_px4, set_datalink_failsafe
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [requires_px4, pytest.mark.timeout(300)]


def test_refuses_until_nav_dll_act_lands(tmp_path):
    from assistant.vehicles.px4.profile import Px4Profile
    from assistant.vehicles.px4.vehicle import Px4Vehicle

    with Px4Peer(5.0, run_dir=tmp_path / "px4") as peer:
        url = peer.connect_url
        proc = cli_run(["tune", "--connect", url, "--yes", "--json", "--log-dir",
                               str(tmp_path)], timeout=120, cwd=str(ROOT))
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode != 0 and proc.stdout == "" and len(lines) == 1, (proc.returncode, proc.stderr[-1500:])
        assert "NAV_DLL_ACT is 0" in lines[0] and f"`mavtune params set NAV_DLL_ACT=3 --connect {url}`" in lines[0], lines
        assert "--pilot-on-sticks" in lines[0] and not list(tmp_path.glob("backup-*.json"))
        set_datalink_failsafe(peer)
        # the GCS link answers only the tune that claimed it: the check runs again over the API link
        vehicle = Px4Vehicle(Link(f"udpin:127.0.0.1:{API_PORT_BASE + peer.instance}", lost_after=10.0),
                             tmp_path / "backup.json", profile=Px4Profile())
        try:
            vehicle.connect()
            assert vehicle.failsafe is not None and vehicle.failsafe.value == 3 and vehicle.failsafe.lands
        finally:
            vehicle.close()
