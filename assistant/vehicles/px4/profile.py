"""The PX4 vehicle profile: ``MC_*`` names and documented ranges, recognition, its defaults and its session.

The flight is :mod:`assistant.vehicles.px4.flight`, the session's vehicle
:mod:`~assistant.vehicles.px4.vehicle`, its numerics the shared cascade pipeline
(:mod:`assistant.vehicles.cascade_session`) with PX4's form (:mod:`~assistant.vehicles.px4.firmware`); this
module stays light (they are imported when a session is built) so that :mod:`assistant.vehicles`
can list it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from assistant.vehicles.base import ProfileError, SessionParts, VehicleProfile
from assistant.vehicles.px4.parameters import bounds as px4_bounds
from assistant.vehicles.px4.parameters import param_names as px4_param_names

__all__ = ["Px4Profile"]

_PX4 = 12  # MAV_AUTOPILOT_PX4
_MULTIROTORS = {2, 3, 4, 13, 14, 15}  # MAV_TYPE quad, coaxial, heli, hexa, octo, tricopter

#: Why yaw is not tuned on PX4 (said in the summary, and when ``--axes`` asks for it).
YAW_REASON = ("PX4's yaw attitude loop scales the yaw error by MC_YAW_WEIGHT inside the quaternion error and "
              "low-passes the yaw torque (MC_YAW_TQ_CUTOFF); the angle-P -> rate-PID cascade mavtune maps onto "
              "does not model either, so yaw is left as it is")


class Px4Profile(VehicleProfile):
    """PX4 on a multirotor: ``MC_<AX>_P`` -> ``MC_<AX>RATE_P/I/D/FF/K`` (``mc_att_control``, ``mc_rate_control``).

    The session's gains of an axis are its ``MC_*`` values (``parameters.param_names``); a design is
    mapped onto them by the cascade pipeline, whose ``MappedDesign`` carries them (``mapped`` is
    shared with the vehicle). Tests are flown one flight per ``test`` (take-off to landing), the
    data come from the vehicle's own ULog, downloaded after the landing.
    """

    name = "px4"
    proposes_from_logs = True
    description = "PX4 multicopter: MC_<AX>_P -> MC_<AX>RATE_P/I/D cascade (mc_att_control, mc_rate_control)"
    axes = ("roll", "pitch")
    structure = "foptd"
    concurrent_tests = True
    disturbance_injection = False
    disturbance_unit = "relative rise of two rotors' CA_ROTORn_CT (the allocator's torque step)"
    # PX4 applies an attitude set-point as a step, the rate loop settles in ~0.3 s; 10 deg steps stand
    # out of SIH's gyro noise (0.14 rad/s rms per sample); a x1.25 CT on two rotors is a torque step of
    # 11 % of the hover thrust times the arm (the peer's measured disturbance).
    # A test is a whole flight and a log download: the session's wall budget is 15 minutes, a test
    # phase 5 (a real vehicle at 1x: ~45 s airborne, the download ~2 s per MB).
    tune_defaults = {"axes": "roll,pitch", "settling": 0.3, "amplitude_deg": 10.0, "envelope_deg": 30.0,
                     "gm_min": 1.6, "rate": 50.0, "disturbance": 0.25, "timeout": 900.0}
    phase_timeouts = {"test": 300.0, "re-test": 300.0}
    per_axis_refused = None  # each axis's design rule set, gate rule set and refinement noise bound (session_parts)
    refused_options = {
        "disturbance_test": "PX4 has one disturbance test here, its peer README's method; sysid and engine are "
                            "ArduCopter's",
        "no_fly": "the tests are OFFBOARD attitude set-points, which need PX4 in OFFBOARD mode; a pilot on the "
                  "sticks takes it out of OFFBOARD",
    }

    def __init__(self, mapped: dict[str, dict[str, float]] | None = None) -> None:
        self.mapped = mapped if mapped is not None else {}

    @classmethod
    def matches(cls, autopilot: int, vehicle_type: int) -> bool:
        return autopilot == _PX4 and vehicle_type in _MULTIROTORS

    def check_axis(self, axis: str) -> str:
        if axis == "yaw":  # backed up and restored like the others, never designed
            return axis
        return super().check_axis(axis)

    def param_names(self, axis: str) -> tuple[str, ...]:
        return px4_param_names(self.check_axis(axis))

    def bounds(self, name: str) -> tuple[float, float]:
        try:
            return px4_bounds(name)
        except KeyError:
            return (-math.inf, math.inf)

    def gains_to_params(self, axis: str, gains: Mapping[str, float]) -> dict[str, float]:
        if all(k.startswith("MC_") for k in gains):
            return {k: float(v) for k, v in gains.items()}
        return dict(self.mapped.get(axis, {}))

    def params_to_gains(self, axis: str, params: Mapping[str, float]) -> dict[str, float]:
        return {n: float(params[n]) for n in self.param_names(axis) if n in params}

    def gains_from_design(self, axis: str, design: Any) -> dict[str, float]:
        """The ``MC_*`` values the cascade pipeline mapped ``design`` to (its ``params``)."""
        params = getattr(design, "params", None) or self.mapped.get(axis)
        if not params:
            raise ProfileError("PX4 designs are mapped by the cascade pipeline (they need the current MC_* values)")
        return {k: float(v) for k, v in params.items()}

    def controller(self, axis: str, gains: Mapping[str, float]) -> Any:
        from assistant.vehicles.px4.firmware import PX4_FIRMWARE

        return PX4_FIRMWARE.to_gains(axis, self.gains_to_params(axis, gains))

    def session_parts(self, link: Any, options: Mapping[str, Any], config: Any, settings: Any, *,
                      backup_path: Path, log_path: Path | None,
                      on_phase: Callable[[str], None] | None = None) -> SessionParts:
        """PX4's session: one flight per test (the vehicle lands while mavtune computes), the design on the
        angle plant of the identified rate plant mapped onto ``MC_*``, the gate on the mapped cascade
        (:func:`~assistant.vehicles.cascade_session.cascade_gate`). Yaw is refused with its reason."""
        from dataclasses import replace

        from assistant.vehicles.cascade_session import CascadePipeline, cascade_gate
        from assistant.vehicles.tune_options import axis_options
        from assistant.vehicles.px4.firmware import PX4_FIRMWARE
        from assistant.vehicles.px4.flight import Px4Plan
        from assistant.vehicles.px4.vehicle import Px4Vehicle

        if "yaw" in config.axes:
            raise ProfileError(f"--axes yaw: not tuned on {self.name}: {YAW_REASON}")
        given = options.get("given", frozenset())
        try:
            plan = Px4Plan(amplitude=math.radians(float(options["amplitude_deg"])),
                           envelope=math.radians(float(options["envelope_deg"])),
                           disturbance=float(options["disturbance"]))
        except ValueError as exc:
            raise ProfileError(f"test plan on {self.name}: {exc}") from None
        vehicle = Px4Vehicle(link, backup_path, profile=self, plan=plan, rate_hz=float(options["rate"]),
                             connect_timeout=float(options["connect_timeout"]),
                             restore_budget_s=float(options["restore_budget"]), log_path=log_path,
                             land_between=bool(options["land_between"]), on_phase=on_phase,
                             pilot_on_sticks=bool(options["pilot_on_sticks"]))
        # --noise-max bounds the flown loop, PX4's cascade refined on its own loop: max|C_w S|, torque set-point per
        # rad/s of gyro noise (docs/px4.md); the design on the angle plant, only the refinement's start, keeps its
        # own default noise bound (a figure per 0.04 deg angle step, not the gyro's)
        def noise_of(opts: Mapping[str, Any]) -> float | None:
            return float(opts["noise_max"]) if "noise_max" in opts["given"] and opts["noise_max"] is not None else None

        def gate_given(opts: Mapping[str, Any]) -> dict[str, Any]:
            return {k: opts[k] for k in ("dm_min", "gm_min", "ms_max") if k in opts["given"]}

        def design_rules(c: Any, opts: Mapping[str, Any]) -> Any:
            if noise_of(opts) is None:
                return c
            from tuning.filters import DEFAULT_EFFORT_NOISE_MAX_V

            return replace(c, noise_max_V=DEFAULT_EFFORT_NOISE_MAX_V, effort_noise_max_V=DEFAULT_EFFORT_NOISE_MAX_V)

        options = {**options, "given": given}
        per_axis = {a: axis_options(options, a) for a in config.axes}  # each axis's own --ms-max/--noise-max
        # retest_r2 0: an axis whose rate fit fails outright (e.g. a negative gain) is flown again in the air; a low
        # R² alone is SIH's gyro noise, judged against the data's own noise later (identify)
        # the axes of one pass are fitted and designed side by side while the vehicle hovers in Hold
        side_by_side = len(config.axes) if config.concurrent and len(config.axes) > 1 else 0
        # an axis without its --ms-max is held no less robust than the gains in force (PX4's defaults run at Ms
        # 1.5-1.6 on the identified plant, above the generic 1.4 under which nothing improves on them)
        pipeline = CascadePipeline(vehicle, PX4_FIRMWARE, settings=settings, force=bool(options["force"]),
                                   noise_max={a: noise_of(o) for a, o in per_axis.items()}, retest_r2=0.0,
                                   ms_in_force=frozenset(a for a, o in per_axis.items() if "ms_max" not in o["given"]),
                                   workers=min(side_by_side, os.cpu_count() or 1) if side_by_side else 0)
        timeouts = {**config.phase_timeouts, **self.phase_timeouts}
        config = replace(config, constraints=design_rules(config.constraints, options),
                         gate_constraints=cascade_gate(config.constraints, gate_given(options)),
                         axis_constraints={a: design_rules(c, per_axis[a]) for a, c in config.axis_constraints.items()},
                         axis_gate_constraints={a: cascade_gate(c, gate_given(per_axis[a]))
                                                for a, c in config.axis_constraints.items()},
                         phase_timeouts=timeouts)
        return SessionParts(vehicle=vehicle, pipeline=pipeline.as_pipeline(), config=config,
                            summary=lambda: {**vehicle.summary(), "not_tuned": {"yaw": YAW_REASON}})

    @classmethod
    def writes_log(cls, source: str) -> bool:
        return str(source).lower().endswith(".ulg")

    def propose_from_log(self, source: str, progress: Callable[[str], None] | None = None,
                         identified: Any = None) -> dict[str, Any] | None:
        """``MC_*`` proposals for a ULog (:func:`~assistant.vehicles.px4.analysis.propose_mc`, its own fit); yaw: why not."""
        from assistant.vehicles.px4.analysis import propose_mc

        if not self.writes_log(source):
            return None
        if progress is not None:
            progress("PX4: rate loops and MC_* proposal")
        try:
            out = propose_mc(source, self.axes)
        except (OSError, ValueError, KeyError) as exc:
            return {"error": f"no MC_* proposal: {exc}"}
        out["yaw"] = {"error": f"not proposed: {YAW_REASON}"}
        return out
