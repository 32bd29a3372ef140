"""The tune session: a state machine with time passed in (a clock object).

::

    CONNECT -> BACKUP -> per group of axes:
        TEST -> IDENTIFY -> DESIGN -> GATE -> PUSH -> VERIFY -> RETEST -> EVALUATE -> DECIDE
    -> DONE                      (any failure of the abort check -> ABORTED, original gains restored)

A *group* is all the axes at once (``concurrent=True``: the hover rig's axes
are decoupled, so one test excites the three) or one axis at a time.
Identification, design, gate and prediction are injected (:class:`Pipeline`)
and so is the vehicle (:class:`VehicleLike`), which keeps the machine testable
with a fake clock and a fake vehicle; the real ones are
:mod:`assistant.pipeline` and :class:`assistant.mavlink_vehicle.MavlinkVehicle`.

The one abort check (:meth:`TuneSession._abort_check`) runs between phases
and catches what phases raise: envelope exceeded, link lost, Ctrl-C, timeout.
It restores the original gains and raises :class:`TuneAborted`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Callable, Iterable, Mapping, Protocol

from assistant.evaluation import Decision, KeepCriteria, Measured, decide
from assistant.profiles import HoverProfile, VehicleProfile
from contract import AXES

__all__ = [
    "Phase",
    "Clock",
    "MonotonicClock",
    "VehicleLike",
    "Pipeline",
    "GateLimits",
    "SessionConfig",
    "AxisOutcome",
    "SessionResult",
    "TuneAborted",
    "SessionTimeout",
    "GateRefused",
    "TuneSession",
    "gate",
]


class Phase(str, Enum):
    CONNECT = "connect"
    BACKUP = "backup"
    TEST = "test"
    IDENTIFY = "identify"
    DESIGN = "design"
    GATE = "gate"
    PUSH = "push"
    VERIFY = "verify"
    RETEST = "re-test"
    EVALUATE = "evaluate"
    DECIDE = "decide"
    DONE = "done"
    ABORTED = "aborted"


class TuneAborted(RuntimeError):
    """The session stopped early; ``restored`` tells whether the original gains are back."""

    def __init__(self, reason: str, *, restored: bool, result: "SessionResult | None" = None) -> None:
        tail = "original gains restored" if restored else "ORIGINAL GAINS NOT RESTORED (use `mavtune params restore`)"
        super().__init__(f"tune aborted: {reason}; {tail}")
        self.reason = reason
        self.restored = restored
        self.result = result


class SessionTimeout(TimeoutError):
    """The session ran past its wall-clock budget."""


class GateRefused(ValueError):
    """A design failed the gate (the message lists why)."""


class Clock(Protocol):
    def now(self) -> float:
        """Seconds, monotonic."""


class MonotonicClock:
    """The real clock: ``time.monotonic()``."""

    def now(self) -> float:
        return time.monotonic()


class VehicleLike(Protocol):
    """What the session needs from a vehicle (see :class:`assistant.mavlink_vehicle.MavlinkVehicle`)."""

    profile: VehicleProfile  # known after connect()

    def connect(self) -> None: ...
    def backup(self, axes: Iterable[str]) -> dict[str, dict[str, float]]: ...
    def push(self, gains: Mapping[str, Mapping[str, float]], label: str = "tuned") -> None: ...
    def read_gains(self, axes: Iterable[str]) -> dict[str, dict[str, float]]: ...
    def test(self, axes: Iterable[str], plan: Any) -> dict[str, Any]: ...
    def restore(self) -> None: ...
    def check(self) -> None: ...


@dataclass
class Pipeline:
    """The numerics the session calls, injected.

    Attributes
    ----------
    identify : callable
        ``identify(record) -> (model, info_dict)``; raises ``ValueError`` when the data do not identify.
    design : callable
        ``design(model) -> (gains_dict, design_dict)``: the vehicle's gains and the
        design's JSON fields (docs/interfaces.md); raises ``ValueError`` when no design exists.
    assess : callable
        ``assess(model, pid_dict) -> dict`` with ``stable`` (bool, on the
        identified model with its true delay), ``GM``, ``PM_deg``, ``DM_s``.
    predict : callable
        ``predict(model, pid_dict, record) -> Measured`` the response the
        design predicts for the same test; may return ``None``.
    measure : callable
        ``measure(record) -> Measured`` the indices of a recorded test.
    use_profile : callable or None
        ``use_profile(profile)`` called once the vehicle is connected and its
        profile known, so that designs map onto that vehicle. Default None.
    """

    identify: Callable[[Any], tuple[Any, dict[str, Any]]]
    design: Callable[[Any], tuple[dict[str, float], dict[str, Any]]]
    assess: Callable[[Any, dict[str, float]], dict[str, Any]]
    predict: Callable[[Any, dict[str, float], Any], Measured | None]
    measure: Callable[[Any], Measured]
    use_profile: Callable[[VehicleProfile], None] | None = None


@dataclass(frozen=True)
class GateLimits:
    """Minimum robustness of a design before it may be pushed.

    Parameters
    ----------
    pm_min_deg : float, optional
        Phase margin, degrees. Default 30.
    dm_min_s : float, optional
        Delay margin, s. Default 0.02.
    gm_min : float or None, optional
        Gain margin (upper, > 1) if the loop has one; ``None`` skips it.
        Default ``None`` (PID loops on a double integrator are conditionally
        stable: their low-frequency gain margin is below 1 by construction).
    """

    pm_min_deg: float = 30.0
    dm_min_s: float = 0.02
    gm_min: float | None = None


def gate(pid: Mapping[str, float], assessment: Mapping[str, Any], limits: GateLimits, axis: str,
         profile: VehicleProfile | None = None) -> list[str]:
    """Reasons to refuse pushing gains ``pid`` of ``axis`` (empty list: they may be pushed).

    ``profile`` (default the hover rig) checks the gains against the vehicle's bounds.
    """
    profile = profile or HoverProfile()
    problems = profile.check_gains(axis, pid)
    if any("not finite" in p for p in problems):
        return [f"gains not finite: {dict(pid)}"]
    if not assessment.get("stable", False):
        problems.append("closed loop unstable on the identified model with its true delay")
        return problems
    pm, dm, gm = assessment.get("PM_deg"), assessment.get("DM_s"), assessment.get("GM")
    if pm is None or not math.isfinite(pm) or pm < limits.pm_min_deg:
        problems.append(f"phase margin {pm} deg below the minimum {limits.pm_min_deg:g} deg")
    if dm is None or not math.isfinite(dm) or dm < limits.dm_min_s:
        problems.append(f"delay margin {dm} s below the minimum {limits.dm_min_s:g} s")
    if limits.gm_min is not None and (gm is None or not math.isfinite(gm) or gm < limits.gm_min):
        problems.append(f"gain margin {gm} below the minimum {limits.gm_min:g}")
    return problems


@dataclass(frozen=True)
class SessionConfig:
    """What to tune and how.

    Parameters
    ----------
    axes : tuple of str, optional
        Axes to tune. Default all three.
    plan : object, optional
        Test plan handed to ``vehicle.test`` (:class:`assistant.steptest.TestPlan`).
    concurrent : bool, optional
        Test all axes at once (decoupled rig) instead of one at a time. Default True.
    dry_run : bool, optional
        Design and report but push nothing. Default False.
    force : bool, optional
        Push designs the gate refuses. Default False.
    limits : GateLimits, optional
    keep : KeepCriteria, optional
    timeout_s : float, optional
        Wall-clock budget of the whole session (clock seconds). Default 120.
    max_gap_s : float, optional
        Longest telemetry gap (vehicle s) a test may have to be identified or
        evaluated. Default 0.1 (10 samples at 100 Hz).
    """

    axes: tuple[str, ...] = AXES
    plan: Any = None
    concurrent: bool = True
    dry_run: bool = False
    force: bool = False
    limits: GateLimits = GateLimits()
    keep: KeepCriteria = KeepCriteria()
    timeout_s: float = 120.0
    max_gap_s: float = 0.1

    def __post_init__(self) -> None:
        if not self.axes:
            raise ValueError("axes must name at least one axis")
        for axis in self.axes:
            if axis not in AXES:
                raise ValueError(f"axes: {axis!r} is not one of {', '.join(AXES)}")
        if len(set(self.axes)) != len(self.axes):
            raise ValueError(f"axes: repeated axis in {self.axes}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")


@dataclass
class AxisOutcome:
    """Everything the session learnt about one axis (the JSON ``axes.<axis>`` object)."""

    axis: str
    original: dict[str, float] = field(default_factory=dict)
    model: dict[str, Any] | None = None
    design: dict[str, Any] | None = None
    gate: list[str] = field(default_factory=list)
    assessment: dict[str, Any] | None = None
    before: Measured | None = None
    after: Measured | None = None
    predicted: Measured | None = None
    decision: Decision | None = None
    records: dict[str, Any] = field(default_factory=dict)  # "before"/"after" test records
    plant: Any = None  # the identified PlantModel
    pid: dict[str, float] | None = None

    def skip(self, reason: str) -> None:
        self.decision = Decision("skipped", reason, metric="")

    @property
    def active(self) -> bool:
        return self.decision is None

    def to_dict(self) -> dict[str, Any]:
        return {
            "original": self.original,
            "model": self.model,
            "design": self.design,
            "gate": self.gate,
            "before": self.before.to_dict() if self.before else None,
            "after": self.after.to_dict() if self.after else None,
            "predicted": self.predicted.to_dict() if self.predicted else None,
            "decision": self.decision.to_dict() if self.decision else None,
        }


@dataclass
class SessionResult:
    """The session's outcome: per-axis results, phase log, timing."""

    axes: dict[str, AxisOutcome]
    phases: list[tuple[str, str, float]] = field(default_factory=list)  # (phase, axes, clock s)
    state: Phase = Phase.CONNECT
    abort_reason: str | None = None
    restored: bool | None = None
    elapsed_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "abort_reason": self.abort_reason,
            "restored": self.restored,
            "elapsed_s": self.elapsed_s,
            "axes": {a: o.to_dict() for a, o in self.axes.items()},
            **self.extra,
        }


class TuneSession:
    """Runs one tune (see module doc).

    Parameters
    ----------
    vehicle : VehicleLike
    pipeline : Pipeline
    config : SessionConfig
    clock : Clock, optional
        Default :class:`MonotonicClock`.
    confirm : callable or None, optional
        ``confirm(text) -> bool`` asked before pushing; ``None`` pushes without asking.
    on_phase : callable or None, optional
        ``on_phase(phase, axes_text)`` progress callback.
    """

    def __init__(self, vehicle: VehicleLike, pipeline: Pipeline, config: SessionConfig, *,
                 clock: Clock | None = None, confirm: Callable[[str], bool] | None = None,
                 on_phase: Callable[[Phase, str], None] | None = None) -> None:
        self.vehicle = vehicle
        self.pipeline = pipeline
        self.config = config
        self.clock = clock or MonotonicClock()
        self.confirm = confirm
        self.on_phase = on_phase or (lambda phase, axes: None)
        self.result = SessionResult(axes={a: AxisOutcome(a) for a in config.axes})
        self._backed_up = False
        self._pushed = False
        self._t0 = 0.0

    # --- the abort check -----------------------------------------------------------
    def _enter(self, phase: Phase, axes: Iterable[str]) -> None:
        """Every phase starts here: deadline and link, then progress."""
        now = self.clock.now()
        self.result.elapsed_s = now - self._t0
        if now - self._t0 > self.config.timeout_s:
            raise SessionTimeout(f"session exceeded its budget of {self.config.timeout_s:g} s in phase {phase.value}")
        if phase not in (Phase.CONNECT,):
            self.vehicle.check()
        text = ",".join(axes)
        self.result.state = phase
        self.result.phases.append((phase.value, text, now - self._t0))
        self.on_phase(phase, text)

    def _abort_check(self, exc: BaseException) -> TuneAborted:
        """The one place an abort is handled: restore the original gains, say whether it worked."""
        reason = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else (str(exc) or type(exc).__name__)
        restored = True  # also when nothing was pushed: nothing was changed
        if self._backed_up and self._pushed:
            try:
                self.vehicle.restore()
            except (OSError, ValueError, RuntimeError, TimeoutError) as restore_exc:
                restored = False
                reason += f"; restoring failed: {restore_exc}"
        self.result.state = Phase.ABORTED
        self.result.abort_reason = reason
        self.result.restored = restored
        self.result.elapsed_s = self.clock.now() - self._t0
        return TuneAborted(reason, restored=restored, result=self.result)

    # --- running ------------------------------------------------------------------------
    def run(self) -> SessionResult:
        """Run the whole session.

        Raises
        ------
        TuneAborted
            Envelope exceeded, link lost, Ctrl-C, timeout or a failed verify;
            the original gains were restored when ``restored`` is True.
        """
        self._t0 = self.clock.now()
        try:
            self._enter(Phase.CONNECT, self.config.axes)
            self.vehicle.connect()
            if self.pipeline.use_profile is not None:
                self.pipeline.use_profile(self.vehicle.profile)
            self._enter(Phase.BACKUP, self.config.axes)
            originals = self.vehicle.backup(self.config.axes)
            self._backed_up = True
            for axis, outcome in self.result.axes.items():
                outcome.original = dict(originals[axis])
            groups = [list(self.config.axes)] if self.config.concurrent else [[a] for a in self.config.axes]
            for group in groups:
                self._tune_group(group)
            self._enter(Phase.DONE, self.config.axes)
        except (KeyboardInterrupt, Exception) as exc:  # noqa: BLE001 - safety: any failure restores the gains
            raise self._abort_check(exc) from exc
        self.result.elapsed_s = self.clock.now() - self._t0
        return self.result

    def _active(self, group: list[str]) -> list[str]:
        return [a for a in group if self.result.axes[a].active]

    def _tune_group(self, group: list[str]) -> None:
        out = self.result.axes
        self._enter(Phase.TEST, group)
        records = self.vehicle.test(group, self.config.plan)
        for axis in group:
            out[axis].records["before"] = records[axis]
            out[axis].before = self.pipeline.measure(records[axis])

        self._enter(Phase.IDENTIFY, group)
        for axis in self._active(group):
            gap = getattr(records[axis], "max_gap", 0.0)
            if gap > self.config.max_gap_s:
                out[axis].skip(f"telemetry lost for {gap:.2f} s during the test (overloaded link or host?)")
                continue
            try:
                plant, info = self.pipeline.identify(records[axis])
            except ValueError as exc:
                out[axis].skip(f"not identified: {exc}")
                continue
            out[axis].plant, out[axis].model = plant, info

        self._enter(Phase.DESIGN, self._active(group))
        for axis in self._active(group):
            try:
                pid, info = self.pipeline.design(out[axis].plant)
            except ValueError as exc:
                out[axis].skip(f"no design: {exc}")
                continue
            out[axis].pid, out[axis].design = dict(pid), info

        self._enter(Phase.GATE, self._active(group))
        for axis in self._active(group):
            o = out[axis]
            try:
                o.assessment = self.pipeline.assess(o.plant, o.pid)
            except ValueError as exc:
                o.assessment = {"stable": False, "error": str(exc)}
            o.gate = gate(o.pid, o.assessment, self.config.limits, axis, self.vehicle.profile)
            if o.gate and not self.config.force:
                o.skip("gate refused: " + "; ".join(o.gate))
                continue
            try:
                o.predicted = self.pipeline.predict(o.plant, o.pid, records[axis])
            except ValueError as exc:
                o.predicted = None
                o.gate.append(f"no prediction: {exc}")

        ready = self._active(group)
        if not ready:
            return
        if self.config.dry_run:
            for axis in ready:
                out[axis].decision = Decision("dry-run", "designed and gated; nothing pushed (--dry-run)", metric="")
            return
        if self.confirm is not None:
            text = "; ".join(f"{a}: " + ", ".join(f"{k}={v:.4g}" for k, v in out[a].pid.items()) for a in ready)
            if not self.confirm(f"push {text}?"):
                for axis in ready:
                    out[axis].decision = Decision("declined", "the user declined the push", metric="")
                return

        self._enter(Phase.PUSH, ready)
        self._pushed = True  # from here on an abort restores
        self.vehicle.push({a: out[a].pid for a in ready}, label="tuned")

        self._enter(Phase.VERIFY, ready)
        stored = self.vehicle.read_gains(ready)
        for axis in ready:
            for key, want in out[axis].pid.items():
                got = stored[axis].get(key)
                if got is None or not math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-9):
                    raise RuntimeError(f"verify failed: {axis} {key} reads back {got}, pushed {want}")

        self._enter(Phase.RETEST, ready)
        after = self.vehicle.test(ready, self.config.plan)

        self._enter(Phase.EVALUATE, ready)
        for axis in ready:
            o = out[axis]
            o.records["after"] = after[axis]
            o.after = self.pipeline.measure(after[axis])
            try:  # the prediction for the test as it really ran (latency can stretch its phases)
                o.predicted = self.pipeline.predict(o.plant, o.pid, after[axis])
            except ValueError as exc:
                o.gate.append(f"no prediction for the re-test: {exc}")

        self._enter(Phase.DECIDE, ready)
        revert = {}
        for axis in ready:
            o = out[axis]
            gap = getattr(after[axis], "max_gap", 0.0)
            if gap > self.config.max_gap_s:
                o.decision = Decision("reverted", f"re-test lost telemetry for {gap:.2f} s: not measurable",
                                      metric=self.config.keep.metric)
            else:
                o.decision = decide(o.before, o.after, o.predicted, self.config.keep)
            if not o.decision.kept:
                revert[axis] = o.original
        if revert:
            self.vehicle.push(revert, label="original")
