"""mavtune tunes the real PX4 firmware end to end (SIH, a process on UDP loopback; nothing mocked).

The firmware is found at $MAVTUNE_PX4 or <repo>/../shared/peers/px4; without it these tests skip.
Each boots a fresh PX4 (its parameter file deleted: the defaults of airframe 10040) at speed factor 5.
PX4's GCS link answers only its first sender, so parameters are read back over the peer's other
link (API/offboard: PX4 binds 14580+N and sends to 14540+N, which this test binds), the CLI having
held the GCS link. Waits are in vehicle time (the vehicle code's) with wall ceilings for a loaded machine.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from assistant.link import Link
from assistant.params import ParamClient, read_backup
from assistant.vehicles.px4.parameters import param_names
from assistant.vehicles.px4.peer import Px4Peer
from assistant.vehicles.px4.vehicle import TEST_PARAMS
from testkit.px4 import requires_px4, set_datalink_failsafe
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
pytestmark = requires_px4
SPEED = 5.0
API_PORT_BASE = 14540  # where PX4 instance N's API/offboard link sends (the peer README's port table)
ALL_MC = sorted({n for a in ("roll", "pitch", "yaw") for n in param_names(a)})


def _f32_equal(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def _read_other_link(peer: Px4Peer, names: list[str]) -> tuple[dict[str, float], bool]:
    """Parameter values and whether the vehicle is armed, over the API link (not the GCS link the CLI claimed)."""
    with Link(f"udpin:127.0.0.1:{API_PORT_BASE + peer.instance}", lost_after=10.0) as link:
        link.wait_vehicle(20.0)
        hb = link.wait("HEARTBEAT", timeout=10.0)
        return ParamClient(link, timeout=1.0, retries=6).get_many(names), bool(hb.base_mode & 128)


@pytest.mark.timeout(1500)  # a whole session: ~4-8 min of wall clock at a load average of ~20 (design, downloads)
def test_tune_end_to_end(tmp_path):
    with Px4Peer(SPEED, run_dir=tmp_path / "px4") as peer:
        set_datalink_failsafe(peer)  # the peer boots with NAV_DLL_ACT 0, which mavtune refuses to fly
        proc = cli_run(["tune", "--connect", peer.connect_url, "--yes", "--json",
                               "--log-dir", str(tmp_path)], timeout=1200,
                              cwd=str(ROOT))
        assert proc.returncode == 0, proc.stderr[-2000:]
        out = json.loads(proc.stdout)
        assert out["state"] == "done" and out["vehicle_profile"] == "px4", (out["abort_reason"], proc.stderr[-1500:])
        backup = read_backup(out["backup"])
        kept: dict[str, float] = {}
        reverted: list[str] = []
        unidentified = 0
        for axis in ("roll", "pitch"):
            o = out["axes"][axis]
            decision = o["decision"]
            # tuned: designed, pushed, re-tested, and kept or reverted with a reason (SIH's noise decides some
            # runs: the integrator measured roll kept and pitch reverted on set-point IAE at load 20). Without
            # --ms-max an axis is held no less robust than the gains in force (PX4's defaults run at Ms 1.5-1.8 on
            # the identified plant and its box, above the generic 1.4 under which nothing improved on them and
            # both axes were skipped). One axis may be refused by identification, before any push, with the fit's
            # reason: a SIH step whose rate fit came out with a negative b0 was seen once in eight suite runs
            refused = decision["decision"] == "skipped" and decision["reason"].startswith("not identified: rate-plant fit")
            unidentified += refused
            assert decision["decision"] in ("kept", "reverted") or refused, decision
            assert unidentified <= 1, out["axes"]  # both refused: identification is broken
            assert decision["reason"], decision
            if o.get("design"):
                assert o["design"]["px4"]["problems"] == [], o["design"]["px4"]  # inside PX4's documented ranges
                px4 = o["design"]["px4"]
                # the bound held: the refined loop's Ms over the box at most the larger of 1.4 and the gains in
                # force's there; 2 % for the full frequency grid of the reported Ms against the search's coarser one
                assert px4["ms_bound"] >= 1.4 and px4["refined"]["Ms"] <= 1.02 * px4["ms_bound"], px4
            if decision["decision"] == "kept":
                assert o["after"]["IAE_d"] < o["before"]["IAE_d"], decision
                kept.update(o["design"]["px4"]["params"])
            else:
                reverted += list(param_names(axis))
        assert "yaw" not in out["axes"] or out["axes"]["yaw"].get("decision") is None
        assert "MC_YAW_WEIGHT" in out["not_tuned"]["yaw"]  # yaw: the JSON says why not
        assert out["close_problems"] == [], out["close_problems"]

        values, armed = _read_other_link(peer, sorted(set(ALL_MC) | set(TEST_PARAMS)))
    assert not armed  # landed and disarmed by itself
    for name, want in kept.items():  # every pushed value of a kept axis reads back equal (float32)
        assert _f32_equal(values[name], want), (name, values[name], want)
    for name in reverted + list(param_names("yaw")) + list(TEST_PARAMS):  # the rest: the originals
        assert _f32_equal(values[name], backup[name]), (name, values[name], backup[name])
    assert all(values[n] == pytest.approx(6.5) for n in TEST_PARAMS)  # the allocator's CT: airframe 10040's
    # flight budget: two tests of (0.5 + 1 + 1 + 2.5 + 0.5 + 1) s per axis, two axes: 26 s of vehicle time,
    # plus each of the ~24 phase commands' round trip at speed factor 5 (0.5 s of wall clock on a loaded
    # machine is 2.5 s of vehicle time per test): 40 s
    assert out["vehicle_test_s"] < 40.0, out["tests_s"]


@pytest.mark.timeout(900)
def test_abort_mid_push_restores_every_parameter(tmp_path):
    from assistant.session import TuneAborted, TuneSession
    from assistant.vehicles.px4.profile import Px4Profile
    from cli.cmd_tune import resolve, session_config
    from cli.main import build_parser

    with Px4Peer(SPEED, run_dir=tmp_path / "px4") as peer:
        set_datalink_failsafe(peer)
        # the push must happen for the abort to cut it: at the default --ms-max 1.4 no gains track as well as
        # PX4's defaults (Ms 1.5-2.1) and the axis is skipped before any write; at Ms 3 the refinement finds
        # some (bench/px4.py: at the autotune's Ms ~3 both axes are kept); --force maps outside the ranges too;
        # --noise-max 0.9, 1.5x the defaults' noise gain: room for gains that differ from them (a search held to
        # the defaults' noise once ended on the defaults: nothing to push, the axis skipped)
        args = build_parser().parse_args(["tune", "--connect", peer.connect_url, "--yes", "--force", "--axes", "roll",
                                          "--ms-max", "3", "--noise-max", "0.9"])
        profile = Px4Profile()
        options = resolve(profile, args)
        config, settings = session_config(options)
        link = Link(peer.connect_url, lost_after=10.0)
        parts = profile.session_parts(link, options, config, settings, backup_path=tmp_path / "backup.json",
                                      log_path=None)
        vehicle = parts.vehicle
        calls = [0]

        def confirm(text: str) -> bool:  # right before the push: interrupt it after 3 of its ~8 sets (roll)
            client = vehicle.flight.params
            real_set = client.set

            def interrupted_set(name: str, value: float, *a, **kw) -> float:  # the fault: Ctrl-C mid-push
                calls[0] += 1
                if calls[0] > 3:
                    client.set = real_set  # the restore writes normally
                    raise KeyboardInterrupt
                return real_set(name, value, *a, **kw)

            client.set = interrupted_set
            return True

        session = TuneSession(vehicle, parts.pipeline, parts.config, confirm=confirm)
        try:
            with pytest.raises(TuneAborted) as info:
                session.run()
        finally:
            vehicle.close()  # lands if still armed, the CT values back
        assert info.value.restored, info.value
        assert "interrupted" in info.value.reason
        assert calls[0] > 3  # the push had begun (3 sets through, the 4th interrupted)
        assert vehicle.close_problems == [], vehicle.close_problems
        backup = read_backup(tmp_path / "backup.json")
        values, armed = _read_other_link(peer, sorted(set(ALL_MC) | set(TEST_PARAMS)))
    assert not armed  # landed and disarmed
    for name in sorted(set(ALL_MC) | set(TEST_PARAMS)):
        assert _f32_equal(values[name], backup[name]), (name, values[name], backup[name])
