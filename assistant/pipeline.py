"""The numerics a tune session calls: identification, design, assessment, prediction.

Thin adapters from recorded step tests (:class:`assistant.vehicles.hover.steptest.AxisRecord`)
to ``identification`` and ``tuning``; nothing is re-implemented here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from assistant.evaluation import Measured, hold_effort_tv, hold_noise_through, measure
from assistant.vehicles.base import VehicleProfile
from assistant.session import Pipeline, Prediction

__all__ = ["DesignSettings", "DefaultPipeline", "design_for", "identified_box", "measure_record"]


@dataclass(frozen=True)
class DesignSettings:
    """How to identify and design.

    Parameters
    ----------
    settling : float, optional
        Set-point settling time (2 % band) in s. Default 3 (the paper's hover design).
    delta : float, optional
        H-infinity disturbance-rejection level of Theorem 1. Default 1.
    T : float or "auto", optional
        UDE filter constant in s, or ``"auto"`` for the LMI trade-off. Default ``"auto"``.
    structure : str or None, optional
        Identified model structure; ``None`` takes the vehicle profile's
        (``"di"`` on the hover rig). Default ``None``.
    min_fit_r2 : float, optional
        Smallest acceptable fit R². Default 0.8.
    method : {"ude-opt", "paper"} or None, optional
        Design method of :func:`tuning.design`; ``None`` is its default (``"ude-opt"``
        unless ``T`` is a number). Default ``None``.
    robust : bool, optional
        ``ude-opt``: hold the constraints at the four corners of the identified 95 %
        (b0, L) box too. Default True.
    """

    settling: float = 3.0
    delta: float = 1.0
    T: Any = "auto"
    structure: str | None = None
    min_fit_r2: float = 0.8
    method: str | None = None
    robust: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.settling, (int, float)) and math.isfinite(self.settling) and self.settling > 0):
            raise ValueError(f"settling must be a finite time > 0 s, got {self.settling!r}")
        if not (isinstance(self.delta, (int, float)) and math.isfinite(self.delta) and self.delta > 0):
            raise ValueError(f"delta must be finite and > 0, got {self.delta!r}")
        if self.T != "auto" and not (isinstance(self.T, (int, float)) and math.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be 'auto' or a time > 0 s, got {self.T!r}")
        if self.method not in (None, "ude-opt", "paper"):
            raise ValueError(f"method must be 'ude-opt' or 'paper', got {self.method!r}")
        if self.robust and (self.method == "paper" or (self.method is None and self.T != "auto")):
            raise ValueError("a robust design needs the ude-opt method (T automatic)")


def identified_box(model: Any, identified: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """The (b0, L) box of a robust design: ``identified``'s 95 % intervals about ``model``
    (``identification.box_b0_interval``: an SOPTD's b0 by its static gain's where b0 and a0 trade off).

    ``L`` is shifted by the same hold delay as ``model``'s; each interval is widened to
    contain the model's value (the fit's interval is about its own estimate).

    Raises
    ------
    NotIdentifiableError
        When the b0 interval reaches zero: the sign of the gain is not known, and
        no design is robust to that.
    """
    from identification import NotIdentifiableError, box_b0_interval

    b_lo, b_hi = box_b0_interval(float(identified.model.b0), identified.b0_ci, identified.extra)
    hold = float(model.L) - float(identified.model.L)
    l_lo, l_hi = (float(v) + hold for v in identified.L_ci)
    b0, L = float(model.b0), float(model.L)
    if not (math.isfinite(b_lo) and math.isfinite(b_hi) and b_lo * b_hi > 0 and b_lo * b0 > 0):
        raise NotIdentifiableError(f"the 95 % interval of b0 [{b_lo:.4g}, {b_hi:.4g}] does not exclude 0: "
                                   "too uncertain for a robust design")
    return (min(b_lo, b0), max(b_hi, b0)), (max(0.0, min(l_lo, L)), max(l_hi, L))


def design_for(model: Any, settings: DesignSettings, constraints: Any = None, identified: Any = None, *,
               settling: float | None = None, finalists: int | None = None) -> Any:
    """``tuning.design`` of ``model`` with ``settings`` under ``constraints`` (``tuning.search.Constraints``).

    With ``settings.robust`` and ``identified`` given, the constraints also hold at the corners of
    its 95 % (b0, L) box (:func:`identified_box`). ``settling`` overrides ``settings.settling``
    (a vehicle's per-axis default). ``finalists``: how many screened starts ``ude-opt`` runs to
    convergence (``tuning.Seeds.finalists``; ``None``: its default).
    """
    from tuning import DesignProblem, ModelUncertainty, Objective, ReferenceModel, Seeds, solve

    box = identified_box(model, identified) if settings.robust and identified is not None else None
    ref = ReferenceModel.from_settling(settings.settling if settling is None else settling)
    problem = DesignProblem.for_constraints(model, ref, constraints, uncertainty=ModelUncertainty(box=box),
                                            objective=Objective(delta=settings.delta), method=settings.method,
                                            T=settings.T, **({} if finalists is None else {"seeds": Seeds(finalists=finalists)}))
    return solve(problem)


def measure_record(record: Any) -> Measured:
    """Measured indices of one recorded test (see :func:`assistant.evaluation.measure`).

    The set-point window is ``[t_step, t_dist)`` and the disturbance window
    ``[t_dist, min(t_off, t_dist + disturb))``: cut to the planned duration, so a
    test that command latency stretched scores over the same span as the others.
    ``TV_hold`` is the effort's total variation per second over the second half of
    the set-point hold (the response has settled: what is left is noise).
    """
    t_dist, t_end = _windows(record)
    m = measure(record.t, record.r, record.y, record.u, t_step=record.t_step, t_off=t_end,
                amplitude=record.amplitude, t_dist=t_dist, volts=record.volts)
    hold = _hold_window(record)
    return m if hold is None else replace(m, TV_hold=hold_effort_tv(record.t, record.u, *hold))


def _hold_window(record: Any) -> tuple[float, float] | None:
    """The steady part of the set-point hold: its second half, up to the disturbance (vehicle s)."""
    t_dist, t_end = _windows(record)
    end = t_dist if t_dist is not None else t_end
    start = record.t_step + 0.5 * (end - record.t_step)
    return (start, end) if end - start > 0.2 else None


def _windows(record: Any) -> tuple[float | None, float]:
    ends = getattr(record, "window_ends", None)
    return ends if ends is not None else (record.t_dist, record.t_off)


@dataclass
class DefaultPipeline:
    """Identification by ``identification.fit_axis``, design by ``tuning.design``; typed, axis-explicit.

    Every method is told its axis and returns the packages' own types
    (``IdentifiedAxis``, ``PlantModel``, ``Design``, ``Margins``, :class:`Prediction`);
    nothing is kept here: the session stores the results on its axis outcomes.
    ``profile`` maps designs onto the vehicle's gains and gives the controller the
    firmware runs (the session binds the connected vehicle's profile).
    """

    profile: VehicleProfile
    settings: DesignSettings = field(default_factory=DesignSettings)

    def as_pipeline(self) -> Pipeline:
        return Pipeline(identify=self.identify, model=self.model, design=self.design, assess=self.assess,
                        predict=self.predict, measure=self.measure, use_profile=self.use_profile)

    def use_profile(self, profile: VehicleProfile) -> None:
        """Design for ``profile``'s vehicle from now on."""
        self.profile = profile

    def identify(self, axis: str, record: Any) -> Any:
        """The identified axis of ``record``; ``NotIdentifiableError`` when the fit is too poor."""
        from identification import NotIdentifiableError, fit_axis

        ident = fit_axis(record.to_step_data(), self.settings.structure or self.profile.structure)
        if not math.isfinite(ident.fit_r2) or ident.fit_r2 < self.settings.min_fit_r2:
            raise NotIdentifiableError(f"fit R² {ident.fit_r2:.3f} below {self.settings.min_fit_r2:g} "
                                       f"({'; '.join(ident.warnings) or 'model does not explain the data'})")
        return ident

    @staticmethod
    def model(axis: str, ident: Any) -> Any:
        """The model to design with and check against.

        The fitted ``L`` is the pure delay after the held input; a design for the
        sampled on-board controller must also carry the hold's half sample
        (``extra.hold_delay``, docs/interfaces.md).
        """
        return ident.model.with_delay(ident.model.L + float(ident.extra.get("hold_delay", 0.0)))

    def design(self, axis: str, model: Any, constraints: Any = None, identified: Any = None) -> Any:
        """``tuning.design`` for ``model`` under ``constraints`` (``tuning.search.Constraints``, the gate's).

        With ``settings.robust`` and ``identified`` given, the constraints also hold at the
        corners of its 95 % (b0, L) box (``L`` shifted by the hold delay, as :meth:`model`
        does); the box is widened to contain ``model`` if it does not.
        """
        return design_for(model, self.settings, constraints, identified)

    def assess(self, axis: str, model: Any, gains: Mapping[str, float]) -> Any:
        """``tuning.margins.loop_margins`` of the loop the vehicle runs with ``gains`` (the profile's controller)."""
        from tuning.margins import loop_margins

        return loop_margins(model, self.profile.controller(axis, gains))

    def simulate(self, axis: str, model: Any, gains: Mapping[str, float], record: Any) -> Any:
        """The closed-loop response the model predicts for ``record``'s test (time from the step)."""
        from tuning import simulate_closed_loop

        t_dist, t_end = _windows(record)
        dt = float(np.median(np.diff(record.t))) if record.t.size > 1 else 0.01
        kwargs: dict[str, Any] = {"t_end": t_end - record.t_step + dt, "dt": dt, "r_step": record.amplitude}
        if t_dist is not None:
            kwargs.update(d_step=record.volts, d_time=t_dist - record.t_step)
        else:
            kwargs.update(d_step=0.0)
        return simulate_closed_loop(model, self.profile.controller(axis, gains), **kwargs)

    def predict(self, axis: str, model: Any, gains: Mapping[str, float], record: Any) -> Prediction:
        """Indices the design predicts for ``record``'s test, on the same windows as :func:`measure_record`."""
        sim = self.simulate(axis, model, gains, record)
        t_dist, t_end = _windows(record)
        m = measure(sim.t, sim.r, sim.y, sim.u, t_step=0.0, t_off=t_end - record.t_step,
                    amplitude=record.amplitude, t_dist=None if t_dist is None else t_dist - record.t_step,
                    volts=record.volts)
        return Prediction(measured=replace(m, TV_hold=self.predict_hold_noise(axis, model, gains, record)),
                          response=sim)

    def predict_hold_noise(self, axis: str, model: Any, gains: Mapping[str, float], record: Any) -> float | None:
        """The hold's effort noise (TV_hold, V/s) ``gains`` would make of the noise ``record`` measured.

        The settled hold of ``record`` (run with ``record.gains``) is its sensor noise through the old
        loop's ``C S``; through the new loop it is filtered by ``C_new S_new / (C_old S_old) = T_new / T_old``
        (:func:`assistant.evaluation.hold_noise_through`, the loops on ``model``). ``None`` when the record
        ran with these very gains (a re-test predicts nothing of its own noise) or has no hold.
        """
        from tuning.margins import loop_frequency_response

        hold = _hold_window(record)
        old = getattr(record, "gains", None) or {}
        if hold is None or not old or all(math.isclose(float(old.get(k, math.nan)), float(v), rel_tol=1e-9)
                                          for k, v in gains.items()):
            return None
        from assistant.vehicles.base import ProfileError

        try:
            new_c, old_c = self.profile.controller(axis, gains), self.profile.controller(axis, old)
        except (ProfileError, KeyError, ValueError):
            return None  # the record's gains are not a controller of this profile: no prediction (the x4 rule)

        def ratio(w: np.ndarray) -> np.ndarray:
            ln = loop_frequency_response(model, new_c, w)[1]
            lo = loop_frequency_response(model, old_c, w)[1]
            return (ln / (1.0 + ln)) / (lo / (1.0 + lo))

        return hold_noise_through(record.t, record.u, *hold, ratio)

    @staticmethod
    def measure(axis: str, record: Any) -> Measured:
        return measure_record(record)
