"""Offline analysis of a log: find the step tests in it, score them, identify and propose gains.

A *test* in a log is a set-point step (a jump of ``r``), optionally followed
by a disturbance step (a jump of ``d`` from 0) before the next set-point
change: the pattern :class:`assistant.steptest.StepTester` records and the
paper's Section VI experiment uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from assistant.evaluation import Measured, measure

__all__ = ["LogTest", "find_tests", "score_test", "as_record", "analyze_log"]


@dataclass(frozen=True)
class LogTest:
    """One test found in a log (times in s of the log, levels in rad / V)."""

    t_step: float
    t_off: float
    r0: float
    amplitude: float
    t_dist: float | None = None
    volts: float = 0.0


def _events(x: np.ndarray, threshold: float) -> list[int]:
    """Indices where ``x`` jumps by more than ``threshold`` between samples."""
    return [int(i) + 1 for i in np.flatnonzero(np.abs(np.diff(x)) > threshold)]


def find_tests(data: Any, *, threshold: float | None = None, min_length: float = 1.0) -> list[LogTest]:
    """Tests in ``data`` (a ``StepData`` with a set-point ``r``).

    Parameters
    ----------
    data : StepData
    threshold : float or None, optional
        Smallest set-point jump (rad) that counts as a step. Default ``None``:
        20 % of the set-point's range.
    min_length : float, optional
        Shortest set-point window kept, s. Default 1.

    Returns
    -------
    list of LogTest
        Empty when the log has no set-point steps.
    """
    if data.r is None or np.ptp(data.r) == 0:
        return []
    t, r = data.t, data.r
    d = data.d if data.d is not None else np.zeros_like(t)
    thr = threshold if threshold is not None else 0.2 * float(np.ptp(r))
    r_events = _events(r, thr)
    d_scale = float(np.ptp(d))
    d_events = _events(d, 0.2 * d_scale) if d_scale > 0 else []
    tests = []
    for k, i in enumerate(r_events):
        end_i = r_events[k + 1] if k + 1 < len(r_events) else t.size - 1
        t_step, t_off = float(t[i]), float(t[end_i])
        r0, amp = float(r[i - 1]), float(r[i] - r[i - 1])
        t_dist, volts = None, 0.0
        inside = [j for j in d_events if i < j < end_i]
        if inside and abs(d[inside[0] - 1]) < 1e-9:
            j = inside[0]
            t_dist, volts = float(t[j]), float(d[j])
            if len(inside) > 1:
                t_off = float(t[inside[1]])  # disturbance removed before the set-point moves
        if (t_dist or t_off) - t_step < min_length:
            continue
        tests.append(LogTest(t_step=t_step, t_off=t_off, r0=r0, amplitude=amp, t_dist=t_dist, volts=volts))
    return tests


def score_test(data: Any, test: LogTest) -> Measured:
    """Measured indices of one test, levels taken relative to the set-point before the step."""
    d = data.d if data.d is not None else np.zeros_like(data.t)
    return measure(data.t, data.r - test.r0, data.y - test.r0, data.u, t_step=test.t_step, t_off=test.t_off,
                   amplitude=test.amplitude, t_dist=test.t_dist, volts=test.volts if test.t_dist is not None else 0.0)


@dataclass
class _Record:
    """A log test shaped like :class:`assistant.steptest.AxisRecord` for the prediction."""

    axis: str
    t: np.ndarray
    t_step: float
    t_dist: float | None
    t_off: float
    amplitude: float
    volts: float


def as_record(data: Any, test: LogTest) -> _Record:
    """The test as a record the pipeline's ``predict`` understands."""
    sel = (data.t >= test.t_step) & (data.t <= test.t_off)
    return _Record(axis=data.axis, t=data.t[sel], t_step=test.t_step, t_dist=test.t_dist, t_off=test.t_off,
                   amplitude=test.amplitude, volts=test.volts)


def analyze_log(data: dict[str, Any], settings: Any, *, progress: Any = None) -> tuple[dict[str, Any], Any]:
    """Identify, design, assess and score every axis of a log (``read_log``'s result).

    Returns the JSON-ready ``{"axes": {axis: {...}}}`` and, per axis, the typed
    ``{"ident": IdentifiedAxis, "design": Design}`` the report plots; an axis that
    cannot be identified carries ``error`` instead of failing the whole log.
    """
    from identification import IdentificationError, fit_axis
    from identification.segment import find_steps

    from assistant.pipeline import DefaultPipeline

    pipeline = DefaultPipeline(settings)
    note = progress or (lambda text: None)
    axes: dict[str, Any] = {}
    fits: dict[str, dict[str, Any]] = {}  # axis -> {"ident", "design"} for the report
    for axis, steps in data.items():
        note(f"{axis}: identify")
        tests = find_tests(steps)
        windows = find_steps(steps) or None
        scored = [asdict_measured(score_test(steps, x), x) for x in tests]  # with or without a model
        try:
            ident = fit_axis(steps, settings.structure or "di", windows)
        except IdentificationError as exc:
            axes[axis] = {"error": f"not identified: {exc}", "tests": scored}
            continue
        entry: dict[str, Any] = {"model": ident.to_dict(), "windows": [list(w) for w in (windows or [])], "tests": scored}
        if not ident.fit_r2 >= settings.min_fit_r2:
            entry["error"] = (f"not identified: fit R² {ident.fit_r2:.3f} below {settings.min_fit_r2:g}"
                              + (f" ({'; '.join(ident.warnings)})" if ident.warnings else ""))
            axes[axis] = entry
            continue
        model = pipeline.model(axis, ident)
        fits[axis] = {"ident": ident}
        note(f"{axis}: design")
        try:
            design = pipeline.design(axis, model)
            gains = pipeline.profile.gains_from_design(axis, design)
        except ValueError as exc:  # tuning.TuningError, ProfileError
            entry["design_error"] = str(exc)
            axes[axis] = entry
            continue
        fits[axis]["design"] = design
        entry["design"] = {**design.to_dict(), **gains}
        m = pipeline.assess(axis, model, gains)
        entry["assessment"] = {"stable": bool(m.stable), "GM": m.gm_paper, "PM_deg": m.pm_deg, "DM_s": m.dm_s,
                               "Ms": m.ms, "noise_gain": m.noise_gain}
        if tests:
            rec = as_record(steps, tests[0])
            try:
                entry["predicted"] = pipeline.predict(axis, model, gains, rec).measured.to_dict()
            except ValueError as exc:
                entry["predicted_error"] = str(exc)
        axes[axis] = entry
    return {"axes": axes}, fits


def asdict_measured(m: Measured, test: LogTest) -> dict[str, Any]:
    """A scored test as JSON: its timing and its indices."""
    return {"t_step": test.t_step, "t_dist": test.t_dist, "t_off": test.t_off, "amplitude": test.amplitude,
            "volts": test.volts, **m.to_dict()}
