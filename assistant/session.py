"""The tune session: one state machine for every vehicle, with time passed in (a clock object).

::

    CONNECT -> BACKUP -> per group of axes:
        TEST -> IDENTIFY -> DESIGN -> GATE -> PUSH -> VERIFY -> RETEST -> EVALUATE -> DECIDE
    -> DONE          (any failure of the abort check -> ABORTED, original gains restored)

:data:`TRANSITIONS` is the table of allowed moves; :meth:`TuneSession._enter` refuses
any other. A *group* is all the axes at once (``concurrent=True``: the hover rig's
axes are decoupled, so one test excites the three) or one axis at a time; GATE goes
straight to the next group's TEST (or DONE) when nothing is to be pushed.

The numerics are injected (:class:`Pipeline`: each step is told its axis and returns
typed results, kept on the :class:`AxisOutcome`) and so is the vehicle
(:class:`VehicleLike`), which keeps the machine testable with a fake clock and a fake
vehicle; the real ones are :mod:`assistant.pipeline` and
:class:`assistant.vehicles.hover.vehicle.MavlinkVehicle`.

**The abort check** (:meth:`TuneSession.tick`) runs on every tick: on each phase entry
and from inside every vehicle wait (the vehicle calls ``on_tick``). It checks the
session budget, the phase's own timeout and the vehicle (link; envelope during a
test). Whatever stops the session is handled in one place
(:meth:`TuneSession._abort`): the original gains go back in a safe order, read back
per parameter, and :class:`TuneAborted` says what the vehicle holds.

**Safe writes**: gains reach the vehicle one parameter at a time, so the order of the
writes is chosen (:func:`assistant.params.plan_writes`) so that every prefix is stable
with margins on the identified model, judged by the gate's own margin code
(``tuning.search.Constraints.margin_failures``); a push for which no such order exists,
even through intermediate sets, is refused.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any, Callable, Iterable, Mapping, Protocol

from assistant.evaluation import Decision, KeepCriteria, Measured, decide, ms_advice
from assistant.params import NoSafeOrderError, PrefixCheck, RestoreError, WritePlan, plan_writes
from assistant.vehicles.base import ProfileError, VehicleProfile
from contract import AXES
from identification import IdentificationError
from tuning.errors import TuningError
from tuning.filters import DEFAULT_EFFORT_NOISE_MAX_V
from tuning.search import DEFAULT_MS_MAX, Constraints

__all__ = [
    "Phase",
    "TRANSITIONS",
    "Clock",
    "MonotonicClock",
    "VehicleLike",
    "Pipeline",
    "Prediction",
    "SessionConfig",
    "AxisOutcome",
    "SessionResult",
    "TuneAborted",
    "SessionTimeout",
    "PhaseTimeout",
    "PromptUnavailable",
    "TuneSession",
    "gate",
    "relaxed",
    "DEFAULT_PHASE_TIMEOUTS",
    "GATE_RTOL",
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


#: The allowed moves (ABORTED is reachable from every state but DONE, by the abort check).
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.CONNECT: frozenset({Phase.BACKUP}),
    Phase.BACKUP: frozenset({Phase.TEST}),
    Phase.TEST: frozenset({Phase.IDENTIFY}),
    Phase.IDENTIFY: frozenset({Phase.DESIGN}),
    Phase.DESIGN: frozenset({Phase.GATE}),
    Phase.GATE: frozenset({Phase.PUSH, Phase.TEST, Phase.DONE}),  # nothing to push: next group or done
    Phase.PUSH: frozenset({Phase.VERIFY}),
    Phase.VERIFY: frozenset({Phase.RETEST}),
    Phase.RETEST: frozenset({Phase.EVALUATE}),
    Phase.EVALUATE: frozenset({Phase.DECIDE}),
    Phase.DECIDE: frozenset({Phase.TEST, Phase.DONE}),
    Phase.DONE: frozenset(),
    Phase.ABORTED: frozenset(),
}

#: Wall (clock) seconds each phase may last; the session budget bounds the whole.
DEFAULT_PHASE_TIMEOUTS: dict[str, float] = {
    "connect": 30.0, "backup": 60.0, "test": 90.0, "identify": 60.0, "design": 120.0, "gate": 60.0,
    "push": 60.0, "verify": 30.0, "re-test": 90.0, "evaluate": 30.0, "decide": 60.0,
}


class TuneAborted(RuntimeError):
    """The session stopped early; ``restored`` tells whether the original gains are back (read back)."""

    def __init__(self, reason: str, *, restored: bool, result: "SessionResult | None" = None,
                 restore_command: str = "") -> None:
        tail = ("original gains restored" if restored else
                "ORIGINAL GAINS NOT RESTORED" + (f" (finish with `{restore_command}`)" if restore_command
                                                 else " (use `mavtune params restore`)"))
        super().__init__(f"tune aborted: {reason}; {tail}")
        self.reason = reason
        self.restored = restored
        self.result = result


class SessionTimeout(TimeoutError):
    """The session ran past its budget."""


class PhaseTimeout(SessionTimeout):
    """One phase ran past its own timeout."""


class PromptUnavailable(RuntimeError):
    """The confirmation could not be asked (no terminal): nothing is pushed, and the summary says why."""


class Clock(Protocol):
    def now(self) -> float:
        """Seconds, monotonic."""


class MonotonicClock:
    """The real clock: ``time.monotonic()``."""

    def now(self) -> float:
        return time.monotonic()


class VehicleLike(Protocol):
    """What the session needs from a vehicle (see :class:`assistant.vehicles.hover.vehicle.MavlinkVehicle`).

    ``on_tick`` is set by the session; the vehicle calls it from inside every wait
    (it raises to abort). ``restore_command`` is the command line that finishes a
    restore from the backup.
    """

    profile: VehicleProfile  # known after connect()
    on_tick: Callable[[], None] | None
    restore_command: str

    def connect(self) -> None: ...
    def backup(self, axes: Iterable[str]) -> dict[str, dict[str, float]]: ...
    def push(self, plan: WritePlan, label: str = "tuned") -> None: ...
    def read_gains(self, axes: Iterable[str]) -> dict[str, dict[str, float]]: ...
    def known_gains(self, axis: str) -> dict[str, float] | None: ...
    def test(self, axes: Iterable[str], plan: Any) -> dict[str, Any]: ...
    def restore(self, safe: Callable[[str, Mapping[str, float]], PrefixCheck] | None) -> Any: ...
    def check(self) -> None: ...


@dataclass(frozen=True)
class Prediction:
    """What the design predicts for one test: its indices and the simulated response (``t, r, y, u``)."""

    measured: Measured
    response: Any = None


@dataclass
class Pipeline:
    """The numerics the session calls, injected; every step is told its axis.

    Attributes
    ----------
    identify : callable
        ``identify(axis, record) -> IdentifiedAxis``; raises an
        ``identification.IdentificationError`` when the data do not identify.
    model : callable
        ``model(axis, identified) -> PlantModel``: the plant the design and every
        check are made on (the identified one with the controller's hold delay).
    design : callable
        ``design(axis, model, constraints, identified) -> tuning.Design``; raises a
        ``tuning.TuningError`` when no design meets ``constraints``. ``identified``
        (the ``IdentifiedAxis``) gives the intervals of a robust design.
    assess : callable
        ``assess(axis, model, gains) -> tuning.margins.Margins`` of the loop the
        vehicle runs with ``gains`` (its profile's controller).
    predict : callable
        ``predict(axis, model, gains, record) -> Prediction`` for the same test.
    measure : callable
        ``measure(axis, record) -> Measured``, the indices of a recorded test.
    use_profile : callable or None
        ``use_profile(profile)`` once the vehicle is connected. Default None.
    loop_response : callable or None
        ``loop_response(axis, model, gains, omega) -> L(jω)``: the loop the vehicle runs with
        ``gains``, broken at the plant input, with the delay (the report's Bode plot). ``None``: the
        2-DOF PID of the gains on the model. Default None.
    design_many : callable or None
        ``design_many({axis: (model, constraints, identified)}) -> {axis: design or error}``: the
        group's designs at once (side by side while the vehicle hovers); an error is one of the
        axis errors ``design`` raises. ``None``: ``design`` axis by axis. Default None.
    start : callable or None
        ``start()`` when the session starts, before it connects (e.g. start worker processes on the
        ground). Default None.
    close : callable or None
        ``close()`` when the session ends, whatever the outcome (e.g. stop worker processes). Default None.
    """

    identify: Callable[[str, Any], Any]
    model: Callable[[str, Any], Any]
    design: Callable[[str, Any, Constraints, Any], Any]
    assess: Callable[[str, Any, Mapping[str, float]], Any]
    predict: Callable[[str, Any, Mapping[str, float], Any], Prediction]
    measure: Callable[[str, Any], Measured]
    use_profile: Callable[[VehicleProfile], None] | None = None
    loop_response: Callable[[str, Any, Mapping[str, float], Any], Any] | None = None
    design_many: Callable[[Mapping[str, tuple[Any, Any, Any]]], Mapping[str, Any]] | None = None
    start: Callable[[], None] | None = None
    close: Callable[[], None] | None = None


#: Relative tolerance of the gate on each bound: the design's own (``tuning.udeopt`` reports a design
#: feasible within 2e-3 of its bounds; an optimizer ends on them).
GATE_RTOL = 2e-3

# The packages' own "this axis cannot be done" errors; anything else is a bug and aborts.
_AXIS_ERRORS = (IdentificationError, TuningError, ProfileError)


def gate(gains: Mapping[str, float], margins: Any, constraints: Constraints, axis: str,
         profile: VehicleProfile) -> list[str]:
    """Reasons to refuse pushing ``gains`` of ``axis`` (empty list: they may be pushed).

    ``margins`` is a ``tuning.margins.Margins`` (or ``None`` when they could not be
    computed); ``constraints`` is the same :class:`tuning.search.Constraints` the
    automatic design used; ``profile`` checks the vehicle's bounds.
    """
    problems = profile.check_gains(axis, gains)
    if any("not finite" in p for p in problems):
        return [f"gains not finite: {dict(gains)}"]
    if margins is None:
        return problems + ["margins could not be computed on the identified model"]
    if not margins.stable:
        return problems + ["closed loop unstable on the identified model with its true delay"]
    return problems + [f"{f} on the identified model{_option_of(f)}"
                       for f in constraints.margin_failures(margins, rtol=GATE_RTOL)]


#: The tune option that sets each gate bound (named in a refusal, so the user knows what to change).
_GATE_OPTIONS = (("PM ", "--pm-min"), ("DM ", "--dm-min"), ("GM_", "--gm-min"), ("Ms ", "--ms-max"),
                 ("noise ", "--noise-max"), ("effort_noise ", "--noise-max"))


def _option_of(failure: str) -> str:
    """`` (bound: --option)`` for a margin failure of :meth:`tuning.search.Constraints.margin_failures`."""
    return next((f" (bound: {opt})" for prefix, opt in _GATE_OPTIONS if failure.startswith(prefix)), "")


def relaxed(constraints: Constraints, *endpoints: Any) -> Constraints:
    """The floor of an intermediate gain set of a write sequence (it flies for one parameter round trip).

    Stable with at least half the phase and delay margins of ``constraints`` and the
    square root of its gain margin (half of it in dB), Ms and noise not limited; or,
    where an endpoint (the gains the vehicle flies anyway, or the design) is worse, that
    endpoint's margins. The same margin code as the gate judges it.
    """
    c = replace(constraints, pm_min_deg=0.5 * constraints.pm_min_deg, dm_min_s=0.5 * constraints.dm_min_s,
                gm_min=math.sqrt(constraints.gm_min), effort_noise_max_V=None, mu_min=None, ms_max=None,
                noise_max_V=None)
    for m in endpoints:
        if m is None or not m.stable:
            continue
        gm_eff = min(1.0 / m.gm_lower if m.gm_lower > 0 else math.inf, m.gm_upper)
        c = replace(c, pm_min_deg=min(c.pm_min_deg, m.pm_deg), dm_min_s=min(c.dm_min_s, m.dm_s),
                    gm_min=max(1.0, min(c.gm_min, gm_eff)))
    return c


def _margins_dict(m: Any) -> dict[str, Any] | None:
    if m is None:
        return None
    return {"stable": bool(m.stable), "PM_deg": m.pm_deg, "DM_s": m.dm_s, "GM_lower": m.gm_lower,
            "GM_upper": m.gm_upper, "GM": m.gm_paper, "Ms": m.ms, "effort_noise_V": m.effort_noise_V}


@dataclass(frozen=True)
class SessionConfig:
    """What to tune and how.

    Parameters
    ----------
    axes : tuple of str, optional
        Axes to tune. Default all three.
    plan : object, optional
        Test plan handed to ``vehicle.test`` (:class:`assistant.vehicles.hover.steptest.TestPlan`).
    concurrent : bool, optional
        Test all axes at once (decoupled rig) instead of one at a time. Default True.
    dry_run : bool, optional
        Design and report but push nothing. Default False.
    force : bool, optional
        Push designs the gate refuses (never one without a safe write order). Default False.
    constraints : tuning.search.Constraints, optional
        The ONE rule set of the automatic design and the push gate. Default: the design's
        own defaults (PM 30 deg, GM 2 both ways, Ms 1.4, noise 1 V per sensor step, effort
        jump 1 V), DM from ``dm_min_fraction``.
    dm_min_fraction : float or None, optional
        The minimum delay margin is at least this fraction of each axis's model delay
        (on top of ``constraints.dm_min_s``); ``None`` uses ``constraints.dm_min_s`` alone.
        Default 0.5 (the design's default).
    gate_constraints : tuning.search.Constraints or None, optional
        The gate's own rule set, for a vehicle whose firmware runs a loop other than the design's
        (a cascade the design is mapped onto: its profile documents it); ``None``: the gate checks
        ``constraints``, the design's. Default None.
    axis_constraints, axis_gate_constraints : mapping, optional
        Axis -> its own rule set of the design (``--ms-max roll=2.2,...``) and of the gate, in place
        of ``constraints`` and ``gate_constraints`` for that axis. Default: none.
    keep : KeepCriteria, optional
    timeout_s : float, optional
        Budget of the whole session (clock s). Default 180.
    phase_timeouts : mapping, optional
        Clock seconds per phase (:data:`DEFAULT_PHASE_TIMEOUTS`).
    max_gap_s : float, optional
        Longest telemetry gap (vehicle s) a test may have to be identified or
        evaluated. Default 0.1 (10 samples at 100 Hz).
    """

    axes: tuple[str, ...] = AXES
    plan: Any = None
    concurrent: bool = True
    dry_run: bool = False
    force: bool = False
    constraints: Constraints = Constraints(effort_noise_max_V=DEFAULT_EFFORT_NOISE_MAX_V, ms_max=DEFAULT_MS_MAX,
                                           noise_max_V=DEFAULT_EFFORT_NOISE_MAX_V)
    dm_min_fraction: float | None = 0.5
    gate_constraints: Constraints | None = None
    axis_constraints: Mapping[str, Constraints] = field(default_factory=dict)
    axis_gate_constraints: Mapping[str, Constraints] = field(default_factory=dict)
    keep: KeepCriteria = KeepCriteria()
    timeout_s: float = 180.0
    phase_timeouts: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_PHASE_TIMEOUTS))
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
        if self.dm_min_fraction is not None and not (math.isfinite(self.dm_min_fraction) and self.dm_min_fraction >= 0):
            raise ValueError(f"dm_min_fraction must be None or a finite number >= 0, got {self.dm_min_fraction}")
        for name, value in self.phase_timeouts.items():
            if name not in DEFAULT_PHASE_TIMEOUTS or not value > 0:
                raise ValueError(f"phase_timeouts: {name!r}={value!r} (names: {', '.join(DEFAULT_PHASE_TIMEOUTS)}; > 0 s)")


@dataclass
class AxisOutcome:
    """Everything the session learnt about one axis, typed (the JSON ``axes.<axis>`` object is derived)."""

    axis: str
    original: dict[str, float] = field(default_factory=dict)
    identified: Any = None  # identification.IdentifiedAxis
    plant: Any = None  # the PlantModel designed on and checked against
    constraints: Constraints | None = None
    gate_constraints: Constraints | None = None  # the gate's, when not the design's
    design: Any = None  # tuning.Design
    gains: dict[str, float] | None = None  # what would be pushed (the profile's gain fields)
    margins: Any = None  # tuning.margins.Margins of ``gains``
    original_margins: Any = None
    gate: list[str] = field(default_factory=list)
    before: Measured | None = None
    after: Measured | None = None
    prediction: Prediction | None = None  # THE prediction: for the re-test as it ran, else for the first test
    decision: Decision | None = None
    records: dict[str, Any] = field(default_factory=dict)  # "before"/"after" test records
    writes: list[tuple[str, WritePlan]] = field(default_factory=list)  # (label, plan) in push order
    on_vehicle: str = "original"  # original | designed | mix | unknown

    def skip(self, reason: str) -> None:
        self.decision = Decision("skipped", reason, metric="")

    @property
    def active(self) -> bool:
        return self.decision is None

    @property
    def predicted(self) -> Measured | None:
        return self.prediction.measured if self.prediction is not None else None

    def to_dict(self) -> dict[str, Any]:
        design = None
        if self.design is not None:
            design = dict(self.design.to_dict())
            # One predicted number (``predicted``): the design's nominal eq. (25) value is not repeated here.
            design.pop("IAE_d", None)
            design.pop("IAE_d_sim", None)
        return {
            "original": self.original,
            "model": self.identified.to_dict() if self.identified is not None else None,
            "design": design,
            "gains": self.gains,
            "margins": _margins_dict(self.margins),
            "original_margins": _margins_dict(self.original_margins),
            "constraints": self.constraints.to_dict() if self.constraints is not None else None,
            "gate_constraints": self.gate_constraints.to_dict() if self.gate_constraints is not None else None,
            "gate": self.gate,
            "before": self.before.to_dict() if self.before else None,
            "after": self.after.to_dict() if self.after else None,
            "predicted": self.predicted.to_dict() if self.predicted else None,
            "decision": self.decision.to_dict() if self.decision else None,
            "writes": [{"label": label, **plan.to_dict()} for label, plan in self.writes],
            "on_vehicle": self.on_vehicle,
        }


@dataclass
class SessionResult:
    """The session's outcome: per-axis results, phase log, timing, the restore's read-back."""

    axes: dict[str, AxisOutcome]
    phases: list[tuple[str, str, float]] = field(default_factory=list)  # (phase, axes, clock s)
    state: Phase = Phase.CONNECT
    abort_reason: str | None = None
    restored: bool | None = None
    restore: Any = None  # assistant.params.RestoreReport of an abort's restore
    restore_command: str = ""
    elapsed_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def on_vehicle(self) -> dict[str, str]:
        return {a: o.on_vehicle for a, o in self.axes.items()}

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "abort_reason": self.abort_reason,
            "restored": self.restored,
            "restore": self.restore.to_dict() if self.restore is not None else None,
            "restore_command": self.restore_command or None,
            "on_vehicle": self.on_vehicle(),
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
        ``confirm(text) -> bool`` asked before pushing (may raise
        :class:`PromptUnavailable`); ``None`` pushes without asking.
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
        self._phase_t0 = 0.0
        self._phase = Phase.CONNECT
        self._entered = False
        vehicle.on_tick = self.tick

    # --- the abort check: run on every tick ------------------------------------------------
    def tick(self) -> None:
        """Budget, the phase's own timeout, the vehicle (link, envelope): raises to abort."""
        now = self.clock.now()
        self.result.elapsed_s = now - self._t0
        if now - self._t0 > self.config.timeout_s:
            raise SessionTimeout(f"session exceeded its budget of {self.config.timeout_s:g} s in phase "
                                 f"{self._phase.value}")
        limit = self.config.phase_timeouts.get(self._phase.value)
        if limit is not None and now - self._phase_t0 > limit:
            raise PhaseTimeout(f"phase {self._phase.value} exceeded its timeout of {limit:g} s")
        if self._phase is not Phase.CONNECT:
            self.vehicle.check()

    def _enter(self, phase: Phase, axes: Iterable[str]) -> None:
        """Every phase starts here: the transition table, then the abort check, then progress."""
        if self._entered and phase not in TRANSITIONS[self._phase]:
            raise RuntimeError(f"session bug: no transition {self._phase.value} -> {phase.value}")
        self._entered = True
        self._phase, self._phase_t0 = phase, self.clock.now()
        self.result.state = phase
        self.tick()
        text = ",".join(axes)
        self.result.phases.append((phase.value, text, self._phase_t0 - self._t0))
        note = getattr(self.vehicle, "on_session_phase", None)  # optional: a vehicle that times its phases
        if note is not None:
            note(phase.value)
        self.on_phase(phase, text)

    def _abort(self, exc: BaseException) -> TuneAborted:
        """The one place an abort is handled: restore in a safe order, read back, say what the vehicle holds."""
        reason = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else (str(exc) or type(exc).__name__)
        restored = True  # also when nothing was pushed: nothing was changed
        command = getattr(self.vehicle, "restore_command", "")
        if self._backed_up and self._pushed:
            try:
                self.result.restore = self.vehicle.restore(self._prefix_check)
            except RestoreError as restore_exc:
                restored = False
                self.result.restore = restore_exc.report
                reason += f"; restoring failed: {restore_exc}"
            except (OSError, ValueError, RuntimeError, TimeoutError) as restore_exc:
                restored = False
                reason += f"; restoring failed: {restore_exc}"
            except KeyboardInterrupt:
                restored = False
                reason += "; restoring interrupted (Ctrl-C)"
        self.result.state = Phase.ABORTED
        self.result.abort_reason = reason
        self.result.restored = restored
        self.result.restore_command = "" if restored else command
        self.result.elapsed_s = self.clock.now() - self._t0
        self._note_on_vehicle()
        return TuneAborted(reason, restored=restored, result=self.result, restore_command=command)

    def _note_on_vehicle(self) -> None:
        """Per axis, what the vehicle holds by its last confirmed values: original, designed, mix or unknown."""
        for axis, o in self.result.axes.items():
            if not self._pushed:
                o.on_vehicle = "original"
                continue
            try:
                held = self.vehicle.known_gains(axis)
            except (OSError, ValueError, RuntimeError) as exc:
                held, o.gate = None, o.gate + [f"state unknown: {exc}"]
            # a parameter shared with a kept axis holds that axis's value (see the revert in _tune_group)
            shared = self._shared_with_kept(axis)
            if held is not None and shared:
                held = {k: v for k, v in held.items() if k not in shared}
            if held is None:
                o.on_vehicle = "unknown"
            elif _same_gains(held, {k: v for k, v in o.original.items() if k not in shared}):
                o.on_vehicle = "original"
            elif o.gains is not None and _same_gains(held, o.gains):
                o.on_vehicle = "designed"
            else:
                o.on_vehicle = "mix"

    # --- running ------------------------------------------------------------------------
    def run(self) -> SessionResult:
        """Run the whole session.

        Raises
        ------
        TuneAborted
            Envelope exceeded, link lost, Ctrl-C, timeout, a failed push or verify; the
            original gains were restored (read back) when ``restored`` is True.
        """
        self._t0 = self.clock.now()
        try:
            if self.pipeline.start is not None:
                self.pipeline.start()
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
            raise self._abort(exc) from exc
        finally:
            if self.pipeline.close is not None:
                self.pipeline.close()
        self.result.elapsed_s = self.clock.now() - self._t0
        self._note_on_vehicle()
        return self.result

    def _active(self, group: list[str]) -> list[str]:
        return [a for a in group if self.result.axes[a].active]

    @staticmethod
    def _gap(record: Any) -> float:
        """Longest telemetry gap of a test record (``AxisRecord.max_gap``), vehicle s."""
        return float(record.max_gap)

    def _tune_group(self, group: list[str]) -> None:
        out = self.result.axes
        self._enter(Phase.TEST, group)
        records = self.vehicle.test(group, self.config.plan)
        for axis in group:
            out[axis].records["before"] = records[axis]
            out[axis].before = self.pipeline.measure(axis, records[axis])

        self._enter(Phase.IDENTIFY, group)
        for axis in self._active(group):
            gap = self._gap(records[axis])
            if gap > self.config.max_gap_s:
                out[axis].skip(f"telemetry lost for {gap:.2f} s during the test (overloaded link or host?)")
                continue
            try:
                out[axis].identified = self.pipeline.identify(axis, records[axis])
                out[axis].plant = self.pipeline.model(axis, out[axis].identified)
            except _AXIS_ERRORS as exc:
                out[axis].skip(f"not identified: {exc}")
            self.tick()

        self._enter(Phase.DESIGN, self._active(group))
        designing = self._active(group)
        bounds = {a: self._constraints_for(out[a].plant, a) for a in designing}
        for axis in designing:
            out[axis].constraints = bounds[axis]
            out[axis].gate_constraints = self.config.axis_gate_constraints.get(axis, self.config.gate_constraints)
        many = (self.pipeline.design_many({a: (out[a].plant, bounds[a], out[a].identified) for a in designing})
                if self.pipeline.design_many is not None else None)
        for axis in designing:
            o = out[axis]
            try:
                if many is None:
                    o.design = self.pipeline.design(axis, o.plant, bounds[axis], o.identified)
                elif isinstance(many[axis], BaseException):
                    raise many[axis]
                else:
                    o.design = many[axis]
                o.gains = self.vehicle.profile.gains_from_design(axis, o.design)
            except _AXIS_ERRORS as exc:
                o.skip(f"no design: {exc}")
            self.tick()

        self._enter(Phase.GATE, self._active(group))
        for axis in self._active(group):
            self._gate_axis(axis, records[axis])
            self.tick()

        ready = self._active(group)
        if not ready:
            return
        if self.config.dry_run:
            for axis in ready:
                out[axis].decision = Decision("dry-run", "designed and gated; nothing pushed (--dry-run)", metric="")
            return
        forward = self._plan(ready, "original", "designed")
        if self.confirm is not None:
            try:
                yes = self.confirm(self.prompt_text(ready, forward))
            except PromptUnavailable as exc:
                for axis in ready:
                    out[axis].decision = Decision("not-asked", f"nothing pushed: {exc}", metric="")
                return
            if not yes:
                for axis in ready:
                    out[axis].decision = Decision("declined", "the user declined the push", metric="")
                return

        self._enter(Phase.PUSH, ready)
        self._pushed = True  # from here on an abort restores
        for axis in ready:
            out[axis].writes.append(("tuned", forward))
        self.vehicle.push(forward, label="tuned")

        self._enter(Phase.VERIFY, ready)
        stored = self.vehicle.read_gains(ready)
        for axis in ready:
            for key, want in (out[axis].gains or {}).items():
                got = stored[axis].get(key)
                if got is None or not math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-9):
                    raise RuntimeError(f"verify failed: {axis} {key} reads back {got}, pushed {want}")

        self._enter(Phase.RETEST, ready)
        after = self.vehicle.test(ready, self.config.plan)

        self._enter(Phase.EVALUATE, ready)
        for axis in ready:
            o = out[axis]
            o.records["after"] = after[axis]
            o.after = self.pipeline.measure(axis, after[axis])
            if o.gains is None:  # only designed axes are pushed
                raise RuntimeError(f"{axis}: re-tested without designed gains")
            try:  # the prediction for the test as it really ran (latency can stretch its phases)
                first, o.prediction = o.prediction, self.pipeline.predict(axis, o.plant, o.gains, after[axis])
                if first is not None and o.prediction.measured.TV_hold is None:  # hold noise: from the test before
                    o.prediction = replace(o.prediction, measured=replace(o.prediction.measured,
                                                                          TV_hold=first.measured.TV_hold))
            except _AXIS_ERRORS as exc:
                o.gate.append(f"no prediction for the re-test: {exc}")
            self.tick()

        self._enter(Phase.DECIDE, ready)
        revert = []
        for axis in ready:
            o = out[axis]
            gap = self._gap(after[axis])
            if gap > self.config.max_gap_s:
                o.decision = Decision("reverted", f"re-test lost telemetry for {gap:.2f} s: not measurable",
                                      metric=self.config.keep.metric)
            else:
                if o.before is None or o.after is None:  # both tests were measured above
                    raise RuntimeError(f"{axis}: no measurement to decide on")
                cap = o.constraints.noise_max_V if o.constraints is not None else None
                step_noise = (o.margins.noise_gain * math.radians(o.margins.quantization_deg)
                              if o.margins is not None else math.nan)
                # a cascade firmware's loop has no sensor-step noise figure (NaN): no cap to judge by
                noise = (step_noise, cap) if cap is not None and math.isfinite(step_noise) else None
                o.decision = decide(o.before, o.after, o.predicted, self.config.keep, noise=noise)
            if not o.decision.kept:
                revert.append(axis)
        if revert:
            # a parameter shared with a kept axis (ArduCopter's one ATC_INPUT_TC) keeps the kept axis's value
            back = self._plan(revert, "designed", "original", best_effort=True,
                              exclude={a: self._shared_with_kept(a) for a in revert})
            for axis in revert:
                out[axis].writes.append(("original", back))
            self.vehicle.push(back, label="original")

    # --- gate, safe order, prompt ----------------------------------------------------------
    def _constraints_for(self, plant: Any, axis: str | None = None) -> Constraints:
        c = self.config.axis_constraints.get(axis, self.config.constraints) if axis else self.config.constraints
        if self.config.dm_min_fraction is not None and plant is not None:
            c = replace(c, dm_min_s=max(c.dm_min_s, self.config.dm_min_fraction * float(plant.L)))
        return c

    def _assess(self, axis: str, gains: Mapping[str, float]) -> Any:
        try:
            return self.pipeline.assess(axis, self.result.axes[axis].plant, gains)
        except _AXIS_ERRORS:
            return None  # e.g. a controller the firmware cannot run (improper F): not safe

    def _gate_axis(self, axis: str, record: Any) -> None:
        o = self.result.axes[axis]
        if o.gains is None or o.constraints is None:  # only designed axes reach the gate
            raise RuntimeError(f"{axis}: gated before a design")
        o.margins = self._assess(axis, o.gains)
        o.original_margins = self._assess(axis, o.original)
        o.gate = gate(o.gains, o.margins, o.gate_constraints or o.constraints, axis, self.vehicle.profile)
        if o.gate and not self.config.force:
            o.skip("gate refused: " + "; ".join(o.gate))
            return
        try:
            plan_writes({axis: o.original}, {axis: o.gains}, self._prefix_check)
        except NoSafeOrderError as exc:
            o.skip(f"no safe write order: {exc}")
            return
        try:
            o.prediction = self.pipeline.predict(axis, o.plant, o.gains, record)
        except _AXIS_ERRORS as exc:
            o.gate.append(f"no prediction: {exc}")
            return
        # The keep decision would revert a design that does not even predict an improvement: skip the push.
        metric = self.config.keep.metric
        if self.config.keep.prefer != "tracking" and getattr(o.before, metric, None) is not None:
            b, p = getattr(o.before, metric), getattr(o.predicted, metric, None)
            if p is not None and math.isfinite(p) and b > 0 and p >= b and not self.config.force:
                why = f"the design predicts no improvement of {metric} ({b:.4g} measured, {p:.4g} predicted)"
                om, ms_max = o.original_margins, o.constraints.ms_max if o.constraints is not None else None
                if om is not None and om.stable and ms_max is not None and om.ms > ms_max:
                    # The current gains buy their rejection with robustness: say so, and how to match it.
                    why += "; " + ms_advice(om.ms, ms_max)
                o.skip(why)

    def _prefix_check(self, axis: str, gains: Mapping[str, float]) -> PrefixCheck:
        """Is the gain set ``gains`` of ``axis`` safe to leave on the vehicle for a moment?

        Stable with margins on the identified model (the gate's margin code) above the
        floor of :func:`relaxed` (half the gate's PM and DM, the root of its GM, or the
        ends' own when worse); within the vehicle's bounds.
        """
        o = self.result.axes.get(axis)
        if o is None or o.plant is None:
            return PrefixCheck(True, {"unchecked": "no identified model for this axis"})
        problems = self.vehicle.profile.check_gains(axis, gains)
        m = self._assess(axis, gains)
        floor = relaxed(o.gate_constraints or o.constraints or self._constraints_for(o.plant, axis), o.original_margins,
                        o.margins)
        if m is None:
            problems.append("margins not computable (the controller cannot run these gains)")
        else:
            problems += floor.margin_failures(m)
        detail: dict[str, Any] = {"problems": problems}
        if m is not None:
            detail.update(_margins_dict(m) or {})
            if m.stable:
                ratios = [m.pm_deg / max(floor.pm_min_deg, 1e-9)]
                if floor.dm_min_s > 0:
                    ratios.append(m.dm_s / floor.dm_min_s)
                detail["score"] = float(min(ratios))
        return PrefixCheck(not problems, detail)

    def _shared_with_kept(self, axis: str) -> set[str]:
        """The gains of ``axis`` that set a parameter a kept *other* axis also sets (one firmware parameter)."""
        profile, axes = self.vehicle.profile, self.result.axes
        mine_decision = axes[axis].decision
        if mine_decision is not None and mine_decision.kept:
            return set()
        kept = {n for a, o in axes.items() if a != axis and o.decision is not None and o.decision.kept
                for n in profile.gains_to_params(a, o.gains or {})}
        mine = {**axes[axis].original, **(axes[axis].gains or {})}
        return {k for k, v in mine.items() if kept & set(profile.gains_to_params(axis, {k: v}))}

    def _plan(self, axes: list[str], start: str, goal: str, *, best_effort: bool = False,
              exclude: Mapping[str, set[str]] | None = None) -> WritePlan:
        out = self.result.axes
        skip = exclude or {}

        def gains(axis: str, which: str) -> dict[str, float]:
            chosen = out[axis].original if which == "original" else (out[axis].gains or {})
            return {k: v for k, v in chosen.items() if k not in skip.get(axis, ())}

        return plan_writes({a: gains(a, start) for a in axes}, {a: gains(a, goal) for a in axes},
                           self._prefix_check, best_effort=best_effort)

    def prompt_text(self, axes: list[str], plan: WritePlan) -> str:
        """What the user is asked: per axis old -> new gains, the predicted change, the margins, the write order."""
        lines = []
        for axis in axes:
            o = self.result.axes[axis]
            changes = ", ".join(f"{k} {o.original.get(k, math.nan):.4g} -> {v:.4g}" for k, v in (o.gains or {}).items()
                                if o.original.get(k) is None or not math.isclose(o.original[k], v, rel_tol=1e-6))
            pred = o.predicted
            metric = self.config.keep.metric
            b = getattr(o.before, metric, None) if o.before is not None else None
            p = getattr(pred, metric, None) if pred is not None else None
            change = (f"predicted {metric} {b:.4g} -> {p:.4g} ({(b - p) / b:.0%} better)"
                      if b and p is not None else f"no prediction of {metric}")
            m = o.margins
            margins = (f"margins PM {m.pm_deg:.1f} deg, DM {m.dm_s:.3f} s, GM x{m.gm_upper:.2f}" if m is not None
                       else "margins unknown")
            steps = [s for s in plan.steps if s.axis == axis]
            lines.append(f"  {axis}: {changes}\n    {change}; {margins}; {len(steps)} writes in a checked order"
                         + (f" via {sum(v['axis'] == axis for v in plan.via)} intermediate set(s)" if plan.via else ""))
        return "push these gains?\n" + "\n".join(lines)


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def _same_gains(a: Mapping[str, float], b: Mapping[str, float]) -> bool:
    """``a`` holds every gain of ``b`` at the same float32 value (what the vehicle stores)."""
    return set(a) >= set(b) and all(_f32(a[k]) == _f32(v) for k, v in b.items())
