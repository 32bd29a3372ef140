"""Helpers for tests and benches that tune the real ArduCopter SITL: what a user does before a tune.

The bundled firmware boots with ``FS_GCS_ENABLE`` 0 (GCS failsafe off), which ``mavtune tune``
refuses to fly; a user sets it first with ``mavtune params set``, and so do the tests.
``FS_GCS_TIMEOUT`` is in vehicle seconds while mavtune's GCS heartbeat comes once a *wall* second:
at a SITL speed-up of 5 the firmware's 5 s would be one wall second, and a busy machine's late
heartbeat would land the vehicle mid-tune (seen). So the timeout is scaled by the speed-up, as PX4's
SITL start script scales ``COM_DL_LOSS_T``: 5 s of wall clock, as on a real vehicle.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


from assistant.vehicles.arducopter.sitl import SitlNotFound, find_arducopter
from testkit.peers import find_peer, requires
from testkit.zygote import run as cli_run


PEER, PEER_MISSING = find_peer(find_arducopter, SitlNotFound)  # the firmware, or why it is not found
requires_arducopter = requires(PEER, PEER_MISSING)

__all__ = ["LAND", "GCS_TIMEOUT_WALL_S", "TUNED_ROLL", "set_gcs_failsafe", "sysid_vs_engine"]

ROOT = Path(__file__).resolve().parents[1]
LAND = 5  # FS_GCS_ENABLE 5: land when the GCS link is lost
GCS_TIMEOUT_WALL_S = 5.0  # the firmware's default FS_GCS_TIMEOUT, in wall seconds


def set_gcs_failsafe(url: str, speedup: float, value: int = LAND, timeout: float = 60.0) -> float:
    """``mavtune params set FS_GCS_ENABLE=value FS_GCS_TIMEOUT=5*speedup --connect url``, as a user runs it.

    Returns the ``FS_GCS_TIMEOUT`` set (vehicle s); AssertionError if the command fails.
    """
    gcs_timeout = min(120.0, GCS_TIMEOUT_WALL_S * float(speedup))  # the parameter's documented maximum
    proc = cli_run(["params", "set", f"FS_GCS_ENABLE={value}",
                           f"FS_GCS_TIMEOUT={gcs_timeout:g}", "--connect", url, "--json"], timeout=timeout, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-1000:]
    out = json.loads(proc.stdout)
    assert out["params"]["FS_GCS_ENABLE"] == value and out["params"]["FS_GCS_TIMEOUT"] == gcs_timeout, out
    return gcs_timeout


#: What ``mavtune tune --axes roll`` left on the SITL (docs/ardupilot.md), for tests and benches of the tuned loop.
TUNED_ROLL = {"ATC_ANG_RLL_P": 11.4, "ATC_RAT_RLL_P": 0.0926, "ATC_RAT_RLL_I": 1.084, "ATC_RAT_RLL_D": 0.00061,
              "ATC_RAT_RLL_FLTD": 100.0, "ATC_ACCEL_R_MAX": 129960.0, "ATC_INPUT_TC": 0.103}


def sysid_vs_engine(url: str, sets: dict[str, dict[str, float]], backup_dir: Path,
                    t_rec: float | None = None) -> dict[str, tuple[float, Any]]:
    """Fly roll's step with the SIM_ENGINE_MUL torque step, then the step with the SYSID mixer chirp from its
    return (as a tune flies it: ``CopterFlight.step_test`` with ``sysid``), for each gain set.

    The SYSID estimate takes the rate plant of its own record's step, as the tune's pipeline does. One flight
    (arm, take off, the sets in order, land) on the SITL at ``url``, the GCS failsafe set.
    Returns per set ``(IAE_d of the torque step as the pipeline measures it, SysidResult)``, both per
    unit of rate-controller output over the torque step's 1.5 s. ``t_rec`` (s) is the sweep's length
    (``SysidPlan``'s default when None).
    """
    from assistant.ardupilot_model import param_names
    from assistant.link import Link
    from assistant.vehicles.arducopter.flight import CopterFlight, StepPlan, SysidPlan
    from assistant.vehicles.arducopter.pipeline import ArduCopterPipeline
    from assistant.vehicles.arducopter.profile import ArduCopterProfile
    from assistant.vehicles.arducopter.sysid import estimate
    from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle

    out: dict[str, tuple[float, Any]] = {}
    with Link(url, lost_after=5.0) as link:
        link.wait_vehicle(10.0)
        flight = CopterFlight(link, speed_floor=1.0)
        flight.request_streams(50.0)
        flight.params.set("GCS_PID_MASK", 7)
        gyro_filter_hz = flight.params.get_many(["INS_GYRO_FILTER"])["INS_GYRO_FILTER"]
        # the pipeline's own measurement of the torque step (plant-equation size, IAE_d per unit)
        pipeline = ArduCopterPipeline(ArduCopterVehicle(link, backup_dir / "b.json", profile=ArduCopterProfile()))
        flight.arm()
        flight.takeoff(10.0)
        for name, gains in sets.items():
            for k, v in gains.items():
                flight.params.set(k, v)
            params = flight.params.get_many(param_names("roll"))
            rec = flight.step_test("roll", StepPlan())
            rec.parts["gains"] = params  # type: ignore[assignment]
            chirped = flight.step_test("roll", StepPlan(), sysid=SysidPlan() if t_rec is None else SysidPlan(t_rec=t_rec))
            flight.finish_sysid()
            assert chirped.sysid is not None
            pipeline.disturbance_eq.clear()  # each set's own torque-step size
            engine = pipeline.measure("roll", rec).IAE_d
            assert engine is not None and rec.t_dist is not None
            out[name] = (engine, estimate(chirped.sysid, pipeline._fit_rate(chirped), pipeline._atc("roll", params)[1],
                                          duration=rec.t_off - rec.t_dist, gyro_filter_hz=gyro_filter_hz))
        flight.land()
    return out
