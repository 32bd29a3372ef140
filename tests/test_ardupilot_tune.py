"""mavtune against the real ArduCopter firmware (SITL, a process on TCP loopback; nothing mocked).

The firmware is found at $MAVTUNE_ARDUCOPTER or <repo>/../shared/peers/arducopter; without it
these tests skip. Each boots a fresh firmware (EEPROM wiped: default parameters) at SPEEDUP 5,
so a flight of ~90 s of vehicle time takes ~20-30 s of wall clock; deadlines are in vehicle time
with wall ceilings for a machine running at half that speed. (At SPEEDUP 10 a loaded machine's
late attitude targets, streamed in wall time, spoiled a flown step: roll reverted on set-point IAE.)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from assistant.ardupilot_model import param_names
from assistant.vehicles.arducopter.sitl import ArduCopterSitl
from assistant.link import Link
from assistant.params import ParamClient, read_backup
from testkit.arducopter import requires_arducopter, set_gcs_failsafe
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
pytestmark = requires_arducopter
SPEEDUP = 5.0
ALL_ATC = sorted({n for a in ("roll", "pitch", "yaw") for n in param_names(a)})


def _f32_equal(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def _read(sitl: ArduCopterSitl, names: list[str]) -> tuple[dict[str, float], bool]:
    """Parameter values and whether the vehicle is armed, over a second connection."""
    with Link(sitl.connect_url, lost_after=5.0) as link:
        link.wait_vehicle(10.0)
        hb = link.wait("HEARTBEAT", timeout=5.0)
        return ParamClient(link).get_many(names), bool(hb.base_mode & 128)


def test_tune_end_to_end(tmp_path):
    with ArduCopterSitl(SPEEDUP) as sitl:
        set_gcs_failsafe(sitl.connect_url, SPEEDUP)  # the peer boots with FS_GCS_ENABLE 0, which mavtune refuses to fly
        proc = cli_run(["tune", "--connect", sitl.connect_url, "--yes",
                               "--json", "--log-dir", str(tmp_path)], timeout=400,
                              cwd=str(ROOT))
        assert proc.returncode == 0, proc.stderr[-2000:]
        out = json.loads(proc.stdout)
        assert out["state"] == "done" and out["vehicle_profile"] == "arducopter", (out["abort_reason"], proc.stderr[-1500:])
        pushed = {}
        for axis in ("roll", "pitch"):  # the acceptance: both kept, better by the hover's index
            o = out["axes"][axis]
            assert o["decision"]["decision"] == "kept", o["decision"]
            # the same index the hover uses: IAE_d (rad s per unit of rate-controller output) of a torque step.
            # Default gains give ~1.2 (Ti/Kp of the angle loop ~ 1/(I ATC_ANG_P) = 1.6, less the P part);
            # the design must beat them by at least half, and its prediction hold within 25 % (KeepCriteria)
            assert o["after"]["IAE_d"] < 0.5 * o["before"]["IAE_d"], o["decision"]
            assert abs(o["after"]["IAE_d"] - o["predicted"]["IAE_d"]) <= 0.25 * o["predicted"]["IAE_d"], o["decision"]
            pushed.update(o["design"]["arducopter"]["params"])
            assert o["design"]["arducopter"]["problems"] == [], o["design"]["arducopter"]  # documented ranges
        # yaw: its torque step (two CCW motors) is ~20x weaker in output units and its mapping runs into the
        # documented ranges, so its prediction is looser: kept, or reverted with the reason, never left half-done
        yaw = out["axes"]["yaw"]
        assert yaw["decision"]["decision"] in ("kept", "reverted"), yaw["decision"]
        if yaw["decision"]["decision"] == "kept":
            assert yaw["after"]["IAE_d"] < yaw["before"]["IAE_d"]
            pushed.update(yaw["design"]["arducopter"]["params"])
        # the disturbance test is the SYSID mode's mixer chirp (any ArduCopter): one run per axis before and
        # after, and the SITL's SIM_ENGINE_MUL is never written
        dist = out["disturbance_test"]
        assert dist["method"] == "sysid", dist
        runs = [r for r in dist["runs"] if r["axis"] in ("roll", "pitch")]
        assert len(runs) == 4 and all("IAE_d" in r for r in runs), runs
        assert {out["axes"][r["axis"]]["before"]["IAE_d"] for r in runs} | {out["axes"][r["axis"]]["after"]["IAE_d"] for r in runs} \
            == {r["IAE_d"] for r in runs}  # the keep decision's IAE_d is the SYSID test's
        assert out["parameters"]["SIM_ENGINE_MUL"]["state"] == "original"
        # the designs were made in the air while the other axes flew, for the session's own arguments
        assert set(out["early_designs"]["used"]) >= {"roll", "pitch"}, out["early_designs"]
        # the take-off's and landing's parameters were set for the flight and are back at the firmware's defaults
        flight_params = {"LAND_ALT_LOW": 1000.0, "TKOFF_SLEW_TIME": 2.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_ACCEL_Z": 100.0}
        assert all(out["parameters"][n]["state"] == "original" for n in flight_params), \
            {n: out["parameters"][n] for n in flight_params}
        back, _ = _read(sitl, sorted(flight_params))
        assert all(_f32_equal(back[n], v) for n, v in flight_params.items()), back
        values, armed = _read(sitl, sorted(pushed) + ["GCS_PID_MASK", "SIM_ENGINE_FAIL"])
        assert not armed  # landed and disarmed by itself
        for name, want in pushed.items():
            assert _f32_equal(values[name], want), (name, values[name], want)
        backup = read_backup(out["backup"])
        assert values["GCS_PID_MASK"] == backup["GCS_PID_MASK"] and values["SIM_ENGINE_FAIL"] == 0
        # flight budget: 2 tests x 3 axes x 5 s = 30 s on an idle machine. At speed-up 5 every wall
        # second of command latency is 5 s of vehicle time, so a loaded machine stretches the phases
        # (seen: 84 s with a PX4 running beside): the budget is the one that matters to the user, under
        # a fifth of AUTOTUNE's ~440 s (bench/ardupilot.py measures the idle figure)
        assert out["vehicle_test_s"] < 88.0, (out["tests_s"], out["retested"])
        # where the armed seconds went: the phases add up to the armed time (each mark is one ATTITUDE
        # stamp, 20 ms at 50 Hz), which is the airborne time plus arming-to-take-off (< 2 s at the
        # firmware's spool-up); the tests' time is split by the session phase that flew them
        air = out["airborne"]
        phases = air["phases"]
        assert sum(p["armed_s"] for p in phases.values()) == pytest.approx(air["armed_s"], abs=0.05)
        assert out["flight_s"] - 0.05 <= air["armed_s"] <= out["flight_s"] + 2.0, (air["armed_s"], out["flight_s"])
        for name in ("take-off", "test", "re-test", "land"):
            assert phases[name]["armed_s"] > 0, (name, phases)
        # land between (auto, the default): after the test it lands iff the design timed on the ground costs
        # more armed s at the measured speed than a landing and a take-off; then the compute is on the ground
        first, last = out["land_between"]["decisions"]
        assert out["land_between"]["mode"] == "auto" and first["phase"] == "test" and last["land"], out["land_between"]
        assert first["land"] == (first["compute_armed_s"] > first["land_takeoff_s"]), first
        for name in ("test: data check", "design", "gate"):
            assert (phases[name]["armed_s"] == 0) == first["land"], (name, first, phases)
        assert phases["backup"]["armed_s"] == 0.0 and phases["landed"]["armed_s"] == 0.0
        assert air["compute_armed_s"] == pytest.approx(sum(phases[p]["armed_s"] for p in
                                                           ("test: data check", "re-test: data check", "identify",
                                                            "design", "gate") if p in phases))
        assert sum(out["tests_by_phase"].values()) == pytest.approx(out["vehicle_test_s"])
        assert set(out["tests_by_phase"]) == {"test", "re-test"}
        assert "design" in proc.stderr and "data check" in proc.stderr  # every phase has its progress line


def test_abort_mid_push_restores_every_parameter(tmp_path):
    from assistant.session import SessionConfig, TuneAborted, TuneSession
    from assistant.vehicles.arducopter.pipeline import ArduCopterPipeline, gate_constraints
    from assistant.vehicles.arducopter.profile import ArduCopterProfile
    from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle

    with ArduCopterSitl(SPEEDUP) as sitl:
        set_gcs_failsafe(sitl.connect_url, SPEEDUP)
        link = Link(sitl.connect_url, lost_after=5.0)
        vehicle = ArduCopterVehicle(link, tmp_path / "backup.json", profile=ArduCopterProfile())
        pipeline = ArduCopterPipeline(vehicle)

        def confirm(text: str) -> bool:  # right before the push: interrupt it after 5 of its ~22 sets
            client = vehicle.flight.params
            real_set, calls = client.set, [0]

            def interrupted_set(name: str, value: float) -> float:  # the fault: Ctrl-C in the middle of the push
                calls[0] += 1
                if calls[0] > 5:
                    client.set = real_set  # the restore writes normally
                    raise KeyboardInterrupt
                return real_set(name, value)

            client.set = interrupted_set
            return True

        session = TuneSession(vehicle, pipeline.as_pipeline(),
                              SessionConfig(axes=("roll", "pitch"), gate_constraints=gate_constraints(None), dm_min_fraction=None,
                                            timeout_s=300),
                              confirm=confirm)
        try:
            with pytest.raises(TuneAborted) as info:
                session.run()
        finally:
            vehicle.close()
        assert info.value.restored, info.value
        assert "interrupted" in info.value.reason
        assert len(vehicle.pushed & set(ALL_ATC)) >= 5  # the push had begun
        backup = read_backup(tmp_path / "backup.json")
        values, armed = _read(sitl, ALL_ATC + ["GCS_PID_MASK"])
        assert not armed
        for name in ALL_ATC + ["GCS_PID_MASK"]:
            assert _f32_equal(values[name], backup[name]), (name, values[name], backup[name])
