"""ArduCopter's numerics in a tune session: identify the rate plant, design, map onto ``ATC_*``, judge the mapped loop.

:class:`ArduCopterPipeline` identifies the rate plant ``b0/(s+a0) e^{-Ls}`` from the rate
controller's output to the body rate, designs the paper's 2-DOF PID on the angle plant
``b0/(s(s+a0)) e^{-Ls}`` (:func:`assistant.pipeline.design_for`: the same design, constraints and
robust box as every vehicle), maps it onto ``ATC_ANG_P`` and ``ATC_RAT_P/I/D``
(``map_design``), and judges the mapped loop as the firmware runs it (margins of the 400 Hz
cascade, its discrete simulation). ``design`` returns a :class:`MappedDesign` (the
``tuning.Design`` and the values it maps to), which the profile's ``gains_from_design`` reads.
"""

from __future__ import annotations

import importlib
import math
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from assistant.ardupilot_model import (
    AtcAxis,
    ap_loop_response,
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
from assistant.pipeline import DesignSettings, design_for
from assistant.session import Pipeline, Prediction
from assistant.vehicles.arducopter.flight import CopterRecord
from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle
from assistant.vehicles.base import ProfileError

__all__ = ["ArduCopterPipeline", "MappedDesign", "gate_constraints", "NUMERICS_MODULES"]

#: What the fit, the design and the gate import on first use (python-control alone, with the
#: matplotlib it loads, took 4.5 s of wall clock on a loaded 2-core machine): imported when the
#: pipeline is built, before take-off, so the airborne compute never waits for an import.
NUMERICS_MODULES = ("identification.fit", "tuning.udeopt", "tuning.optimize", "tuning.margins", "tuning.cascade",
                    "tuning.assessment", "tuning.simulate", "tuning.lmi", "control", "scipy.signal", "scipy.optimize")


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(v)))[0]


@dataclass
class ArduCopterPipeline:
    """Identification, design, mapping and judgement for ArduCopter (see module doc).

    Parameters
    ----------
    vehicle : ArduCopterVehicle
        Where the current ``ATC_*`` values and the mapped designs live.
    settings : DesignSettings, optional
        How to design (method, T, delta, robust; ``settling`` is the angle set-point settling time of
        the reference model, s). Default: settling 0.3 s, nominal (the mapped loop is judged with the
        firmware's own filters).
    force : bool, optional
        Map outside the documented ranges. Default False.
    min_fit_r2 : float, optional
        Smallest acceptable R² of the rate-plant fit. Default 0.95.
    yaw_settling : float or None, optional
        Yaw's own settling time, s (its torque per unit output is 20x less); ``None``: ``settings.settling``
        for every axis (a settling time the user gave is never replaced). Default 0.5.
    finalists : int, optional
        Screened starts ``ude-opt`` runs to convergence (``tuning.Seeds.finalists``). Default 1: on
        ArduCopter's rate plants the second finalist never gave a better design (IAE_d equal to 1e-5,
        tests/test_ardupilot_airtime.py) and cost a third of the design's time, which is spent hovering.
    constraints : tuning.search.Constraints or None, optional
        The session's design constraints (its config's), with ``dm_min_fraction``: what the session will
        pass to :meth:`design`, so that the first test's designs run early (:meth:`speculate`). ``None``:
        no early design. Default None.
    dm_min_fraction : float or None, optional
        The session's delay-margin floor as a fraction of the plant's delay (its config's). Default None.

    Notes
    -----
    **Early designs.** During the first test, as soon as an axis's step is recorded (before its SYSID
    chirp, while the other axes fly), :meth:`speculate` fits its rate plant and designs on it in a
    background thread, with the constraints the session will give. :meth:`design` takes that result when
    it was computed for the very arguments it is called with (the same plant and constraints; a robust
    design, which needs the identified box, is never run early) and designs afresh otherwise.
    """

    vehicle: ArduCopterVehicle
    settings: DesignSettings = field(default_factory=lambda: DesignSettings(settling=0.3, robust=False))
    force: bool = False
    min_fit_r2: float = 0.95
    yaw_settling: float | None = 0.5
    finalists: int = 1
    identified: dict[str, Any] = field(default_factory=dict)
    rate_models: dict[str, dict[str, float]] = field(default_factory=dict)
    designs: dict[str, Any] = field(default_factory=dict)
    mappings: dict[str, Any] = field(default_factory=dict)
    disturbance_eq: dict[str, float] = field(default_factory=dict)
    predictions: dict[str, Any] = field(default_factory=dict)
    _axis_of_model: dict[int, str] = field(default_factory=dict, repr=False)
    _fits: dict[int, Any] = field(default_factory=dict, repr=False)  # id(record) -> (record, fit, rate plant)
    constraints: Any = None
    dm_min_fraction: float | None = None
    early: dict[str, dict[str, Any]] = field(default_factory=dict)  # axis -> early design: thread, key, result/error
    _fit_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _design_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        self.vehicle.quality = self.usable
        self.vehicle.compute_probe = self.time_design
        if self.constraints is not None and not self.settings.robust:
            self.vehicle.speculate = self.speculate
            self.vehicle.designs_ready = lambda: sum(1 for e in self.early.values() if e["key"] is not None)
        for name in NUMERICS_MODULES:  # on the ground: see NUMERICS_MODULES
            importlib.import_module(name)

    def time_design(self) -> float | None:
        """Wall s of one axis's design (:func:`assistant.pipeline.design_for`, this pipeline's settings) on the
        nominal rate plant of the peer's fit (b0 311 /s², a0 2.1 /s, L 16 ms with the telemetry hold), timed
        now, on the ground, under whatever loads the machine (the second of two: the first pays the one-time
        set-up, on the ground, for the in-air design too): the auto ``land_between``'s compute estimate.
        ``None`` if that design fails (robust settings need an identified box: no estimate, it hovers)."""
        from identification import PlantModel
        from tuning import TuningError

        model = PlantModel.from_tf([311.0], [1.0, 2.1, 0.0], 0.016)
        try:  # twice: the first call carries a one-time set-up (0.7 of its 1.5 CPU s, measured), the second is the in-air cost
            design_for(model, self.settings, None, None, finalists=self.finalists)
            t0 = time.monotonic()
            design_for(model, self.settings, None, None, finalists=self.finalists)
        except (TuningError, ValueError):
            return None
        return time.monotonic() - t0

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
                        predict=self.predict, measure=self.measure,  # no use_profile: the mapping needs the vehicle's values
                        loop_response=self.loop_response)

    def loop_response(self, axis: str, model: Any, gains: Mapping[str, float], omega: Any) -> np.ndarray:
        """``L(jω)`` of the firmware's cascade with the ``ATC_*`` values ``gains`` on the identified rate plant."""
        _params, g = self._atc(axis, gains)
        return ap_loop_response(self.rate_models[axis], g, np.asarray(omega, dtype=float))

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
        from identification import fit_axis

        key = id(rec)
        with self._fit_lock:  # an early design's thread may be fitting the same record
            if key not in self._fits:
                data = rec.to_step_data()
                ident = fit_axis(data, "foptd")
                m = ident.model
                # the fitted delay is the one after the held telemetry samples: add the hold back (the
                # firmware's output is not held at the telemetry rate)
                L = float(m.L + ident.extra.get("hold_delay", 0.0))
                self._fits[key] = (rec, ident, {"b0": float(m.b0), "a0": float(m.a0), "L": L})
            return self._fits[key][2]

    def measure(self, axis: str, rec: CopterRecord) -> Measured:
        """The hover's indices: IAE etc. over the step (up and back), IAE_d per unit output over the torque
        step, or from the SYSID mixer chirp (:func:`~assistant.vehicles.arducopter.sysid.estimate`)."""
        if rec.t_dist is None:
            m = measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_end, amplitude=rec.amplitude)
            return m if rec.sysid is None else self._sysid_measure(axis, rec, m)
        d = self._d_eq(rec)
        return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_off, amplitude=rec.amplitude,
                       t_dist=rec.t_dist, volts=d)

    def _sysid_measure(self, axis: str, rec: CopterRecord, m: Measured) -> Measured:
        """``m`` with the IAE_d of the SYSID chirp flown after the step (the vehicle's JSON gets the estimate)."""
        from dataclasses import replace as _replace

        from assistant.vehicles.arducopter.sysid import SysidError, estimate

        assert rec.sysid is not None
        gains: Mapping[str, float] = rec.parts.get("gains") or self.vehicle.current  # type: ignore[assignment]
        try:
            result = estimate(rec.sysid, self._fit_rate(rec), self._atc(axis, gains)[1], duration=self.vehicle.plan.disturb,
                              gyro_filter_hz=self.vehicle.gyro_filter_hz)
        except SysidError as exc:
            self.vehicle.sysid_results.append({"axis": axis, "error": str(exc)})
            return m
        self.vehicle.sysid_results.append({"axis": axis, "t_start": rec.sysid.t_start, **result.to_dict()})
        if self.vehicle.on_phase is not None:
            self.vehicle.on_phase(f"{axis}: SYSID disturbance response {result.band_hz[0]:g}-{result.band_hz[1]:g} Hz, "
                                  f"IAE_d {result.IAE_d:.3f} rad·s per unit (fit rms {result.fit_rms:.2f})")
        return _replace(m, IAE_d=result.IAE_d)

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

    def _design_args(self, axis: str, model: Any, constraints: Any) -> tuple[Any, ...]:
        """What a design depends on (robust designs aside): the plant, the constraints, the settling, the finalists."""
        settling = self.yaw_settling if (axis == "yaw" and self.yaw_settling is not None) else self.settings.settling
        return (tuple(float(v) for v in model.num), tuple(float(v) for v in model.den), float(model.L), constraints,
                settling, self.finalists, self.settings)

    def speculate(self, rec: CopterRecord) -> None:
        """Start the early design of ``rec``'s axis in a background thread (see the class notes).

        The rate fit is :meth:`usable`'s (cached per record); a record it rejects is not designed on.
        """
        from dataclasses import replace as _replace

        from identification import PlantModel

        axis = rec.axis
        entry: dict[str, Any] = {"key": None, "result": None, "error": None}

        def work() -> None:
            try:
                if not self.usable(rec):
                    entry["error"] = "the rate fit rejects the record"
                    return
                rate = self._fits[id(rec)][2]
                model = PlantModel.from_tf([rate["b0"]], [1.0, rate["a0"], 0.0], rate["L"])
                c = self.constraints
                if self.dm_min_fraction is not None:  # as the session's own constraints for this plant
                    c = _replace(c, dm_min_s=max(c.dm_min_s, self.dm_min_fraction * float(model.L)))
                key = self._design_args(axis, model, c)
                with self._design_lock:
                    entry["result"] = design_for(model, self.settings, c, None, settling=key[4],
                                                 finalists=self.finalists)
                entry["key"] = key
            except Exception as exc:  # noqa: BLE001 - any failure: design() designs afresh and says why
                entry["error"] = f"{type(exc).__name__}: {exc}"

        entry["thread"] = threading.Thread(target=work, name=f"early design {axis}", daemon=True)
        self.early[axis] = entry
        entry["thread"].start()

    def _early_result(self, axis: str, model: Any, constraints: Any, identified: Any) -> Any:
        """The early design of ``axis`` if it was made for these arguments (waits for it), else ``None``."""
        entry = self.early.pop(axis, None)
        if entry is None:
            return None
        entry["thread"].join()
        if entry["error"] is not None:
            why = entry["error"]
        elif self.settings.robust or entry["key"] != self._design_args(axis, model, constraints):
            why = "made for other arguments"
        else:
            self.vehicle.early_designs["used"].append(axis)
            return entry["result"]
        self.vehicle.early_designs["not_used"][axis] = why
        self._say(f"{axis}: early design not used ({why}): designing now")
        return None

    def _say(self, text: str) -> None:
        if self.vehicle.on_phase is not None:
            self.vehicle.on_phase(text)

    def design(self, axis: str, model: Any, constraints: Any = None, identified: Any = None) -> "MappedDesign":
        """The design on the angle plant (:func:`assistant.pipeline.design_for`), mapped onto the axis's ``ATC_*`` values.

        ``constraints`` are the design's (the user's bounds with this vehicle's defaults); the
        mapped loop is judged by the gate (:meth:`assess`). ``identified`` gives the (b0, L) box of
        a robust design (``settings.robust``).
        """
        settling = self.yaw_settling if (axis == "yaw" and self.yaw_settling is not None) else self.settings.settling
        result = self._early_result(axis, model, constraints, identified)
        if result is None:
            with self._design_lock:
                result = design_for(model, self.settings, constraints, identified, settling=settling,
                                    finalists=self.finalists)
        pid = result.pid.to_dict()
        current = axis_from_params(axis, self.vehicle.current)
        ref_tc = self.settings.settling / 5.83 * 2.0  # critically damped reference: 2 % settling = 5.83/wm; TC ~ 2/wm (shared)
        envelope = abs(self.vehicle.plan.amplitude) * 0.5
        mapping = map_design(pid, current, wc=result.margins.wc, input_tc=ref_tc, force=self.force,
                             envelope_rad=envelope)
        if mapping.problems and not self.force:
            raise ProfileError("mapping outside the documented ranges: " + "; ".join(mapping.problems))
        params = axis_to_params(axis, mapping.gains)
        # one ATC_INPUT_TC for all axes: the first axis mapped sets it, the others agree
        shared = [m["ATC_INPUT_TC"] for a, m in self.vehicle.mapped.items() if a != axis and "ATC_INPUT_TC" in m]
        if shared:
            params["ATC_INPUT_TC"] = shared[0]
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
        for ArduCopter (:func:`gate_constraints`, set by the profile's ``session_parts``) check stability, PM and DM.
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
            if rec.sysid is not None:  # the SYSID test's index: a unit torque step on the identified plant
                from dataclasses import replace as _replace

                from assistant.vehicles.arducopter.sysid import iae_d_of

                m = _replace(m, IAE_d=iae_d_of(self.rate_models[axis], g, self.vehicle.plan.disturb))
        else:
            m = measure(sim["t"], sim["r"], sim["y"], sim["u"], t_step=rec.t_step - t0, t_off=rec.t_off - t0,
                        amplitude=rec.amplitude, t_dist=rec.t_dist - t0, volts=self._d_eq(rec))
        shift = rec.t_step - t0  # the report plots from the set-point step
        response = SimpleNamespace(t=sim["t"] - shift, r=sim["r"], y=sim["y"], u=sim["u"])
        return Prediction(measured=m, response=response)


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




def gate_constraints(design: Any, given: Mapping[str, Any] | None = None) -> Any:
    """The gate's rule set for the mapped ArduCopter loop (the firmware's cascade, not the design's loop).

    Stable, PM >= the design's, DM >= the user's ``--dm-min`` or 5 ms (the identified delay is ~12 ms);
    gain margin and Ms only where the user gave ``--gm-min``/``--ms-max`` (the design holds its own
    bounds on the design loop; the mapped cascade's filters move them a little, and ArduCopter's
    own defaults sit at GM ~1.1). No noise bound: the cascade's frequency response gives no
    sensor-step noise figure.
    """
    from tuning.search import Constraints

    given = given or {}
    pm = 30.0 if design is None else design.pm_min_deg
    dm = given.get("dm_min")
    return Constraints(pm_min_deg=pm, dm_min_s=0.005 if dm is None else float(dm),
                       gm_min=float(given["gm_min"]) if given.get("gm_min") is not None else 1.0,
                       ms_max=float(given["ms_max"]) if given.get("ms_max") is not None else None)
