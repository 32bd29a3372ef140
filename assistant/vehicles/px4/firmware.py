"""PX4's cascade in the vocabulary of :class:`assistant.vehicles.cascade_session.Firmware`: ``MC_*`` <-> ``CascadeGains``.

``mc_att_control`` gives ``ω_sp = MC_<AX>_P · e`` (limited to ``MC_<AX>RATE_MAX``); ``mc_rate_control``
gives ``torque = K·(P·e + I∫e − D·dω/dt) + FF·ω_sp`` on the gyro low-passed at ``IMU_GYRO_CUTOFF``
(2nd order), the derivative low-passed again at ``IMU_DGYRO_CUTOFF`` (1st order), at the rate of
``vehicle_angular_velocity`` (``IMU_INTEG_RATE``, 250 Hz on SIH): ``tuning.cascade.PX4`` at that rate.
The filters are shared by all axes and are read, never written; ``K`` is kept, P/I/D mapped. The
rate plant is identified up to ``vehicle_angular_velocity``, after the gyro filter, so that filter
is part of the identified plant and not applied again; the D-term filter is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from assistant.vehicles.px4.parameters import PARAMS, axis_params, bounds, check_params, param_names

__all__ = ["PX4_FIRMWARE", "Px4Firmware"]


class Px4Firmware:
    """The :class:`~assistant.vehicles.cascade_session.Firmware` of PX4 multicopters (see module doc)."""

    name = "px4"
    # PX4's defaults on SIH ring for ~5 s after the settle test's torque step (angle P 4, a slow
    # integrator): 4 s (ArduPilot's window) calls them unsettled; 8 s separates them from a limit cycle.
    settle_s = 8.0

    def param_names(self, axis: str) -> tuple[str, ...]:
        return param_names(axis)

    def form(self, axis: str, params: Mapping[str, float]) -> Any:
        from tuning.cascade import PX4

        rate = float(params.get("IMU_INTEG_RATE", PX4.loop_hz))
        return PX4.at_rate(rate) if math.isfinite(rate) and rate > 0 else PX4

    def to_gains(self, axis: str, params: Mapping[str, float]) -> Any:
        from tuning.cascade import CascadeGains

        names = axis_params(axis)

        def get(role: str) -> float:
            name = names[role]
            return float(params.get(name, PARAMS[name].default))

        def context(name: str) -> float:
            return float(params.get(name, PARAMS[name].default if name in PARAMS else 0.0))

        # No gyro filter here: the rate plant is identified up to vehicle_angular_velocity, the gyro already
        # low-passed at IMU_GYRO_CUTOFF, the same signal the controller gets; the filter is in the plant
        # (its delay and lag). The derivative's own IMU_DGYRO_CUTOFF filter comes on top of it.
        return CascadeGains(ang_p=get("att_P"), P=get("P"), I=get("I"), D=get("D"), FF=get("FF"), K=get("K"),
                            filt_gyro_hz=0.0, filt_d_hz=context("IMU_DGYRO_CUTOFF"),
                            imax=get("int_lim"), rate_max=math.radians(get("rate_max")))

    def to_params(self, axis: str, gains: Any) -> dict[str, float]:
        names = axis_params(axis)
        return {names["att_P"]: float(gains.ang_p), names["P"]: float(gains.P), names["I"]: float(gains.I),
                names["D"]: float(gains.D), names["FF"]: float(gains.FF), names["K"]: float(gains.K),
                names["int_lim"]: float(gains.imax), names["rate_max"]: math.degrees(gains.rate_max)}

    def map_bounds(self, axis: str, force: bool) -> dict[str, tuple[float, float]]:
        names = axis_params(axis)
        if force:
            return {"ang_p": (0.5, 20.0), "P": (0.0, math.inf), "I": (0.0, math.inf), "D": (0.0, math.inf)}
        return {"ang_p": bounds(names["att_P"]), "P": bounds(names["P"]), "I": bounds(names["I"]),
                "D": bounds(names["D"])}

    def check(self, params: Mapping[str, float]) -> list[str]:
        return check_params(params)


PX4_FIRMWARE = Px4Firmware()
