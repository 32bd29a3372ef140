"""What every cascade autopilot shares in a tune session (as PX4's ``rate_control`` library is shared).

A cascade firmware runs an angle P feeding a rate PID; mavtune identifies the rate plant
``b0/(s+a0) e^{-Ls}`` from the rate controller's output to the body rate, designs the paper's
2-DOF PID on the angle plant ``b0/(s(s+a0)) e^{-Ls}`` (:func:`assistant.pipeline.design_for`: the
same design, constraints and robust box as every vehicle), maps it onto the firmware's form
(:func:`tuning.cascade.map_design`) and judges the mapped loop as the firmware runs it (margins of
the cascade at its loop rate, its discrete simulation). The firmware's names, ranges, PID form,
filters and loop rate come from a :class:`Firmware` adapter, one per vehicle package.

:class:`CascadePipeline` is that pipeline for any :class:`Firmware`; its ``design`` returns a
:class:`MappedDesign` (the ``tuning.Design`` and the parameter values it maps to) whose values the
profile's ``gains_from_design`` reads.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Any, Protocol

import numpy as np

from assistant.evaluation import KeepCriteria, Measured, measure
from assistant.pipeline import DesignSettings, design_for
from assistant.session import Pipeline, Prediction
from assistant.vehicles.base import ProfileError

__all__ = ["Firmware", "CascadePipeline", "MappedDesign", "cascade_gate"]


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(v)))[0]


class Firmware(Protocol):
    """A cascade firmware's vocabulary: parameter names, ranges, its form of the cascade."""

    name: str
    #: How long the mapped loop's simulated test (``tuning.cascade.settles``) may take to come to rest, s.
    settle_s: float

    def param_names(self, axis: str) -> tuple[str, ...]:
        """The parameters of ``axis`` the session may change."""

    def form(self, axis: str, params: Mapping[str, float]) -> Any:
        """The ``tuning.cascade.CascadeForm`` the firmware runs on ``axis`` (loop rate from ``params``)."""

    def to_gains(self, axis: str, params: Mapping[str, float]) -> Any:
        """``tuning.cascade.CascadeGains`` of the parameter values ``params`` (filters included)."""

    def to_params(self, axis: str, gains: Any) -> dict[str, float]:
        """The values of :meth:`param_names` that realise ``gains``."""

    def map_bounds(self, axis: str, force: bool) -> dict[str, tuple[float, float]]:
        """Bounds of ``map_design`` (``ang_p``, ``P``, ``I``, ``D``), from the documented ranges (none if forced)."""

    def check(self, params: Mapping[str, float]) -> list[str]:
        """Problems of ``params`` against the documented ranges."""


class _Vehicle(Protocol):
    current: dict[str, float]
    mapped: dict[str, dict[str, float]]
    quality: Any
    plan: Any


@dataclass
class CascadePipeline:
    """Identification, design, mapping and judgement for a cascade firmware (see module doc).

    Parameters
    ----------
    vehicle : object
        The session's vehicle: ``current`` (the values it confirmed), ``mapped`` (axis -> the values
        of the design it will push), ``plan`` (``amplitude``), and ``quality`` (set here: the test
        is flown again when the rate fit cannot explain it).
    firmware : Firmware
    settings : DesignSettings, optional
        How to design (method, T, delta, robust; ``settling`` the angle set-point settling time, s).
    force : bool, optional
        Map outside the documented ranges. Default False.
    min_fit_r2 : float, optional
        Smallest R² of the rate-plant fit below which the data are judged against their own noise
        (``identification.quality``) instead. Default 0.95.
    yaw_settling : float or None, optional
        Yaw's own settling time, s; ``None``: ``settings.settling``. Default None.
    retest_r2 : float or None, optional
        A test whose rate fit has R² below this is flown again once (``None``: never). Default None.
    refine : bool, optional
        Refine the mapped gains on the firmware's own loop (:meth:`_refine`). Default True.
    fit_lag : bool, optional
        Also fit the actuator lag of the rate plant (:meth:`_fit_rate`). Default True.
    noise_max : float, mapping or None, optional
        Largest noise gain of the refined loop (``tuning.cascade.noise_gain``: ``max|C_ω S|``, output
        per rad/s of gyro noise; the user's ``--noise-max`` on a cascade firmware), or axis -> its own
        (``--noise-max roll=...``). ``None`` (for an axis): that of the gains in force. Default None.
    ms_in_force : bool, iterable of str, optional
        The axes (True: every axis) whose refinement's Ms bound is at least the gains in force's, over the same
        plants (nominal and box): the user gave no ``--ms-max`` for them, and a design no less robust than what
        flies is the default (PX4's defaults run at Ms 1.5-1.6 on the identified plant, above the generic 1.4,
        under which nothing improves on them). Default False: the design's Ms bound alone.
    must_improve : bool, optional
        When no refined gains track the set-point as well as the gains in force, refuse the axis
        (True: a re-test would be reverted, not worth its airborne time) or propose the mapped design
        with a note saying so (False: an offline proposal). Default True.
    workers : int, optional
        Worker processes that fit and design the axes side by side (:meth:`prefit`,
        :meth:`design_many`) while the vehicle hovers; started by :meth:`start` (the session's start,
        on the ground) and stopped by :meth:`close`. 0: everything in this process. Default 0.
    """

    vehicle: Any
    firmware: Any
    settings: DesignSettings = field(default_factory=lambda: DesignSettings(settling=0.3))
    force: bool = False
    min_fit_r2: float = 0.95
    yaw_settling: float | None = None
    retest_r2: float | None = None
    refine: bool = True
    identified: dict[str, Any] = field(default_factory=dict)
    rate_models: dict[str, dict[str, float]] = field(default_factory=dict)
    design_models: dict[str, dict[str, float]] = field(default_factory=dict)  # the FOPTD the design uses
    fit_lag: bool = True
    noise_max: float | Mapping[str, float | None] | None = None
    ms_in_force: bool | frozenset[str] = False
    must_improve: bool = True
    rate_boxes: dict[str, tuple[tuple[float, float], tuple[float, float]]] = field(default_factory=dict)
    designs: dict[str, Any] = field(default_factory=dict)
    mappings: dict[str, Any] = field(default_factory=dict)
    disturbance_eq: dict[str, float] = field(default_factory=dict)
    workers: int = 0
    _fits: dict[int, Any] = field(default_factory=dict, repr=False)  # id(record) -> (record, fit, rate plant, FOPTD, lag fit's box or None)
    _fit_errors: dict[int, Exception] = field(default_factory=dict, repr=False)  # id(record) -> why a worker's fit failed
    _pool: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.workers, int) or self.workers < 0:
            raise ValueError(f"workers must be an integer >= 0, got {self.workers!r}")
        if self.retest_r2 is not None:
            self.vehicle.quality = self.usable
        _warm()  # the compiled loop and the numerics' modules loaded now, on the ground, not while the vehicle hovers

    def start(self) -> None:
        """Start the ``workers`` processes (the session calls it when it starts, on the ground; again: nothing)."""
        if self.workers and self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn, not fork: this process already runs the link's threads
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_warm)
            for _ in range(self.workers):  # each submit with no idle worker starts one: all start now
                self._pool.submit(int)
            self.vehicle.prefit = self.prefit

    def close(self) -> None:
        """Stop the worker processes (nothing to do without them)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def prefit(self, records: Mapping[str, Any]) -> None:
        """Fit the rate plants of several axes' ``records`` side by side in the workers (cached, as :meth:`_fit_rate`).

        A fit that fails is raised again, with its own message, where :meth:`_fit_rate` is asked for it.
        """
        from concurrent.futures.process import BrokenProcessPool

        from identification import IdentificationError

        todo = {a: r for a, r in records.items() if id(r) not in self._fits and id(r) not in self._fit_errors}
        if self._pool is None or len(todo) < 2:
            return
        futures = {a: self._pool.submit(fit_rate_plant, r.to_step_data(), self.fit_lag) for a, r in todo.items()}
        for axis, fut in futures.items():
            rec = todo[axis]
            try:
                self._fits[id(rec)] = (rec, *fut.result())
            except (IdentificationError, ValueError) as exc:
                self._fit_errors[id(rec)] = exc
            except BrokenProcessPool:
                self.close()  # a worker died (e.g. out of memory): this process fits what is left
                return

    def usable(self, rec: Any) -> bool:
        """Whether the rate plant fits ``rec``'s step with R² >= ``retest_r2``."""
        from identification import IdentificationError

        try:
            self._fit_rate(rec)
        except (IdentificationError, ValueError):
            return False
        return bool(self._fits[id(rec)][1].fit_r2 >= (self.retest_r2 or 0.0))

    def as_pipeline(self) -> Pipeline:
        return Pipeline(identify=self.identify, model=self.model, design=self.design, assess=self.assess,
                        predict=self.predict, measure=self.measure, loop_response=self.loop_response,
                        design_many=self.design_many if self.workers else None,
                        start=self.start if self.workers else None, close=self.close)

    # --- measuring -------------------------------------------------------------------------
    def _d_eq(self, rec: Any) -> float:
        """The torque step in rate-controller output units, from the plant equation.

        With the rate plant ``ω' = -a0 ω + b0 (u(t - L) + d)`` fitted on the record's step part,
        ``d = (ω' + a0 ω)/b0 - u(t - L)`` averaged over the last 60 % of the torque step: right
        whatever the gains, also while the loop is still recovering. Taken once per axis, from the
        first test (same motors, same thrust fraction every time).
        """
        if rec.t_dist is None:
            raise ValueError(f"{rec.axis}: the test had no torque step")
        if rec.axis not in self.disturbance_eq:
            rate = self._fit_rate(rec)
            t, u, w = rec.t, rec.u, rec.rate
            win = (t >= rec.t_dist + 0.4 * (rec.t_off - rec.t_dist)) & (t < rec.t_off)
            if win.sum() < 5:
                raise ValueError(f"{rec.axis}: too few samples in the torque step")
            u_delayed = np.interp(t - rate["L"], t, _lagged(t, u, rate.get("lag", 0.0)))
            d = (np.gradient(w, t) + rate["a0"] * w) / rate["b0"] - u_delayed
            self.disturbance_eq[rec.axis] = float(np.mean(d[win]))
        return self.disturbance_eq[rec.axis]

    def _fit_rate(self, rec: Any) -> dict[str, float]:
        """The rate plant of ``rec``'s step part (:func:`fit_rate_plant`, cached per record)."""
        key = id(rec)
        if key in self._fit_errors:
            raise self._fit_errors[key]
        if key not in self._fits:
            self._fits[key] = (rec, *fit_rate_plant(rec.to_step_data(), self.fit_lag))
        return self._fits[key][2]

    def measure(self, axis: str, rec: Any) -> Measured:
        """IAE etc. over the attitude step (up and back), IAE_d per unit output over the torque step.

        A test whose rate fit fails gives no torque-step size, so no IAE_d (the axis is then not
        identified either, and skipped with the reason): one bad axis does not stop the session.
        """
        from identification import IdentificationError

        volts = None
        if rec.t_dist is not None:
            try:
                volts = self._d_eq(rec)
            except (IdentificationError, ValueError):
                volts = None
        if volts is None:
            return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_end, amplitude=rec.amplitude)
        return measure(rec.t, rec.r, rec.y, rec.u, t_step=rec.t_step, t_off=rec.t_off, amplitude=rec.amplitude,
                       t_dist=rec.t_dist, volts=volts)

    # --- identify / model / design ------------------------------------------------------------
    def identify(self, axis: str, rec: Any) -> Any:
        """The rate plant's ``IdentifiedAxis`` (FOPTD from the rate controller's output to the body rate).

        A fit below ``min_fit_r2`` is judged against the noise the data carry
        (``identification.quality.judge_fit``: a noisy gyro is the noise floor, not a misfit).
        """
        from identification import NotIdentifiableError

        try:
            rate = self._fit_rate(rec)
        except ValueError as exc:
            raise NotIdentifiableError(f"rate-plant fit: {exc}") from exc
        ident = self._fits[id(rec)][1]
        if not math.isfinite(ident.fit_r2):
            raise NotIdentifiableError("rate-plant fit: R² not finite")
        if ident.fit_r2 < self.min_fit_r2:
            from identification.quality import judge_fit

            verdict = judge_fit(rec.to_step_data(), ident, self.min_fit_r2, u_limit=None)
            if not verdict.ok:
                raise NotIdentifiableError(f"rate-plant fit: {verdict.reason}")
        self.identified[axis] = ident
        self.rate_models[axis] = rate
        self.design_models[axis] = self._fits[id(rec)][3]
        box = self._fits[id(rec)][4]
        if box is not None:
            self.rate_boxes[axis] = box
        else:
            self.rate_boxes.pop(axis, None)
        try:  # in the JSON with the model, whether or not a design follows (bench.px4 matches robustness on it)
            ident.extra["rate_box"] = [list(v) for v in self.rate_box(axis, self.model(axis, ident), ident)]
        except NotIdentifiableError:
            ident.extra["rate_box"] = None  # b0's interval reaches 0: the robust design refuses it and says why
        return ident

    def noise_cap(self, axis: str) -> float | None:
        """The refined loop's noise-gain bound on ``axis`` (``noise_max``, per axis when a mapping), or ``None``:
        that of the gains in force."""
        if isinstance(self.noise_max, Mapping):
            value = self.noise_max.get(axis)
            return None if value is None else float(value)
        return None if self.noise_max is None else float(self.noise_max)

    def rate_box(self, axis: str, model: Any, identified: Any) -> tuple[tuple[float, float], tuple[float, float]]:
        """The box a robust refinement holds the margins on: ``((b0 ratio lo, hi), (L shift lo, hi))``.

        The lag model's own 95 % intervals when the lag was kept, else the design model's
        (:func:`assistant.pipeline.identified_box`, which refuses an interval of b0 that reaches 0).
        """
        from assistant.pipeline import identified_box

        if axis in self.rate_boxes:
            (b_lo, b_hi), (l_lo, l_hi) = self.rate_boxes[axis]
            return (float(b_lo), float(b_hi)), (float(l_lo), float(l_hi))
        (b_lo, b_hi), (l_lo, l_hi) = identified_box(model, identified)
        b0, L = float(model.b0), float(model.L)
        return (b_lo / b0, b_hi / b0), (l_lo - L, l_hi - L)

    def model(self, axis: str, ident: Any) -> Any:
        """The angle plant ``b0/(s(s+a0)) e^{-Ls}`` of the identified rate plant (``L`` with the hold)."""
        from identification import PlantModel

        rate = self.design_models.get(axis, self.rate_models[axis])
        return PlantModel.from_tf([rate["b0"]], [1.0, rate["a0"], 0.0], rate["L"])

    def design(self, axis: str, model: Any, constraints: Any = None, identified: Any = None) -> "MappedDesign":
        """The design on the angle plant, mapped onto the axis's parameters (``firmware``'s form).

        ``constraints`` are the design's; the mapped loop is judged by the gate (:meth:`assess`).
        """
        from tuning import cascade

        settling = self.yaw_settling if (axis == "yaw" and self.yaw_settling is not None) else self.settings.settling
        result = design_for(model, self.settings, constraints, identified, settling=settling)
        pid = result.pid.to_dict()
        current = self.vehicle.current
        form = self.firmware.form(axis, current)
        envelope = abs(self.vehicle.plan.amplitude) * 0.5
        mapping = cascade.map_design(pid, self.firmware.to_gains(axis, current), form, wc=result.margins.wc,
                                     bounds=self.firmware.map_bounds(axis, self.force), envelope_rad=envelope)
        # the box a robust refinement holds its margins on (also in the JSON: bench.px4 matches robustness on it)
        box = self.rate_box(axis, model, identified) if self.refine and self.settings.robust and identified is not None else None
        ms_held = self.refine_ms_max(axis, constraints, box) if self.refine else None
        refined = self._refine(axis, mapping, form, constraints, box, ms_held) if ms_held is not None else None
        if ms_held is not None and ms_held > refined_limit(constraints, "ms_max", 1.4):
            mapping.notes.append(f"Ms bound {ms_held:.3g}: the gains in force's (no --ms-max for this axis: no less "
                                 f"robust than what flies)")
        if refined is not None and refined.feasible and self._unchanged(axis, refined.gains):
            # the search ended on the gains in force (its start): nothing better within the bounds, and a push of
            # the same values and a re-test flight would measure nothing new
            refined = replace(refined, feasible=False)
        if refined is not None and refined.feasible:
            mapping.gains = refined.gains
            mapping.notes.append(
                f"refined on {self.firmware.name}'s own loop (start: {refined.start}): predicted test IAE "
                f"{refined.IAE:.4g}, IAE_d {refined.IAE_d:.4g}, Ms {refined.Ms:.3g}, PM {refined.PM_deg:.1f} deg, "
                f"GM {refined.GM:.3g} at the worst plant of the box")
        elif refined is not None:
            # nothing within the bounds tracks the set-point as well as the gains in force: a re-test of the
            # mapped design would be reverted on its tracking (the flight is not worth its airborne time)
            cur = cascade.margins(self.rate_models[axis], self.firmware.to_gains(axis, self.vehicle.current), form,
                                  discrete=True)
            c = constraints
            assert ms_held is not None  # a refinement ran, under this bound
            ms_max = ms_held
            advice = (f"--ms-max {math.ceil(cur.Ms * 100) / 100:.2f} designs at their robustness" if cur.Ms > ms_max
                      else "they are within it: only a larger --ms-max trades robustness for performance")
            cap = self.noise_cap(axis)
            noise = (f", noise gain <= {cap:.3g}" if cap is not None else
                     ", noise gain <= the gains in force's")
            why = (f"no {self.firmware.name} gains within the bounds (Ms <= {ms_max:.3g}, "
                   f"PM >= {refined_limit(c, 'pm_min_deg', 30.0):.3g} deg, GM >= {refined_limit(c, 'gm_min', 1.0):.3g}{noise}) "
                   f"improve on the gains in force without tracking the set-point worse (searched from the mapped "
                   f"design and the gains in force); the gains in force have Ms {cur.Ms:.3g} on this model "
                   f"({advice})")
            if self.must_improve:
                raise ProfileError(why)
            mapping.notes.append(f"the mapped design, not refined: {why}")
        params = self.firmware.to_params(axis, mapping.gains)
        problems = self.firmware.check(params)
        if problems and not self.force:
            raise ProfileError("mapping outside the documented ranges: " + "; ".join(problems))
        self.designs[axis] = result
        self.mappings[axis] = (mapping, params)
        self.vehicle.mapped[axis] = params
        notes = [*mapping.notes, f"set-point weights beta/gamma not expressible on {self.firmware.name}'s cascade"]
        info = result.to_dict()
        info[self.firmware.name] = {"params": dict(params), "notes": notes, "problems": problems,
                                    "fit_error": mapping.fit_error,
                                    "refined": None if refined is None else refined.to_dict(),
                                    "rate_plant": dict(self.rate_models[axis]),
                                    "rate_box": None if box is None else [list(v) for v in box],
                                    "ms_bound": ms_held,  # the Ms the refinement held over the box
                                    "design_margins": {"PM_deg": result.margins.pm_deg, "DM_s": result.margins.dm_s,
                                                       "GM_upper": result.margins.gm_upper, "wc": result.margins.wc}}
        return MappedDesign(result=result, params=dict(params), info=info)

    def _unchanged(self, axis: str, gains: Any) -> bool:
        """Whether cascade ``gains`` store as the values in force of ``axis`` (float32, as the firmware keeps them)."""
        current = self.firmware.to_gains(axis, self.vehicle.current)
        return all(_f32(getattr(gains, k)) == _f32(getattr(current, k)) for k in ("ang_p", "P", "I", "D", "FF"))

    def design_many(self, jobs: Mapping[str, tuple[Any, Any, Any]]) -> dict[str, Any]:
        """Each axis's :meth:`design`, side by side in the workers when there are several.

        Parameters
        ----------
        jobs : mapping
            Axis -> ``(model, constraints, identified)``, the arguments of :meth:`design`.

        Returns
        -------
        dict
            Axis -> its ``MappedDesign``, or the error (``TuningError``, ``ProfileError``,
            ``IdentificationError``) that says why it has none; any other error is raised.
        """
        from concurrent.futures.process import BrokenProcessPool

        from identification import IdentificationError
        from tuning import TuningError

        errors = (TuningError, ProfileError, IdentificationError)
        out: dict[str, Any] = {}
        if self._pool is not None and len(jobs) > 1:
            lite = self._portable()
            futures = {a: self._pool.submit(_design_job, lite, a, *job) for a, job in jobs.items()}
            for axis, fut in futures.items():
                try:
                    md, result, mapping, mapped = fut.result()
                except errors as exc:
                    out[axis] = exc
                    continue
                except BrokenProcessPool:
                    self.close()  # a worker died: the axes left are designed here
                    break
                self.designs[axis], self.mappings[axis], self.vehicle.mapped[axis] = result, mapping, mapped
                out[axis] = md
        for axis, (model, constraints, identified) in jobs.items():
            if axis not in out:
                try:
                    out[axis] = self.design(axis, model, constraints, identified)
                except errors as exc:
                    out[axis] = exc
        return out

    def _portable(self) -> "CascadePipeline":
        """A copy that a worker process can take: the vehicle reduced to what :meth:`design` reads, no pool, no caches."""
        from copy import copy

        lite = copy(self)
        lite.vehicle = SimpleNamespace(current=dict(self.vehicle.current), plan=self.vehicle.plan, mapped={},
                                       quality=None)
        lite._pool, lite._fits, lite._fit_errors = None, {}, {}
        lite.designs, lite.mappings = {}, {}
        return lite

    def _refine(self, axis: str, mapping: Any, form: Any, constraints: Any, box: Any, ms_max: float) -> Any:
        """The mapped gains refined on the firmware's own loop (``tuning.cascade.refine``), or ``None``.

        Held on the identified rate plant and, for a robust design, the corners of ``box`` (:meth:`rate_box`,
        ``None``: none): Ms at most ``ms_max`` (:meth:`refine_ms_max`), the design's PM, GM and DM bounds, a noise gain no higher than ``noise_max`` (default:
        the gains in force's), an overshoot of the simulated step at most the gains in force's plus the
        keep decision's tolerance (``KeepCriteria.overshoot_tolerance_pct``, 5 points), and a predicted
        set-point IAE no higher than theirs (the cascade applies the set-point through its feedback path:
        the design's set-point weights are lost in the mapping).
        """
        from tuning import cascade
        from tuning.search import Constraints

        c = constraints if constraints is not None else Constraints()
        rate: dict[str, float] = {k: v for k, v in self.rate_models[axis].items() if k in ("b0", "a0", "L", "lag")}
        current = self.firmware.to_gains(axis, self.vehicle.current)
        plants = box_plants(rate, box) if box is not None else ()
        test = cascade.TestShape.of_plan(self.vehicle.plan, self.disturbance_eq.get(axis))
        p = cascade.RatePlant.of(rate)
        try:
            iae0, iaed0, os0 = test.run(p, current, form)
        except cascade.LoopDivergedError:
            return None  # the gains in force diverge on the model: nothing to hold the new ones to
        cap = self.noise_cap(axis)
        limits = cascade.RefineLimits(ms_max=float(ms_max),
                                      pm_min_deg=float(c.pm_min_deg), gm_min=float(c.gm_min),
                                      dm_min_s=float(c.dm_min_s),
                                      noise_max=cap if cap is not None else cascade.noise_gain(p, current, form),
                                      iae_max=iae0, overshoot_max=os0 + KeepCriteria.overshoot_tolerance_pct)
        return cascade.refine(p, {"mapped": mapping.gains, "current": current}, form, limits=limits,
                              bounds=self.firmware.map_bounds(axis, self.force), test=test, plants=plants,
                              reference=(iae0, iaed0))

    def refine_ms_max(self, axis: str, constraints: Any, box: Any) -> float:
        """The Ms bound the refinement holds on ``axis``: the design's (``constraints.ms_max``, default 1.4), or, for
        an axis of ``ms_in_force``, the larger of it and the gains in force's worst Ms over the identified rate plant
        and the corners of ``box`` (``None``: the plant alone)."""
        from tuning import cascade

        ms_max = refined_limit(constraints, "ms_max", 1.4)
        if not (self.ms_in_force is True or (self.ms_in_force and axis in self.ms_in_force)):
            return ms_max
        rate = {k: v for k, v in self.rate_models[axis].items() if k in ("b0", "a0", "L", "lag")}
        current = self.firmware.to_gains(axis, self.vehicle.current)
        form = self.firmware.form(axis, self.vehicle.current)
        plants = (rate, *(box_plants(rate, box) if box is not None else ()))
        return max(ms_max, *(float(cascade.margins(q, current, form, discrete=True).Ms) for q in plants))

    def _gains(self, axis: str, gains: Mapping[str, float]) -> tuple[dict[str, float], Any, Any]:
        """The axis's full values for ``gains`` (missing ones: the vehicle's current), its cascade gains and form."""
        params = {**self.vehicle.current, **{k: float(v) for k, v in gains.items()}}
        form = self.firmware.form(axis, params)
        return params, self.firmware.to_gains(axis, params), form

    def assess(self, axis: str, model: Any, gains: Mapping[str, float]) -> Any:
        """Margins of the loop the firmware runs with the values ``gains`` (not of the design).

        A ``tuning.margins.Margins`` from ``tuning.cascade.margins`` (the cascade at the loop
        rate, discrete); the mapped design must also come to rest in the simulation
        (``tuning.cascade.settles``); values outside the documented ranges count as unstable
        unless forced. No noise figures (NaN).
        """
        from tuning import cascade
        from tuning.margins import Margins

        params, g, form = self._gains(axis, gains)
        rate = self.rate_models[axis]
        m = cascade.margins(rate, g, form, discrete=True)
        problems = self.firmware.check({n: params[n] for n in self.firmware.param_names(axis) if n in params})
        stable = bool(m.PM_deg > 0 and m.GM > 1 and m.DM_s > 0)
        mapped = self.vehicle.mapped.get(axis)
        if stable and mapped is not None and all(_f32(params.get(n, math.nan)) == _f32(v) for n, v in mapped.items()):
            stable = cascade.settles(rate, g, form, t_end=float(getattr(self.firmware, "settle_s", 4.0)))
        stable = stable and not (problems and not self.force)
        nan = math.nan
        return Margins(stable=bool(stable), rhp_closed_loop_poles=0 if stable else 1, gm_lower=0.0, gm_upper=m.GM,
                       gm_paper=m.GM, pm_deg=m.PM_deg, wc=m.wc, dm_s=m.DM_s, ms=m.Ms,
                       noise_gain=nan, hf_gain=nan, effort_noise_V=nan, quantization_deg=nan)

    def loop_response(self, axis: str, model: Any, gains: Mapping[str, float], omega: Any) -> np.ndarray:
        """``L(jω)`` of the firmware's cascade with the values ``gains`` on the identified rate plant."""
        from tuning import cascade

        _params, g, form = self._gains(axis, gains)
        return cascade.loop_response(self.rate_models[axis], g, form, np.asarray(omega, dtype=float))

    def predict(self, axis: str, model: Any, gains: Mapping[str, float], rec: Any) -> Prediction:
        """The firmware's loop at its rate with ``gains`` for ``rec``'s test, measured like the test."""
        from tuning import cascade

        _params, g, form = self._gains(axis, gains)
        t0 = rec.t[0]
        kw: dict[str, Any] = {}
        if rec.t_dist is not None:
            kw = {"dist": self._d_eq(rec), "t_dist": rec.t_dist - t0, "t_off": rec.t_off - t0}
        sim = cascade.simulate(self.rate_models[axis], g, form, t_end=rec.t_end - t0, amplitude=rec.amplitude,
                               t_step=rec.t_step - t0, t_back=rec.t_back - t0, **kw)
        if rec.t_dist is None:
            m = measure(sim.t, sim.r, sim.y, sim.u, t_step=rec.t_step - t0, t_off=rec.t_end - t0,
                        amplitude=rec.amplitude)
        else:
            m = measure(sim.t, sim.r, sim.y, sim.u, t_step=rec.t_step - t0, t_off=rec.t_off - t0,
                        amplitude=rec.amplitude, t_dist=rec.t_dist - t0, volts=self._d_eq(rec))
        shift = rec.t_step - t0  # the report plots from the set-point step
        return Prediction(measured=m, response=SimpleNamespace(t=sim.t - shift, r=sim.r, y=sim.y, u=sim.u))


def refined_limit(constraints: Any, name: str, default: float) -> float:
    """``constraints.<name>`` as a number (``default`` when there are none or it is unset)."""
    value = getattr(constraints, name, None) if constraints is not None else None
    return float(default if value is None else value)


#: The actuator lags the rate-plant fit profiles, s (a multirotor's motors: 10-80 ms).
LAG_GRID_S = (0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08)


def _lagged(t: np.ndarray, u: np.ndarray, lag: float) -> np.ndarray:
    """``u`` through the first-order lag ``1/(lag s + 1)``, sampled at ``t`` (held between samples); ``lag`` 0: ``u``."""
    u = np.asarray(u, dtype=float)
    if lag <= 0 or u.size == 0:
        return u
    from scipy.signal import lfilter

    dt = float(np.median(np.diff(t))) if u.size > 1 else 1.0
    a = 1.0 - math.exp(-dt / lag)
    out, _ = lfilter([a], [1.0, a - 1.0], u, zi=[u[0] * (1.0 - a)])
    return np.asarray(out, dtype=float)


@dataclass(frozen=True)
class MappedDesign:
    """A ``tuning.Design`` with the parameter values it maps to (``params``); ``to_dict`` adds them."""

    result: Any
    params: dict[str, float]
    info: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return dict(self.info)

    def __getattr__(self, name: str) -> Any:
        if name in ("result", "params", "info"):
            raise AttributeError(name)
        return getattr(self.result, name)


def cascade_gate(design: Any, given: Mapping[str, Any] | None = None, *, dm_floor_s: float = 0.005) -> Any:
    """The gate's rule set for a mapped cascade (the firmware's loop, not the design's).

    Stable, PM >= the design's, DM >= the user's ``--dm-min`` or ``dm_floor_s``; gain margin and Ms
    only where the user gave ``--gm-min``/``--ms-max`` (the design holds its own bounds on the
    design loop; the firmware's filters move them a little). No noise bound: the cascade's
    frequency response gives no sensor-step noise figure.
    """
    from tuning.search import Constraints

    given = given or {}
    pm = 30.0 if design is None else design.pm_min_deg
    dm = given.get("dm_min")
    return Constraints(pm_min_deg=pm, dm_min_s=dm_floor_s if dm is None else float(dm),
                       gm_min=float(given["gm_min"]) if given.get("gm_min") is not None else 1.0,
                       ms_max=float(given["ms_max"]) if given.get("ms_max") is not None else None)


def fit_rate_plant(data: Any, fit_lag: bool = True) -> tuple[Any, dict[str, float], dict[str, float], Any]:
    """The rate plant of a test's step data, with the actuator lag when the data show one.

    The FOPTD fit ``b0/(s + a0) e^{-Ls}`` (the design's structure) takes a motor's first-order lag
    as dead time, which is right near the crossover of slow gains and wrong for fast ones (the lag
    costs gain as well as phase): the rate plant ``b0/((s + a0)(lag s + 1)) e^{-Ls}`` is fitted too
    (with ``fit_lag``), the lag by a profile over :data:`LAG_GRID_S` (the input filtered by the lag,
    then the FOPTD fit), and kept when BIC prefers it (one parameter more). The cascade numerics
    (gate, prediction, refinement) use that plant; the design the FOPTD.

    Returns
    -------
    tuple
        ``(fit, rate plant, FOPTD, box)``: the FOPTD's ``IdentifiedAxis``, the rate plant
        (``b0, a0, L`` and ``lag``, ``fit_r2`` when the lag is kept), the FOPTD's ``b0, a0, L``, and
        the lag fit's 95 % box (relative b0, shift of L) or ``None``. ``L`` includes the log's hold.
    """
    from dataclasses import replace as _replace

    from identification import IdentificationError, fit_axis

    ident = fit_axis(data, "foptd", u_limit=None)
    m = ident.model
    # the fitted delay is the one after the held samples: add the hold back (the firmware's
    # output is not held at the log's rate)
    foptd = {"b0": float(m.b0), "a0": float(m.a0), "L": float(m.L) + float(ident.extra.get("hold_delay", 0.0))}
    rate, box = dict(foptd), None
    n = int(np.asarray(data.t).size)
    best = (n * math.log(max(1.0 - float(ident.fit_r2), 1e-12)), 0.0, None)
    if fit_lag and math.isfinite(ident.fit_r2):
        for lag in LAG_GRID_S:
            try:
                f = fit_axis(_replace(data, u=_lagged(np.asarray(data.t), np.asarray(data.u), lag)), "foptd",
                             u_limit=None)
            except (IdentificationError, ValueError):
                continue
            bic = n * math.log(max(1.0 - float(f.fit_r2), 1e-12)) + math.log(n)
            if math.isfinite(bic) and bic < best[0]:
                best = (bic, lag, f)
    if best[2] is not None:
        f = best[2]
        rate = {"b0": float(f.model.b0), "a0": float(f.model.a0),
                "L": float(f.model.L) + float(f.extra.get("hold_delay", 0.0)), "lag": float(best[1]),
                "fit_r2": float(f.fit_r2)}
        box = ((float(f.b0_ci[0]) / float(f.model.b0), float(f.b0_ci[1]) / float(f.model.b0)),
               (float(f.L_ci[0]) - float(f.model.L), float(f.L_ci[1]) - float(f.model.L)))
    return ident, rate, foptd, box


def _warm() -> None:
    """Load the compiled loop (compiled once, then cached) and the numerics' modules (imported lazily elsewhere,
    for a quick CLI): ~1 s not spent while the vehicle hovers. Also each worker's initializer."""
    from tuning.cascade_loop import warm_up

    warm_up()
    import control  # noqa: F401
    import cvxpy  # noqa: F401

    import identification.fit  # noqa: F401
    import tuning.cascade  # noqa: F401
    import tuning.design  # noqa: F401
    import tuning.udeopt  # noqa: F401


def _design_job(pipe: "CascadePipeline", axis: str, model: Any, constraints: Any, identified: Any) -> tuple[Any, ...]:
    """A worker's :meth:`CascadePipeline.design` of one axis, with the state it leaves (merged by the caller)."""
    md = pipe.design(axis, model, constraints, identified)
    return md, pipe.designs[axis], pipe.mappings[axis], pipe.vehicle.mapped[axis]


def box_plants(rate: Mapping[str, float], box: Any) -> tuple[dict[str, float], ...]:
    """The corners of a rate plant's uncertainty box: ``box`` = ``((b0 ratio lo, hi), (L shift lo, hi))``.

    The plants the refinement holds the margins on (b0 scaled, the delay shifted, never below 0 s);
    ``rate_box`` in a design's JSON is the box it held.
    """
    (b_lo, b_hi), (l_lo, l_hi) = box
    return tuple({**rate, "b0": float(rate["b0"]) * b, "L": max(0.0, float(rate["L"]) + dl)}
                 for b in (b_lo, b_hi) for dl in (l_lo, l_hi))


def propose_offline(firmware: Any, params: Mapping[str, float], rates: Mapping[str, Any], angles: Mapping[str, Any],
                    axes: tuple[str, ...], *, settings: DesignSettings | None = None, constraints: Any = None,
                    amplitude_rad: float = math.radians(10.0), ms_in_force: bool = False) -> dict[str, Any]:
    """Offline proposals of a cascade firmware's log: per axis the rate plant, the values in force and the design's.

    Parameters
    ----------
    firmware : Firmware
    params : mapping
        The parameter values the log records (the gains in force, filters, loop rate).
    rates, angles : mapping
        ``identification.read_log`` of the log's rate loop and angle loop, per axis.
    axes : tuple of str
        The axes to propose for.
    settings, constraints : optional
        The design's (default: 0.3 s settling, the design's own bounds).
    amplitude_rad : float, optional
        The angle step the mapping keeps the angle loop linear for (half of it). Default 10 deg.
    ms_in_force : bool, optional
        Hold the refinement no less robust than the log's gains (:class:`CascadePipeline`'s ``ms_in_force``), as
        a tune without ``--ms-max`` does on that firmware. Default False.

    Returns
    -------
    dict
        Per axis: ``model`` (b0, a0, L, fit_r2), ``windows``, ``current`` and ``proposed`` values,
        ``margins_current``/``margins_proposed`` of the firmware's loop, ``notes``, ``problems``; or
        ``error`` saying why not, and which test to fly.
    """
    from identification import IdentificationError, fit_axis
    from identification.segment import find_steps
    from tuning import TuningError

    out: dict[str, Any] = {}
    for axis in axes:
        names = firmware.param_names(axis)
        missing = [n for n in names if n not in params]
        if missing:
            out[axis] = {"error": "the log records no " + ", ".join(missing)}
            continue
        if axis not in rates or axis not in angles:
            out[axis] = {"error": "the log has no rate-loop samples for this axis"}
            continue
        windows = [w for w in find_steps(angles[axis], threshold=0.4 * amplitude_rad, max_length=2.5)
                   if _held_step(angles[axis], w)]
        if not windows:
            out[axis] = {"error": f"no attitude step in the log: fly a {math.degrees(amplitude_rad):.0f} deg {axis} step "
                                  "(mavtune tune flies it) to identify this axis"}
            continue
        try:
            ident = fit_axis(rates[axis], "foptd", windows, u_limit=None)
        except IdentificationError as exc:
            out[axis] = {"error": f"not identified: {exc}"}
            continue
        vehicle = SimpleNamespace(current=dict(params), mapped={}, plan=SimpleNamespace(amplitude=amplitude_rad),
                                  quality=None)
        pipe = CascadePipeline(vehicle, firmware, settings=settings or DesignSettings(settling=0.3),
                               must_improve=False, ms_in_force=ms_in_force)  # offline: propose, and say what it costs
        m = ident.model
        plant = {"b0": float(m.b0), "a0": float(m.a0), "L": float(m.L + ident.extra.get("hold_delay", 0.0))}
        pipe.rate_models[axis] = plant
        current = {n: float(params[n]) for n in names}
        entry: dict[str, Any] = {"model": {**plant, "fit_r2": float(ident.fit_r2),
                                           "b0_ci": [float(v) for v in ident.b0_ci],
                                           "L_ci": [float(v) for v in ident.L_ci]},
                                 "windows": [list(w) for w in windows], "current": current}
        entry["margins_current"] = _margins_json(pipe.assess(axis, None, current))
        try:
            design = pipe.design(axis, pipe.model(axis, ident), constraints, ident)
        except (TuningError, ProfileError, ValueError) as exc:
            entry["error"] = f"no design: {exc}"
            out[axis] = entry
            continue
        info = design.info[firmware.name]
        entry.update(design=design.result.pid.to_dict(), T=design.result.T, proposed=dict(design.params),
                     margins_proposed=_margins_json(pipe.assess(axis, None, design.params)), notes=info["notes"],
                     problems=info["problems"])
        out[axis] = entry
    return out


def _held_step(data: Any, window: tuple[float, float], tol_rad: float = math.radians(0.3)) -> bool:
    """Whether the set-point of ``data`` is held flat within ``window`` after its step (a test's step, not
    a position controller's moving attitude set-point)."""
    if data.r is None:
        return True
    sel = (data.t >= window[0]) & (data.t <= window[1])
    r = np.asarray(data.r)[sel]
    if r.size < 10:
        return False
    jump = int(np.argmax(np.abs(np.diff(r)))) + 1
    before, after = r[:jump], r[jump:]
    return bool(before.size > 2 and after.size > 2 and np.ptp(before) < tol_rad and np.ptp(after) < tol_rad)


def _margins_json(m: Any) -> dict[str, Any]:
    return {"stable": bool(m.stable), "PM_deg": m.pm_deg, "GM": m.gm_upper, "DM_s": m.dm_s, "Ms": m.ms, "wc": m.wc}
