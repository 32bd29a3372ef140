"""Offline analysis of a log: find the step tests in it, score them, identify and propose gains.

A *test* in a log is a set-point step (a jump of ``r``), optionally followed
by a disturbance step (a jump of ``d`` from 0) before the next set-point
change: the pattern :class:`assistant.vehicles.hover.steptest.StepTester` records and the
paper's Section VI experiment uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from assistant.evaluation import Measured, measure

__all__ = ["LogTest", "AxisAnalysis", "find_tests", "score_test", "as_record", "analyze_axis", "analyze_axes", "analyze_log"]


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
    data = _in_flight(data)  # a step before arming (the heading settling on the ground) is no test
    if data is None or data.r is None or np.ptp(data.r) == 0:
        return []
    t, r = data.t, data.r
    d = data.d if data.d is not None else np.zeros_like(t)
    thr = threshold if threshold is not None else 0.2 * float(np.ptp(r))
    r_events = _events(r, thr)
    if not r_events:  # a shaped set-point (ArduPilot's input shaping) moves over several samples: its steps
        from identification.segment import setpoint_steps

        r_events = [i for i in setpoint_steps(t, r, threshold, 0.5) if i > 0]
    d_scale = float(np.ptp(d))
    d_events = _events(d, 0.2 * d_scale) if d_scale > 0 else []
    tests = []
    spacing = float(np.median(np.diff(t[r_events]))) if len(r_events) > 1 else None
    for k, i in enumerate(r_events):
        end_i = r_events[k + 1] if k + 1 < len(r_events) else t.size - 1
        if k + 1 == len(r_events) and spacing is not None:  # the last test lasts as long as the others
            end_i = min(end_i, int(np.searchsorted(t, t[i] + spacing)))
        t_step, t_off = float(t[i]), float(t[end_i])
        r0 = float(r[i - 1])
        settled = r[i:end_i]
        jump = float(r[i] - r[i - 1])
        amp = jump if abs(jump) > thr or settled.size == 0 else float(np.median(settled[settled.size // 2 :]) - r0)
        if amp == 0.0:
            continue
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


def _in_flight(data: Any) -> Any:
    """``data`` from its first to its last sample in the reader's flight segments (armed spans); all of
    it when the reader gave none; ``None`` when no sample is in flight."""
    segments = getattr(data, "segments", ())
    if not segments:
        return data
    keep = np.zeros(data.t.size, dtype=bool)
    for t0, t1 in segments:
        keep |= (data.t >= t0) & (data.t <= t1)
    if keep.sum() < 2:
        return None
    return data if keep.all() else data.select(float(data.t[keep][0]), float(data.t[keep][-1]))


def delay_parts(identified: Any) -> dict[str, float]:
    """The delay a design uses (s) and its parts: the fit's pure delay and the hold's half sample.

    ``design_s = fit_s + hold_s`` (``DefaultPipeline.model``, docs/interfaces.md); this is the delay
    every report shows, so that the figure read is the one the gains were designed for.
    """
    fit = float(identified.model.L)
    hold = float(identified.extra.get("hold_delay", 0.0))
    return {"design_s": fit + hold, "fit_s": fit, "hold_s": hold}


def stream_too_slow(steps: Any, identified: Any) -> str | None:
    """Why the samples cannot resolve the loop's delay, or ``None`` when they can.

    The rule: a pure delay is seen in sampled data to about one sample period ``dt``; a fit whose
    delay is below ``dt`` (the search's lower bound, 0, included) has not measured it. A design on it
    would count on a phase margin the loop may not have: at a crossover ``wc`` the unseen delay costs
    up to ``wc dt`` rad (ArduCopter's rate loop designed from its 400 Hz DataFlash log crosses at
    ~30 rad/s: a 50 Hz telemetry stream, 20 ms a sample, leaves 34 deg unknown, more than the 30 deg
    the design keeps).
    """
    sel = np.zeros(steps.t.size, dtype=bool)
    for t0, t1 in (identified.extra.get("windows") or [(steps.t[0], steps.t[-1])]):
        sel |= (steps.t >= t0) & (steps.t <= t1)
    t = steps.t[sel] if sel.sum() > 2 else steps.t
    dt = float(np.median(np.diff(t)))
    fit = float(identified.model.L)
    if not (dt > 0 and fit < dt):
        return None
    return (f"not identified: too slow for the loop: samples every {dt * 1e3:.0f} ms ({1 / dt:.0f} Hz) cannot resolve its delay "
            f"(the fit's L = {fit * 1e3:.1f} ms is below one sample period); no gains are proposed from it")


def score_test(data: Any, test: LogTest) -> Measured:
    """Measured indices of one test, levels taken relative to the set-point before the step."""
    return measure(data.t, data.r - test.r0, data.y - test.r0, data.u, t_step=test.t_step, t_off=test.t_off,
                   amplitude=test.amplitude, t_dist=test.t_dist, volts=test.volts if test.t_dist is not None else 0.0)


@dataclass
class _Record:
    """A log test shaped like :class:`assistant.vehicles.hover.steptest.AxisRecord` for the prediction."""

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


@dataclass
class AxisAnalysis:
    """What ``mavtune analyze`` found for one axis (typed; ``to_dict`` is the JSON of ``out["axes"][axis]``).

    Attributes
    ----------
    axis, loop : str
        The axis and what the fitted data measure: ``angle`` (rad) or ``rate`` (rad/s).
    units : str
        The log fields and units used (the reader's ``StepData.units``).
    windows : list of (float, float)
        Data windows fitted, s.
    tests : list of dict
        The responses found in the log, scored (``asdict_measured``).
    identified : IdentifiedAxis or None
        The model, ``None`` when the data cannot identify it (then ``error`` says why).
    error : str or None
        Why the axis has no usable model.
    design, assessment, predicted : dict or None
        Proposed gains (angle loop of the hover rig), their assessment and predicted test indices.
    notes : list of str
        What was not done and why (e.g. no gains proposed for a rate loop).
    """

    axis: str
    loop: str = "angle"
    units: str = ""
    windows: list = field(default_factory=list)
    tests: list = field(default_factory=list)
    identified: Any = None
    error: str | None = None
    design: dict | None = None
    design_error: str | None = None
    assessment: dict | None = None
    predicted: dict | None = None
    predicted_error: str | None = None
    notes: list = field(default_factory=list)
    design_result: Any = None  # the tuning Design (for the report's figures)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"loop": self.loop, "units": self.units, "windows": [list(w) for w in self.windows],
                               "tests": self.tests}
        if self.identified is not None:
            out["model"] = self.identified.to_dict()
            if self.error is None:  # the delay a design on this model uses (none on a refused model)
                out["delay"] = delay_parts(self.identified)
        for key in ("error", "design", "design_error", "assessment", "predicted", "predicted_error"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        if self.notes:
            out["notes"] = list(self.notes)
        return out


def _responses(steps: Any) -> Any:
    """The data whose set-point responses are scored: the angle loop of the same log when ``steps`` is its rate
    loop (a pilot judges the attitude response), else ``steps``."""
    if steps.loop != "rate" or not steps.source:
        return steps
    from identification import IdentificationError, read_log

    try:
        return read_log(steps.source, steps.axis, loop="angle")[steps.axis]
    except (IdentificationError, KeyError):
        return steps


def analyze_axis(axis: str, steps: Any, settings: Any, pipeline: Any, note: Any, vehicle: str | None = None) -> AxisAnalysis:
    """Identify one axis, and for the angle loop design, assess and predict; see :func:`analyze_log`.

    ``vehicle``: the name of the log's vehicle when its proposal is in its own parameters (then no
    hover-format design here); ``None`` otherwise. Default None.
    """
    from identification import IdentificationError, fit_axis
    from identification.segment import find_steps

    result = AxisAnalysis(axis=axis, loop=steps.loop, units=steps.units)
    responses = _responses(steps)
    result.tests = [asdict_measured(score_test(responses, x), x) for x in find_tests(responses)]
    windows = find_steps(steps) or None
    result.windows = list(windows or [])
    normalized = "normalized" in steps.units  # ArduPilot / PX4 outputs: -1..1, no 10 V actuator limit
    structure = settings.structure if steps.loop == "angle" else None  # None: the rate loop's b0/(s + a0)
    try:
        ident = fit_axis(steps, structure, windows, u_limit=None if normalized else 10.0)
    except IdentificationError as exc:
        result.error = f"not identified: {exc}"
        return result
    result.identified = ident
    from identification.quality import judge_fit

    verdict = judge_fit(steps, ident, settings.min_fit_r2, u_limit=None if normalized else 10.0)
    if not verdict.ok:
        result.error = (f"not identified: {verdict.reason}"
                        + (f" ({'; '.join(ident.warnings)})" if ident.warnings else ""))
        return result
    if verdict.fit_r2 < settings.min_fit_r2:
        result.notes.append(f"identified against the noise floor: {verdict.reason}")
    slow = stream_too_slow(steps, ident)
    if slow is not None:
        result.error = slow
        return result
    model = pipeline.model(axis, ident)
    if vehicle is not None:  # one proposal per log: the vehicle's own parameters, never the hover's 2-DOF PID
        result.notes.append(f"this {vehicle} log's gains are proposed in {vehicle}'s own parameters (under \"{vehicle}\")")
        return result
    if steps.loop == "rate":
        result.notes.append("rate-loop model only: gains for this vehicle's rate controller are not proposed here")
        return result
    note(f"{axis}: design")
    try:
        design = pipeline.design(axis, model, None, ident)
        gains = pipeline.profile.gains_from_design(axis, design)
    except ValueError as exc:  # tuning.TuningError, ProfileError
        result.design_error = str(exc)
        return result
    result.design_result = design
    result.design = {**design.to_dict(), **gains}
    m = pipeline.assess(axis, model, gains)
    result.assessment = {"stable": bool(m.stable), "GM": m.gm_paper, "GM_lower": m.gm_lower, "GM_upper": m.gm_upper,
                         "PM_deg": m.pm_deg, "DM_s": m.dm_s, "Ms": m.ms, "noise_gain": m.noise_gain}
    tests = find_tests(responses)
    if tests:
        rec = as_record(responses, tests[0])
        try:
            result.predicted = pipeline.predict(axis, model, gains, rec).measured.to_dict()
        except ValueError as exc:
            result.predicted_error = str(exc)
    return result


def analyze_axes(data: dict[str, Any], settings: Any, *, progress: Any = None,
                 vehicle: str | None = None) -> tuple[dict[str, AxisAnalysis], Any]:
    """Every axis of a log (``read_log``'s result) as :class:`AxisAnalysis`, and the pipeline used (it keeps
    nothing: the results are typed). ``vehicle``: see :func:`analyze_axis`."""
    from assistant.pipeline import DefaultPipeline
    from assistant.vehicles.hover import HoverProfile  # the logs of an on-board 2-DOF PID (MCAP, CSV, tlog)

    pipeline = DefaultPipeline(HoverProfile(), settings)
    note = progress or (lambda text: None)
    results: dict[str, AxisAnalysis] = {}
    for axis, steps in data.items():
        note(f"{axis}: identify")
        results[axis] = analyze_axis(axis, steps, settings, pipeline, note, vehicle)
    return results, pipeline


def analyze_log(data: dict[str, Any], settings: Any, *, progress: Any = None) -> tuple[dict[str, Any], Any]:
    """Identify, design, assess and score every axis of a log (``read_log``'s result).

    Returns the JSON-ready ``{"axes": {axis: AxisAnalysis.to_dict()}}`` and, per axis, the typed
    ``{"ident", "design"}`` the report plots; an axis that cannot be identified carries ``error``
    instead of failing the whole log. :func:`analyze_axes` gives the typed results.
    """
    source = str(getattr(next(iter(data.values()), None), "source", "") or "")
    from assistant.vehicles import profile_of_log

    profile = profile_of_log(source)
    own = profile if profile is not None and profile.proposes_from_logs else None
    results, _ = analyze_axes(data, settings, progress=progress, vehicle=own.name if own is not None else None)
    fits = {axis: {"ident": r.identified if r.error is None else None, "design": r.design_result}
            for axis, r in results.items()}
    out: dict[str, Any] = {"axes": {axis: r.to_dict() for axis, r in results.items()}}
    if own is not None:  # the vehicle's own parameters, under its name: the log's one proposal
        rate_models = {a: r.identified for a, r in results.items()
                       if r.error is None and r.identified is not None and r.loop == "rate"}
        proposal = own.propose_from_log(source, progress, identified=rate_models)
        if proposal is None:  # its telemetry, not its on-board log
            why = sorted({r.error for r in results.values() if r.error})
            proposal = {"error": f"no {own.name} proposal from this log: "
                                 + ("; ".join(why) if why else f"{own.name} gains are proposed from its on-board log")}
        out["vehicle"] = own.name
        out[own.name] = proposal
    return out, fits


def asdict_measured(m: Measured, test: LogTest) -> dict[str, Any]:
    """A scored test as JSON: its timing and its indices."""
    return {"t_step": test.t_step, "t_dist": test.t_dist, "t_off": test.t_off, "amplitude": test.amplitude,
            "volts": test.volts, **m.to_dict()}
