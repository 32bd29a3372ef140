"""The numerics a tune session calls: identification, design, assessment, prediction.

Thin adapters from recorded step tests (:class:`assistant.steptest.AxisRecord`)
to ``identification`` and ``tuning``; nothing is re-implemented here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from assistant.evaluation import Measured, measure
from assistant.profiles import HoverProfile, VehicleProfile
from assistant.session import Pipeline

__all__ = ["DesignSettings", "DefaultPipeline", "measure_record"]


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
    """

    settling: float = 3.0
    delta: float = 1.0
    T: Any = "auto"
    structure: str | None = None
    min_fit_r2: float = 0.8

    def __post_init__(self) -> None:
        if not (isinstance(self.settling, (int, float)) and math.isfinite(self.settling) and self.settling > 0):
            raise ValueError(f"settling must be a finite time > 0 s, got {self.settling!r}")
        if not (isinstance(self.delta, (int, float)) and math.isfinite(self.delta) and self.delta > 0):
            raise ValueError(f"delta must be finite and > 0, got {self.delta!r}")
        if self.T != "auto" and not (isinstance(self.T, (int, float)) and math.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be 'auto' or a time > 0 s, got {self.T!r}")


def measure_record(record: Any) -> Measured:
    """Measured indices of one recorded test (see :func:`assistant.evaluation.measure`).

    The set-point window is ``[t_step, t_dist)`` and the disturbance window
    ``[t_dist, min(t_off, t_dist + disturb))``: cut to the planned duration, so a
    test that command latency stretched scores over the same span as the others.
    """
    t_dist, t_end = _windows(record)
    return measure(record.t, record.r, record.y, record.u, t_step=record.t_step, t_off=t_end,
                   amplitude=record.amplitude, t_dist=t_dist, volts=record.volts)


def _windows(record: Any) -> tuple[float | None, float]:
    ends = getattr(record, "window_ends", None)
    return ends if ends is not None else (record.t_dist, record.t_off)


@dataclass
class DefaultPipeline:
    """Identification by ``identification.fit_axis``, design by ``tuning.design``.

    Keeps the last identified axis and design per axis (``identified``,
    ``designs``) and the predicted responses (``predictions``) for the report.
    ``profile`` maps designs onto the vehicle's gains and gives the controller the
    firmware runs (the session binds the connected vehicle's profile).
    """

    settings: DesignSettings = field(default_factory=DesignSettings)
    profile: VehicleProfile = field(default_factory=HoverProfile)
    identified: dict[str, Any] = field(default_factory=dict)
    designs: dict[str, Any] = field(default_factory=dict)
    predictions: dict[str, Any] = field(default_factory=dict)
    _design_models: dict[str, Any] = field(default_factory=dict, repr=False)

    def as_pipeline(self) -> Pipeline:
        return Pipeline(identify=self.identify, design=self.design, assess=self.assess, predict=self.predict,
                        measure=measure_record, use_profile=self.use_profile)

    def use_profile(self, profile: VehicleProfile) -> None:
        """Design for ``profile``'s vehicle from now on."""
        self.profile = profile

    def identify(self, record: Any) -> tuple[Any, dict[str, Any]]:
        from identification import fit_axis

        ident = fit_axis(record.to_step_data(), self.settings.structure or self.profile.structure)
        if not math.isfinite(ident.fit_r2) or ident.fit_r2 < self.settings.min_fit_r2:
            raise ValueError(f"fit R² {ident.fit_r2:.3f} below {self.settings.min_fit_r2:g} "
                             f"({'; '.join(ident.warnings) or 'model does not explain the data'})")
        return self.adopt(record.axis, ident), ident.to_dict()

    def adopt(self, axis: str, ident: Any) -> Any:
        """Keep ``ident`` for ``axis`` and return the model to design with.

        The fitted ``L`` is the pure delay after the held input; a design for the
        sampled on-board controller must also carry the hold's half sample
        (``extra.hold_delay``, docs/interfaces.md).
        """
        self.identified[axis] = ident
        model = ident.model.with_delay(ident.model.L + float(ident.extra.get("hold_delay", 0.0)))
        self._design_models[axis] = model
        return model

    def design(self, model: Any) -> tuple[dict[str, float], dict[str, Any]]:
        from tuning import ReferenceModel, design

        ref = ReferenceModel.from_settling(self.settings.settling)
        result = design(model, ref, T=self.settings.T, delta=self.settings.delta)
        axis = self._axis_of(model)
        if axis is not None:
            self.designs[axis] = result
        return self.profile.gains_from_design(axis or self.profile.axes[0], result), result.to_dict()

    def _axis_of(self, model: Any) -> str | None:
        for axis, design_model in self._design_models.items():
            if design_model is model:
                return axis
        return None

    def assess(self, model: Any, pid: dict[str, float]) -> dict[str, Any]:
        from tuning.margins import loop_margins

        m = loop_margins(model, self.profile.controller(self._axis_of(model) or self.profile.axes[0], pid))
        return {"stable": bool(m.stable), "GM": m.gm_paper, "PM_deg": m.pm_deg, "DM_s": m.dm_s, "Ms": m.ms,
                "noise_gain": m.noise_gain}

    def simulate(self, model: Any, pid: dict[str, float], record: Any) -> Any:
        """The closed-loop response the model predicts for ``record``'s test (time from the step)."""
        from tuning import simulate_closed_loop

        t_dist, t_end = _windows(record)
        dt = float(np.median(np.diff(record.t))) if record.t.size > 1 else 0.01
        kwargs: dict[str, Any] = {"t_end": t_end - record.t_step + dt, "dt": dt, "r_step": record.amplitude}
        if t_dist is not None:
            kwargs.update(d_step=record.volts, d_time=t_dist - record.t_step)
        else:
            kwargs.update(d_step=0.0)
        return simulate_closed_loop(model, self.profile.controller(record.axis, pid), **kwargs)

    def predict(self, model: Any, pid: dict[str, float], record: Any) -> Measured:
        """Indices the design predicts for ``record``'s test, on the same windows as :func:`measure_record`."""
        sim = self.simulate(model, pid, record)
        self.predictions[record.axis] = sim
        t_dist, t_end = _windows(record)
        return measure(sim.t, sim.r, sim.y, sim.u, t_step=0.0, t_off=t_end - record.t_step,
                       amplitude=record.amplitude, t_dist=None if t_dist is None else t_dist - record.t_step,
                       volts=record.volts)
