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

The session's gains of an ArduCopter axis are its ``ATC_*`` values: ``design`` returns a
:class:`MappedDesign` (the ``tuning.Design`` and the values it maps to), the profile's
``gains_from_design`` reads them, ``assess`` builds a ``tuning.margins.Margins`` of the mapped
loop (``ap_margins``; the design must also settle in the 400 Hz simulation), and the vehicle
writes a ``WritePlan``'s parameter values in the plan's checked order. The gate's rule set is
:func:`gate_constraints` (stable, PM, DM >= 5 ms). Yaw is tuned the same way (a yaw attitude step,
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
from assistant.params import ParamError, RestoreError, RestoreReport, WritePlan, plan_writes, write_backup
from assistant.profiles.arducopter import ArduCopterProfile, is_arducopter
from assistant.profiles.base import ProfileError, VehicleProfile
from assistant.session import Pipeline, Prediction

__all__ = ["TEST_PARAMS", "ArduCopterPipeline", "ArduCopterVehicle", "MappedDesign", "cli_session", "gate_constraints", "is_arducopter"]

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
        self.on_tick: Callable[[], None] | None = None  # the session's abort check (set by the session)
        self.restore_budget_s = 40.0  # wall s a restore may take (read back, write, read back again)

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

    def push(self, plan: WritePlan, label: str = "tuned") -> None:
        """Write ``plan``'s ``ATC_*`` values in its (checked) order, each verified by its echo.

        The session's gains of an ArduCopter axis are its ``ATC_*`` values (the profile's
        vocabulary), so each step's key is a parameter name.
        """
        for axis, goal in plan.goal.items():
            problems = self.profile.check_gains(axis, goal)
            if problems:
                raise ParamError(f"{axis}: " + "; ".join(problems))
        for step in plan.steps:
            self._tick()
            self._set(self.profile.gains_to_params(step.axis, {step.key: step.value}))

    def known_gains(self, axis: str) -> dict[str, float] | None:
        """The ``ATC_*`` values of ``axis`` the vehicle last confirmed (no traffic); ``None`` when one is unknown."""
        names = param_names(axis)
        if any(n not in self.current for n in names):
            return None
        return {n: self.current[n] for n in names}

    @property
    def restore_command(self) -> str:
        """The command that finishes a restore from this session's backup."""
        return f"mavtune params restore --file {self.backup_path} --connect {self.link.url}"

    def read_gains(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        """The ``ATC_*`` values of each axis as the vehicle reads them back."""
        client = self._flight().params
        return {axis: {n: float(v) for n, v in client.get_many(param_names(axis)).items()} for axis in axes}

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

    def restore(self, safe: Any = None) -> RestoreReport:
        """Torque step off, level, every changed parameter back (verified by reading back).

        The ``ATC_*`` values go back in an order ``safe`` accepts (:func:`assistant.params.plan_writes`,
        best effort when none), then the test's own parameters; everything changed is read back
        and written again until it holds or ``restore_budget_s`` has passed.

        Raises
        ------
        RestoreError
            Naming every parameter not (known to be) at its original value, with the report.
        """
        import time

        flight = self._flight()
        for p in flight.make_safe():
            self.close_problems.append(f"make safe: {p}")
        self.fail_after_sets = None
        original = {n: v for n, v in self.original.items() if n in self.pushed}
        report = RestoreReport(original=dict(original), actual={n: None for n in original})
        end = time.monotonic() + self.restore_budget_s
        last_error = ""
        while True:
            try:
                self._restore_once(original, safe, report)
                got = flight.params.get_many(sorted(original))
                for n in original:
                    report.actual[n] = float(got[n]) if n in got else None
                    if n in got:
                        self.current[n] = float(got[n])
            except (ParamError, TimeoutError, LinkError) as exc:
                last_error = str(exc)
            if report.complete:
                return report
            if time.monotonic() > end or self.link.lost:
                raise RestoreError(f"restore incomplete: {', '.join(report.differs)} not back"
                                   + (f" ({last_error})" if last_error else ""), report.differs, report)

    def _restore_once(self, original: Mapping[str, float], safe: Any, report: RestoreReport) -> None:
        """One pass: write every parameter not (known to be) at its original, ATC_* in a checked order."""
        todo = {n: v for n, v in original.items()
                if self.current.get(n) is None or _f32(self.current[n]) != _f32(v)}
        start: dict[str, dict[str, float]] = {}
        goal: dict[str, dict[str, float]] = {}
        for axis in ("roll", "pitch", "yaw"):
            names = [n for n in param_names(axis) if n in todo]
            if names and all(n in self.current for n in param_names(axis)):
                start[axis] = {n: self.current[n] for n in param_names(axis)}
                goal[axis] = {**start[axis], **{n: todo[n] for n in names}}
        order: list[tuple[str, float]] = []
        if goal:
            plan = plan_writes(start, goal, safe, best_effort=True)
            report.plans.append(plan)
            order = [(s.key, s.value) for s in plan.steps]
        done: set[str] = set()
        for name, value in order + sorted(todo.items()):
            if name in done or name not in todo:
                continue
            done.add(name)
            self._set({name: value}, restoring=True)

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

    def _tick(self) -> None:
        if self.on_tick is not None:
            self.on_tick()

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
            self.current.pop(name, None)  # unknown until the echo says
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
        return Pipeline(identify=self.identify, model=self.model, design=self.design, assess=self.assess,
                        predict=self.predict, measure=self.measure)  # no use_profile: the mapping needs the vehicle's values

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

    def measure(self, axis: str, rec: CopterRecord) -> Measured:
        """The hover's indices: IAE etc. over the step (up and back), IAE_d per unit output over the torque step."""
        if rec.t_dist is None:
            return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_end, amplitude=rec.amplitude)
        d = self._d_eq(rec)
        return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_off, amplitude=rec.amplitude,
                       t_dist=rec.t_dist, volts=d)

    # --- identify / model / design ------------------------------------------------------------
    def identify(self, axis: str, rec: CopterRecord) -> Any:
        """The rate plant's ``IdentifiedAxis`` (FOPTD from the rate controller's output to the body rate)."""
        from identification import NotIdentifiableError

        try:
            rate = self._fit_rate(rec)
        except ValueError as exc:
            raise NotIdentifiableError(f"rate-plant fit: {exc}") from exc
        ident = self._fits[id(rec)][1]
        if not math.isfinite(ident.fit_r2) or ident.fit_r2 < self.min_fit_r2:
            raise NotIdentifiableError(f"rate-plant fit R² {ident.fit_r2:.3f} below {self.min_fit_r2:g}")
        self.identified[axis] = ident
        self.rate_models[axis] = rate
        return ident

    def model(self, axis: str, ident: Any) -> Any:
        """The angle plant ``b0/(s(s+a0)) e^{-Ls}`` of the identified rate plant (``L`` with the telemetry hold)."""
        from identification import PlantModel

        rate = self.rate_models[axis]
        return PlantModel.from_tf([rate["b0"]], [1.0, rate["a0"], 0.0], rate["L"])

    def design(self, axis: str, model: Any, constraints: Any = None, identified: Any = None) -> "MappedDesign":
        """``tuning.design`` on the angle plant, mapped onto the axis's ``ATC_*`` values.

        The design keeps its own settings (``method``, ``gm_min``); ``constraints`` is the gate's,
        which judges the mapped loop (:meth:`assess`). ``identified`` is not used: the
        design is nominal, and the mapped loop is judged by the firmware's own filters.
        """
        from tuning import ReferenceModel, design

        settling = self.yaw_settling if axis == "yaw" else self.settling  # yaw: 20x less torque per unit output
        result = design(model, ReferenceModel.from_settling(settling), method=self.method, T="auto", gm_min=self.gm_min)
        pid = result.pid.to_dict()
        current = axis_from_params(axis, self.vehicle.current)
        ref_tc = self.settling / 5.83 * 2.0  # critically damped reference: 2 % settling = 5.83/wm; TC ~ 2/wm (shared)
        envelope = abs(self.vehicle.plan.amplitude) * 0.5
        mapping = map_design(pid, current, wc=result.margins.wc, input_tc=ref_tc, force=self.force,
                             envelope_rad=envelope)
        if mapping.problems and not self.force:
            raise ProfileError("mapping outside the documented ranges: " + "; ".join(mapping.problems))
        params = axis_to_params(axis, mapping.gains)
        if axis == "pitch":  # one ATC_INPUT_TC for all axes: roll's mapping sets it, pitch's agrees
            params["ATC_INPUT_TC"] = self.vehicle.mapped.get("roll", {}).get("ATC_INPUT_TC", params["ATC_INPUT_TC"])
        self.designs[axis] = result
        self.mappings[axis] = mapping
        self.vehicle.mapped[axis] = params
        self.vehicle.design_fields[axis] = dict(pid)
        info = result.to_dict()
        info["arducopter"] = {"params": dict(params), **mapping.to_dict(),
                              "design_margins": {"PM_deg": result.margins.pm_deg, "DM_s": result.margins.dm_s,
                                                 "GM_upper": result.margins.gm_upper, "wc": result.margins.wc}}
        return MappedDesign(result=result, params=dict(params), info=info)

    def _atc(self, axis: str, gains: Mapping[str, float]) -> tuple[dict[str, float], AtcAxis]:
        """The axis's full ``ATC_*`` values for ``gains`` (missing ones: the vehicle's current) and the controller."""
        params = {n: self.vehicle.current[n] for n in param_names(axis) if n in self.vehicle.current}
        params.update({k: float(v) for k, v in gains.items()})
        mapped = self.vehicle.mapped.get(axis)
        if axis in self.mappings and mapped is not None and all(_f32(params.get(n, math.nan)) == _f32(v) for n, v in mapped.items()):
            return params, self.mappings[axis].gains  # the mapped design itself
        return params, axis_from_params(axis, params)

    def assess(self, axis: str, model: Any, gains: Mapping[str, float]) -> Any:
        """Margins of the loop the firmware runs with the ``ATC_*`` values ``gains`` (not of the design).

        A ``tuning.margins.Margins`` built from :func:`ap_margins` (frequency response of the 400 Hz
        cascade) and :func:`settles` (the discrete simulation comes to rest); values outside the
        documented ranges count as unstable unless forced. No noise figures: the gate's constraints
        for ArduCopter (:func:`cli_session`) check stability, PM and DM.
        """
        from tuning.margins import Margins

        params, g = self._atc(axis, gains)
        rate = self.rate_models[axis]
        m = ap_margins(rate, g)
        problems = check_ranges(params)
        # Stable by the frequency response (positive phase margin, gain margin above 1); the mapped
        # design must also come to rest in the 400 Hz simulation (the old gate's judgement). Other
        # sets (the vehicle's own gains, a write order's prefixes) are not asked to: ArduCopter's
        # defaults (GM ~1.1 on the identified model) ring for longer than that simulation's window.
        stable = bool(m["PM_deg"] > 0 and m["GM"] > 1 and m["DM_s"] > 0)
        if stable and axis in self.mappings and g is self.mappings[axis].gains:
            stable = settles(rate, g)
        stable = stable and not (problems and not self.force)
        gm = m["GM"] if math.isfinite(m["GM"]) or m["GM"] == math.inf else math.inf
        nan = math.nan
        return Margins(stable=bool(stable), rhp_closed_loop_poles=0 if stable else 1, gm_lower=0.0, gm_upper=gm,
                       gm_paper=m["GM"], pm_deg=m["PM_deg"], wc=m["wc"], dm_s=m["DM_s"], ms=m["Ms"],
                       noise_gain=nan, hf_gain=nan, effort_noise_V=nan, quantization_deg=nan)

    def simulate(self, axis: str, g: AtcAxis, rec: CopterRecord) -> dict[str, np.ndarray]:
        t0 = rec.t[0]
        kw: dict[str, Any] = {}
        if rec.t_dist is not None:
            kw = {"dist": self._d_eq(rec), "t_dist": rec.t_dist - t0, "t_off": rec.t_off - t0}
        return simulate_ap(self.rate_models[axis], g, t_end=rec.t_end - t0, amplitude=rec.amplitude,
                           t_step=rec.t_step - t0, t_back=rec.t_back - t0, **kw)

    def predict(self, axis: str, model: Any, gains: Mapping[str, float], rec: CopterRecord) -> Prediction:
        """The 400 Hz simulation of the firmware's loop with ``gains`` for ``rec``'s test, measured like the test."""
        _params, g = self._atc(axis, gains)
        sim = self.simulate(axis, g, rec)
        self.predictions[axis] = sim
        t0 = rec.t[0]
        if rec.t_dist is None:
            m = measure(sim["t"], sim["r"], sim["y"], sim["u"], t_step=rec.t_step - t0, t_off=rec.t_end - t0,
                        amplitude=rec.amplitude)
        else:
            m = measure(sim["t"], sim["r"], sim["y"], sim["u"], t_step=rec.t_step - t0, t_off=rec.t_off - t0,
                        amplitude=rec.amplitude, t_dist=rec.t_dist - t0, volts=self._d_eq(rec))
        return Prediction(measured=m, response=sim)


@dataclass(frozen=True)
class MappedDesign:
    """A ``tuning.Design`` with the ``ATC_*`` values it maps to (``params``); ``to_dict`` adds ``arducopter``."""

    result: Any
    params: dict[str, float]
    info: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return dict(self.info)

    def __getattr__(self, name: str) -> Any:
        if name in ("result", "params", "info"):
            raise AttributeError(name)
        return getattr(self.result, name)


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

    step_deg = getattr(args, "amplitude_deg", 5.0)
    amplitude = math.radians(10.0 if step_deg == 5.0 else step_deg)  # the hover's default 5 deg -> 10 deg here
    plan = StepPlan(amplitude=amplitude, envelope=math.radians(max(getattr(args, "envelope_deg", 30.0), 30.0)))
    vehicle = ArduCopterVehicle(link, backup_path, plan=plan, fly=not getattr(args, "no_fly", False),
                                rate_hz=_telemetry_rate(getattr(args, "rate", 100.0)), on_phase=on_phase)
    settling = getattr(args, "settling", 3.0)
    pipeline = ArduCopterPipeline(vehicle, settling=0.3 if settling == 3.0 else settling, force=config.force)
    config = replace(config, concurrent=True, constraints=gate_constraints(config.constraints, getattr(args, "dm_min", None)),
                     dm_min_fraction=None)
    return vehicle, pipeline, config


def gate_constraints(base: Any = None, dm_min_s: float | None = None) -> Any:
    """The gate's rule set for the mapped ArduCopter loop: stable, PM (``base``'s, default 30 deg), DM >= 5 ms.

    No gain-margin, Ms or noise bound (the mapped cascade is judged on its frequency response
    and the 400 Hz simulation, which give no noise figures); the design keeps its own bounds.
    """
    from tuning.search import Constraints

    pm = 30.0 if base is None else base.pm_min_deg
    return Constraints(pm_min_deg=pm, dm_min_s=0.005 if dm_min_s is None else dm_min_s, gm_min=1.0)
