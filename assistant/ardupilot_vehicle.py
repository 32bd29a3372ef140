"""ArduCopter in a tune session: the vehicle (flight, tests, verified pushes, restore) and the pipeline.

- **Vehicle** (:class:`ArduCopterVehicle`, a ``VehicleLike``): backs up every ``ATC_*`` parameter
  it may change (and the ones it sets for the test: ``GCS_PID_MASK``, ``SIM_ENGINE_*``), arms in
  GUIDED and takes off before the first test (unless ``fly=False``: the pilot flies, mavtune only
  commands the tests), flies attitude steps and torque steps per axis, pushes ``ATC_*`` values
  each verified by its echo, restores on abort, and lands at ``close``.
- **Pipeline** (:class:`ArduCopterPipeline`): identifies the rate plant ``b0/(s+a0) e^{-Ls}``
  from the rate controller's output to the body rate, designs the paper's 2-DOF PID on the angle
  plant ``b0/(s(s+a0)) e^{-Ls}`` (``tuning.design``), maps it onto ``ATC_ANG_P`` and
  ``ATC_RAT_P/I/D`` (:func:`assistant.ardupilot_model.map_design`), and judges the mapped loop as
  the firmware runs it (margins, the 400 Hz simulation).

The session passes the design's ``PID2DOF`` fields around; the vehicle keeps the ``ATC_*``
values each design maps to and pushes those. Yaw is tuned the same way (a yaw attitude step,
a yaw torque step from the two counter-clockwise motors) with a slower reference (0.5 s).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from assistant.ardupilot_flight import CopterFlight, CopterRecord, FlightError, StepPlan
from assistant.ardupilot_model import (
    AtcAxis,
    ap_margins,
    axis_from_params,
    axis_to_params,
    check_ranges,
    map_design,
    param_names,
    settles,
    simulate_ap,
)
from assistant.evaluation import Measured, measure
from assistant.link import Link, LinkError
from assistant.params import ParamError, write_backup
from assistant.profiles.arducopter import ArduCopterProfile, is_arducopter
from assistant.profiles.base import VehicleProfile
from assistant.session import Pipeline

__all__ = ["TEST_PARAMS", "ArduCopterPipeline", "ArduCopterVehicle", "cli_session", "is_arducopter"]

TEST_PARAMS = ("GCS_PID_MASK", "SIM_ENGINE_MUL", "SIM_ENGINE_FAIL")


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(v)))[0]


class ArduCopterVehicle:
    """``VehicleLike`` for ArduCopter over one link (see module doc).

    Parameters
    ----------
    link : Link
        The link (opened by ``connect`` if not yet).
    backup_path : str or Path
        Where the JSON backup of every parameter it may change goes, before any change.
    plan : StepPlan, optional
        Roll/pitch test: attitude step and torque step. Default ``StepPlan()``.
    fly : bool, optional
        Arm, take off before the first test and land at ``close``. Default True.
    altitude_m : float, optional
        Take-off altitude. Default 10.
    rate_hz : float, optional
        Telemetry rate (vehicle time). Default 50.
    speed_floor : float, optional
        Slowest vehicle-time speed assumed for wall deadlines. Default 0.5.
    sitl : bool, optional
        The vehicle is ArduPilot's SITL (the torque step needs ``SIM_ENGINE_*``). Default: when
        ``SIM_ENGINE_MUL`` exists.
    on_phase : callable or None, optional
    """

    def __init__(self, link: Link, backup_path: str | Path, *, plan: StepPlan | None = None, fly: bool = True,
                 altitude_m: float = 10.0, rate_hz: float = 50.0, speed_floor: float = 0.5,
                 sitl: bool | None = None, on_phase: Callable[[str], None] | None = None) -> None:
        self.link = link
        self.backup_path = Path(backup_path)
        self.plan = plan or StepPlan()
        self.fly = fly
        self.altitude_m = altitude_m
        self.rate_hz = rate_hz
        self.speed_floor = speed_floor
        self.sitl = sitl
        self.on_phase = on_phase
        self.flight: CopterFlight | None = None
        self.mapped: dict[str, dict[str, float]] = {}  # axis -> ATC values of the design the session pushes
        self.profile: VehicleProfile = ArduCopterProfile(self.mapped)
        self.original: dict[str, float] = {}
        self.pushed: set[str] = set()
        self.current: dict[str, float] = {}
        self.test_vehicle_s = 0.0
        self.tests_s: list[float] = []
        self.flying = False
        self.close_problems: list[str] = []
        self.design_fields: dict[str, dict[str, float]] = {}  # axis -> the design the mapped values came from
        # quality(record) -> bool: whether a test's data are usable (the pipeline's rate fit); retried once
        self.quality: Callable[[CopterRecord], bool] | None = None
        self.quality_retries = 1
        self.retested: list[str] = []  # axes whose test was flown again
        self.fail_after_sets: int | None = None  # fault injection for tests: raise after this many sets
        self._sets = 0

    # --- VehicleLike ---------------------------------------------------------------------
    def connect(self) -> None:
        self.link.open()
        self.link.wait_vehicle(10.0)
        self.flight = CopterFlight(self.link, speed_floor=self.speed_floor, on_phase=self.on_phase)
        self.flight.request_streams(self.rate_hz)
        self.flight.now()
        if self.sitl is None:
            try:
                self.flight.params.get("SIM_ENGINE_MUL")
                self.sitl = True
            except TimeoutError:
                self.sitl = False
        if not self.sitl and self.plan.disturbance:
            self.plan = StepPlan(**{**self.plan.__dict__, "disturbance": 0.0})  # no torque step on a real vehicle

    @property
    def telemetry(self) -> Any:
        return None if self.flight is None else self.flight.telemetry

    def backup(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        """Read and write to the backup file every parameter mavtune may change; returns them per axis."""
        axes = tuple(axes)
        names = sorted({n for a in ("roll", "pitch", "yaw") for n in param_names(a)})
        names += [n for n in TEST_PARAMS if self.sitl or n == "GCS_PID_MASK"]
        params = self._flight().params.get_many(names)
        write_backup(self.backup_path, params, source=self.link.url)
        self.original = dict(params)
        self.current = dict(params)
        if int(params.get("GCS_PID_MASK", 0)) & 7 != 7:
            self._set({"GCS_PID_MASK": float(int(params["GCS_PID_MASK"]) | 7)})
        return {a: {n: params[n] for n in param_names(a)} for a in axes}

    def push(self, gains: Mapping[str, Mapping[str, float]], label: str = "tuned") -> None:
        """Push each axis's ``ATC_*`` values: the mapped design (``tuned``) or parameter values (``original``)."""
        values: dict[str, float] = {}
        for axis, g in gains.items():
            if all(k.startswith("ATC_") for k in g):
                values.update(g)
            else:
                if axis not in self.mapped:
                    raise ParamError(f"{axis}: no ATC mapping for the design (design first)")
                values.update(self.mapped[axis])
        self._set(values)

    def read_gains(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        """The design fields of each axis whose pushed ``ATC_*`` values all read back unchanged.

        An axis whose values read back differently returns its parameter values instead, which
        the session's verify reports as a mismatch.
        """
        out = {}
        for axis in axes:
            names = param_names(axis)
            got = self._flight().params.get_many(names)
            want = self.mapped.get(axis, {})
            if want and all(_f32(got[n]) == _f32(want[n]) for n in want):
                out[axis] = dict(self.design_fields.get(axis, {}))
            else:
                out[axis] = got
        return out

    def test(self, axes: Iterable[str], plan: Any = None) -> dict[str, Any]:
        flight = self._flight()
        if self.fly and not self.flying:
            flight.arm()
            flight.takeoff(self.altitude_m)
            self.flying = True
        gains = {a: dict(self.current) for a in axes}
        t0 = flight.now()
        records = {}
        for axis in axes:
            rec = flight.step_test(axis, self.plan)
            for _ in range(self.quality_retries):  # data a rate fit cannot explain: fly that axis again
                if self.quality is None or self.quality(rec):
                    break
                self.retested.append(axis)
                if self.on_phase is not None:
                    self.on_phase(f"{axis}: test data not consistent (rate-plant fit), flying it again")
                rec = flight.step_test(axis, self.plan)
            rec.parts["gains"] = gains[axis]  # type: ignore[assignment]
            records[axis] = rec
        spent = flight.now() - t0
        self.test_vehicle_s += spent
        self.tests_s.append(spent)
        return records

    def restore(self) -> None:
        """Torque step off, level, every changed parameter back (verified); raises if one does not go back."""
        flight = self._flight()
        for p in flight.make_safe():
            self.close_problems.append(f"make safe: {p}")
        self.fail_after_sets = None
        self._set({n: v for n, v in self.original.items() if n in self.pushed}, restoring=True)

    def check(self) -> None:
        self.link.check()

    # --- extras -------------------------------------------------------------------------------
    def restore_test_params(self) -> None:
        """Put back what the test itself changed (GCS_PID_MASK, SIM_ENGINE_*), not the tuned gains."""
        back = {n: self.original[n] for n in TEST_PARAMS if n in self.original and n in self.pushed}
        if back:
            self._set(back, restoring=True)

    def close(self) -> None:
        """Land (if we flew) and put back the test's own parameters; problems are collected, not raised."""
        flight = self.flight
        if flight is not None and not self.link.lost:
            try:
                flight.make_safe()
                if self.flying:
                    flight.land()
                    self.flying = False
                self.restore_test_params()
            except (FlightError, LinkError, TimeoutError, ParamError) as exc:
                self.close_problems.append(f"close: {exc}")
            flight.telemetry.close()
        self.link.close()

    @property
    def flight_s(self) -> float:
        return 0.0 if self.flight is None else self.flight.flight_s

    def _flight(self) -> CopterFlight:
        if self.flight is None:
            raise LinkError("vehicle not connected (call connect first)")
        return self.flight

    def _set(self, values: Mapping[str, float], restoring: bool = False) -> None:
        client = self._flight().params
        for name, value in values.items():
            if self.fail_after_sets is not None and self._sets >= self.fail_after_sets:
                raise KeyboardInterrupt  # injected: an interruption in the middle of a push
            self.pushed.add(name)
            self._sets += 1
            self.current[name] = client.set(name, value)


@dataclass
class ArduCopterPipeline:
    """Identification, design, mapping and judgement for ArduCopter (see module doc).

    Parameters
    ----------
    vehicle : ArduCopterVehicle
        Where the current ``ATC_*`` values and the mapped designs live.
    settling : float, optional
        Angle set-point settling time of the reference model, s. Default 0.3.
    force : bool, optional
        Map outside the documented ranges. Default False.
    min_fit_r2 : float, optional
        Smallest acceptable R² of the rate-plant fit. Default 0.95.
    method : {"ude-opt", "paper"}, optional
        ``tuning.design``'s method: the optimized UDE design (default: it minimizes the simulated
        IAE_d under Ms <= 1.4, PM, DM and both gain margins; on the SITL its mapped loop keeps PM ~39 deg,
        GM ~3.4 with the same IAE_d as the paper's rule at GM 1.6) or the paper's Table 1 with the
        automatic T.
    gm_min : float, optional
        Gain margin the automatic T of the paper's rule must keep on the design model. Default 1.6:
        on the identified SITL plant the mapped loop then has GM 1.86, PM 41 deg, DM 12 ms, against
        GM 2.03, PM 23 deg, DM 7.5 ms for AUTOTUNE's result on the same model (the hover's 2 costs
        about 40 % of the disturbance rejection).
    """

    vehicle: ArduCopterVehicle
    settling: float = 0.3
    force: bool = False
    min_fit_r2: float = 0.95
    gm_min: float = 1.6
    method: str = "ude-opt"
    yaw_settling: float = 0.5
    identified: dict[str, Any] = field(default_factory=dict)
    rate_models: dict[str, dict[str, float]] = field(default_factory=dict)
    designs: dict[str, Any] = field(default_factory=dict)
    mappings: dict[str, Any] = field(default_factory=dict)
    disturbance_eq: dict[str, float] = field(default_factory=dict)
    predictions: dict[str, Any] = field(default_factory=dict)
    _axis_of_model: dict[int, str] = field(default_factory=dict, repr=False)
    _fits: dict[int, Any] = field(default_factory=dict, repr=False)  # id(record) -> (record, fit, rate plant)

    def __post_init__(self) -> None:
        self.vehicle.quality = self.usable

    def usable(self, rec: CopterRecord) -> bool:
        """Whether the rate plant fits ``rec``'s step with R² >= 0.98 (clean SITL tests give > 0.997; the bad
        ones seen on a loaded machine, with PID_TUNING stamps off by a telemetry period, 0.88-0.95)."""
        from identification import IdentificationError

        try:
            self._fit_rate(rec)
        except (IdentificationError, ValueError):
            return False
        return bool(self._fits[id(rec)][1].fit_r2 >= max(self.min_fit_r2, 0.98))

    def as_pipeline(self) -> Pipeline:
        return Pipeline(identify=self.identify, design=self.design, assess=self.assess, predict=self.predict,
                        measure=self.measure)  # no use_profile: the mapping needs the vehicle's current values

    # --- measuring -------------------------------------------------------------------------
    def _d_eq(self, rec: CopterRecord) -> float:
        """The torque step in rate-controller output units, from the plant equation.

        With the rate plant ``ω' = -a0 ω + b0 (u(t - L) + d)`` fitted on the record's step part,
        ``d = (ω' + a0 ω)/b0 - u(t - L)`` averaged over the last 60 % of the torque step: right
        whatever the gains, also while the loop is still recovering (the output's shift alone
        is not the torque until the integral has settled: 2.5x off on yaw with the default gains).
        Taken once per axis, from the first test (same motors, same thrust fraction every time).
        """
        if rec.t_dist is None:
            raise ValueError(f"{rec.axis}: the test had no torque step")
        if rec.axis not in self.disturbance_eq:
            rate = self._fit_rate(rec)
            t, u, w = rec.t, rec.u, rec.rate
            win = (t >= rec.t_dist + 0.4 * (rec.t_off - rec.t_dist)) & (t < rec.t_off)
            if win.sum() < 5:
                raise ValueError(f"{rec.axis}: too few samples in the torque step")
            u_delayed = np.interp(t - rate["L"], t, u)
            d = (np.gradient(w, t) + rate["a0"] * w) / rate["b0"] - u_delayed
            self.disturbance_eq[rec.axis] = float(np.mean(d[win]))
        return self.disturbance_eq[rec.axis]

    def _fit_rate(self, rec: CopterRecord) -> dict[str, float]:
        """The rate plant of ``rec``'s step part (cached per record)."""
        from identification import StepData, fit_axis

        key = id(rec)
        if key not in self._fits:
            sel = rec.t < (rec.t_dist if rec.t_dist is not None else rec.t_end)
            data = StepData(t=rec.t[sel], u=rec.u[sel], y=rec.rate[sel], r=rec.rate_target[sel],
                            d=np.zeros(int(sel.sum())), axis=rec.axis, source="arducopter PID_TUNING")
            ident = fit_axis(data, "foptd")
            m = ident.model
            # the fitted delay is the one after the held telemetry samples: add the hold back (the
            # firmware's output is not held at the telemetry rate)
            L = float(m.L + ident.extra.get("hold_delay", 0.0))
            self._fits[key] = (rec, ident, {"b0": float(m.b0), "a0": float(m.a0), "L": L})
        return self._fits[key][2]

    def measure(self, rec: CopterRecord) -> Measured:
        """The hover's indices: IAE etc. over the step (up and back), IAE_d per unit output over the torque step."""
        if rec.t_dist is None:
            return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_end, amplitude=rec.amplitude)
        d = self._d_eq(rec)
        return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_off, amplitude=rec.amplitude,
                       t_dist=rec.t_dist, volts=d)

    # --- identify / design ---------------------------------------------------------------------
    def identify(self, rec: CopterRecord) -> tuple[Any, dict[str, Any]]:
        from identification import PlantModel

        rate = self._fit_rate(rec)
        ident = self._fits[id(rec)][1]
        if not math.isfinite(ident.fit_r2) or ident.fit_r2 < self.min_fit_r2:
            raise ValueError(f"rate-plant fit R² {ident.fit_r2:.3f} below {self.min_fit_r2:g}")
        L = rate["L"]
        self.identified[rec.axis] = ident
        self.rate_models[rec.axis] = rate
        angle = PlantModel.from_tf([rate["b0"]], [1.0, rate["a0"], 0.0], L)
        self._axis_of_model[id(angle)] = rec.axis
        info = {"b0": rate["b0"], "a0": rate["a0"], "L": L, "fit_r2": float(ident.fit_r2),
                "structure": "foptd (rate) -> b0/(s(s+a0)) e^-Ls (angle)", "warnings": list(ident.warnings)}
        return angle, info

    def design(self, model: Any) -> tuple[dict[str, float], dict[str, Any]]:
        from tuning import ReferenceModel, design

        axis = self._axis_of_model[id(model)]
        settling = self.yaw_settling if axis == "yaw" else self.settling  # yaw: 20x less torque per unit output
        result = design(model, ReferenceModel.from_settling(settling), method=self.method, T="auto", gm_min=self.gm_min)
        pid = result.pid.to_dict()
        current = axis_from_params(axis, self.vehicle.current)
        ref_tc = self.settling / 5.83 * 2.0  # critically damped reference: 2 % settling = 5.83/wm; TC ~ 2/wm (shared)
        envelope = abs(self.vehicle.plan.amplitude) * 0.5
        mapping = map_design(pid, current, wc=result.margins.wc, input_tc=ref_tc, force=self.force,
                             envelope_rad=envelope)
        if mapping.problems and not self.force:
            raise ValueError("mapping outside the documented ranges: " + "; ".join(mapping.problems))
        self.designs[axis] = result
        self.mappings[axis] = mapping
        self.vehicle.mapped[axis] = axis_to_params(axis, mapping.gains)
        if axis == "pitch":  # one ATC_INPUT_TC for all axes: roll's mapping sets it, pitch's agrees
            self.vehicle.mapped[axis]["ATC_INPUT_TC"] = self.vehicle.mapped.get("roll", {}).get(
                "ATC_INPUT_TC", self.vehicle.mapped[axis]["ATC_INPUT_TC"])
        self.vehicle.design_fields[axis] = dict(pid)
        info = result.to_dict()
        info["arducopter"] = {"params": self.vehicle.mapped[axis], **mapping.to_dict(),
                              "design_margins": {"PM_deg": result.margins.pm_deg, "DM_s": result.margins.dm_s,
                                                 "GM_upper": result.margins.gm_upper, "wc": result.margins.wc}}
        return pid, info

    def _axis_for(self, model: Any) -> str:
        return self._axis_of_model[id(model)]

    def assess(self, model: Any, pid: dict[str, float]) -> dict[str, Any]:
        """Margins of the loop the firmware will run with the mapped values (not of the design)."""
        axis = self._axis_for(model)
        g = self.mappings[axis].gains
        m = ap_margins(self.rate_models[axis], g)
        stable = settles(self.rate_models[axis], g)
        problems = check_ranges(self.vehicle.mapped[axis])
        return {"stable": stable and not (problems and not self.force), "GM": m["GM"], "PM_deg": m["PM_deg"],
                "DM_s": m["DM_s"], "Ms": m["Ms"], "wc": m["wc"], "range_problems": problems}

    def simulate(self, axis: str, g: AtcAxis, rec: CopterRecord) -> dict[str, np.ndarray]:
        t0 = rec.t[0]
        kw: dict[str, Any] = {}
        if rec.t_dist is not None:
            kw = {"dist": self._d_eq(rec), "t_dist": rec.t_dist - t0, "t_off": rec.t_off - t0}
        return simulate_ap(self.rate_models[axis], g, t_end=rec.t_end - t0, amplitude=rec.amplitude,
                           t_step=rec.t_step - t0, t_back=rec.t_back - t0, **kw)

    def predict(self, model: Any, pid: dict[str, float], rec: CopterRecord) -> Measured:
        axis = self._axis_for(model)
        sim = self.simulate(axis, self.mappings[axis].gains, rec)
        self.predictions[axis] = sim
        t0 = rec.t[0]
        if rec.t_dist is None:
            return measure(sim["t"], sim["r"], sim["y"], sim["u"], t_step=rec.t_step - t0, t_off=rec.t_end - t0,
                           amplitude=rec.amplitude)
        return measure(sim["t"], sim["r"], sim["y"], sim["u"], t_step=rec.t_step - t0, t_off=rec.t_off - t0,
                       amplitude=rec.amplitude, t_dist=rec.t_dist - t0, volts=self._d_eq(rec))


def _telemetry_rate(asked: float) -> float:
    """50 Hz unless asked otherwise: at 100 Hz the firmware's stream scheduler sometimes sends
    PID_TUNING after the next ATTITUDE, so its vehicle-time stamp jitters by a period (one rate
    fit in eight then found L 18 ms, R² 0.95; at 50 Hz eight of eight gave 12.7-13.4 ms, R² > 0.997)."""
    return 50.0 if asked == 100.0 else float(min(asked, 100.0))


def cli_session(link: Link, args: Any, config: Any, backup_path: Path,
                on_phase: Callable[[str], None] | None = None) -> tuple[ArduCopterVehicle, ArduCopterPipeline, Any]:
    """The vehicle, pipeline and session config of ``mavtune tune`` on an ArduCopter.

    The hover's step plan and delay-margin floor do not apply: the test is :class:`StepPlan`
    (10 deg attitude steps, a 10 % thrust loss on one motor on SITL) and the delay margin must
    be at least 5 ms (the identified delay is about 12 ms; the design asks for half of it).
    """
    from dataclasses import replace

    from assistant.session import GateLimits

    step_deg = getattr(args, "amplitude_deg", 5.0)
    amplitude = math.radians(10.0 if step_deg == 5.0 else step_deg)  # the hover's default 5 deg -> 10 deg here
    plan = StepPlan(amplitude=amplitude, envelope=math.radians(max(getattr(args, "envelope_deg", 30.0), 30.0)))
    vehicle = ArduCopterVehicle(link, backup_path, plan=plan, fly=not getattr(args, "no_fly", False),
                                rate_hz=_telemetry_rate(getattr(args, "rate", 100.0)), on_phase=on_phase)
    settling = getattr(args, "settling", 3.0)
    pipeline = ArduCopterPipeline(vehicle, settling=0.3 if settling == 3.0 else settling, force=config.force)
    dm = config.limits.dm_min_s if config.limits.dm_min_s != 0.02 else 0.005
    config = replace(config, concurrent=True, limits=GateLimits(pm_min_deg=config.limits.pm_min_deg, dm_min_s=dm))
    return vehicle, pipeline, config
