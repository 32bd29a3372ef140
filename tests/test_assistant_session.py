"""The tune session's state machine with a fake clock and a fake vehicle at the session's interface.

The fake vehicle is a parameter table plus canned test results: it stands in
for :class:`assistant.vehicles.hover.vehicle.MavlinkVehicle` only (MAVLink itself is tested
against the real SITL process in test_assistant_mavlink.py / test_e2e_*.py). The fake
pipeline returns the packages' own types (IdentifiedAxis, PID2DOF, Margins).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import pytest

from assistant.evaluation import KeepCriteria, Measured
from assistant.params import plan_writes
from assistant.vehicles.hover import HoverProfile
from contract import HOVER_GAINS
from assistant.session import (
    TRANSITIONS,
    Phase,
    Pipeline,
    Prediction,
    PromptUnavailable,
    SessionConfig,
    TuneAborted,
    TuneSession,
    gate,
)
from assistant.link import LinkLostError
from identification import IdentifiedAxis, NotIdentifiableError, PlantModel
from tuning.margins import Margins
from tuning.search import Constraints

AXES = ("roll", "pitch", "yaw")
# SITL defaults (sitl/param_table.py) as the "original" gains; the tuned set is the paper's Table 3, T = 0.26.
ORIGINAL = {"Kp": 30.0, "Ti": 4.0, "Td": 0.8, "beta": 1.0, "gamma": 0.0, "N": 0.05, "alpha": 0.0, "tau": 0.0}
TUNED = {"Kp": 117.8, "Ti": 1.77, "Td": 0.55, "beta": 0.15, "gamma": 0.0, "N": 0.1, "alpha": 0.12, "tau": 0.01}


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def now(self) -> float:
        return self.t


@dataclass
class FakeRecord:
    axis: str
    gains: dict
    iae_d: float
    max_gap: float = 0.01


def _measured(iae_d: float, iae: float = 0.5, tv_hold: float = 10.0) -> Measured:
    return Measured(IAE=iae, ITAE=0.5, RMSE=0.2, TV=10.0, IAE_d=iae_d, overshoot_pct=0.0, settling_s=3.0,
                    TV_hold=tv_hold)


def _margins(stable=True, pm=60.0, dm=0.2, gm_upper=3.0, gm_lower=0.1) -> Margins:
    return Margins(stable=stable, rhp_closed_loop_poles=0 if stable else 2, gm_lower=gm_lower, gm_upper=gm_upper,
                   gm_paper=0.08, pm_deg=pm, wc=5.0, dm_s=dm, ms=1.3, noise_gain=100.0, hf_gain=100.0,
                   effort_noise_V=0.1, quantization_deg=0.04)


class FakePid:
    """The design's gains as given (the real PID2DOF refuses non-finite ones, the gate must too)."""

    def __init__(self, gains):
        self.gains = dict(gains)

    def to_dict(self):
        return dict(self.gains)


@dataclass
class FakeDesign:
    pid: FakePid
    T: float = 0.26

    def to_dict(self):
        return {**self.pid.to_dict(), "T": self.T, "IAE_d": 0.035}


class FakeVehicle:
    """Parameter table + a response law: IAE_d = Ti/Kp of the gains in force (eq. (25)).

    Every gain set the vehicle holds after each single write is kept in ``held`` (per axis).
    """

    profile = HoverProfile()
    restore_command = "mavtune params restore --file backup.json --connect udpout:127.0.0.1:1"

    def __init__(self, clock: FakeClock, *, test_duration: float = 8.0, fail_on=None, store_scale: float = 1.0):
        self.clock = clock
        self.gains = {a: dict(ORIGINAL) for a in AXES}
        self.test_duration = test_duration
        self.fail_on = fail_on or {}  # (method, call number) -> exception
        self.calls: list[str] = []
        self.store_scale = store_scale
        self.restored = 0
        self.response_factor = 1.0
        self.labels: list[str] = []
        self.held: list[tuple[str, dict]] = []
        self.on_tick = None
        self.ticks = 0

    def _maybe_fail(self, name: str) -> None:
        self.calls.append(name)
        exc = self.fail_on.get((name, self.calls.count(name)))
        if exc is not None:
            raise exc

    def connect(self) -> None:
        self._maybe_fail("connect")

    def backup(self, axes):
        self._maybe_fail("backup")
        return {a: dict(self.gains[a]) for a in axes}

    def push(self, plan, label="tuned"):
        self._maybe_fail("push")
        self.labels.append(label)
        for step in plan.steps:
            self.gains[step.axis][step.key] = step.value * (self.store_scale if step.key == "Kp" else 1.0)
            self.held.append((step.axis, dict(self.gains[step.axis])))

    def read_gains(self, axes):
        self._maybe_fail("read_gains")
        return {a: dict(self.gains[a]) for a in axes}

    def known_gains(self, axis):
        return dict(self.gains[axis])

    def test(self, axes, plan):
        self._maybe_fail("test")
        for _ in range(4):  # the vehicle's waits tick the session's abort check
            self.clock.t += self.test_duration / 4
            self.ticks += 1
            self.on_tick()
        return {a: FakeRecord(a, dict(self.gains[a]), self.gains[a]["Ti"] / self.gains[a]["Kp"] * self.response_factor)
                for a in axes}

    def restore(self, safe):
        self._maybe_fail("restore")
        self.restored += 1
        back = plan_writes({a: self.gains[a] for a in AXES}, {a: dict(ORIGINAL) for a in AXES}, safe, best_effort=True)
        for step in back.steps:
            self.gains[step.axis][step.key] = step.value
            self.held.append((step.axis, dict(self.gains[step.axis])))
        return None

    def check(self):
        self._maybe_fail("check")


def _pipeline(pid=TUNED, stable=True, pm=60.0, dm=0.2, predicted_iae_d=None, margins=None):
    pred = TUNED["Ti"] / TUNED["Kp"] if predicted_iae_d is None else predicted_iae_d

    def ident(axis, rec):
        return IdentifiedAxis(model=PlantModel.double_integrator(0.1, 0.12), b0_ci=(0.09, 0.11), L_ci=(0.11, 0.13),
                              fit_r2=0.99, axis=axis)

    return Pipeline(
        identify=ident,
        model=lambda axis, ident: ident.model,
        design=lambda axis, model, constraints, identified: FakeDesign(FakePid(pid)),
        assess=margins or (lambda axis, model, g: _margins(stable=stable, pm=pm, dm=dm)),
        predict=lambda axis, model, g, rec: Prediction(_measured(pred)),
        measure=lambda axis, rec: _measured(rec.iae_d),
    )


def _session(vehicle, clock, pipeline=None, **config):
    cfg = SessionConfig(**{"axes": AXES, **config})
    return TuneSession(vehicle, pipeline or _pipeline(), cfg, clock=clock)


def test_happy_path_keeps_tuned_gains_on_every_axis():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    result = _session(vehicle, clock).run()
    assert result.state is Phase.DONE
    for axis in AXES:
        o = result.axes[axis]
        assert o.decision.decision == "kept", o.decision
        assert vehicle.gains[axis] == TUNED
        # IAE_d = Ti/Kp: 4/30 before, 1.77/117.8 after (eq. (25)); exact in this fake
        assert o.before.IAE_d == pytest.approx(4.0 / 30.0, rel=1e-12)
        assert o.after.IAE_d == pytest.approx(1.77 / 117.8, rel=1e-12)
    phases = [p for p, _, _ in result.phases]
    assert phases == ["connect", "backup", "test", "identify", "design", "gate", "push", "verify", "re-test",
                      "evaluate", "decide", "done"]
    assert vehicle.calls.count("test") == 2  # concurrent: one test before, one after for the three axes


def test_sequential_runs_one_group_per_axis():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    result = _session(vehicle, clock, concurrent=False).run()
    assert vehicle.calls.count("test") == 6
    assert [a for p, a, _ in result.phases if p == "test"] == ["roll", "pitch", "yaw"]


def test_worse_after_test_reverts_to_original():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    # The re-test measures IAE_d 20x the prediction: worse than before (4/30) -> revert.
    vehicle.response_factor = 1.0
    pipe = _pipeline()

    def measure(axis, rec):
        return _measured(rec.iae_d * (20.0 if rec.gains["Kp"] == TUNED["Kp"] else 1.0))

    pipe.measure = measure
    result = _session(vehicle, clock, pipe).run()
    assert vehicle.labels == ["tuned", "original"]  # the named gain sets, one push each
    for axis in AXES:
        assert result.axes[axis].decision.decision == "reverted"
        assert "did not improve" in result.axes[axis].decision.reason
        assert vehicle.gains[axis] == ORIGINAL


def test_far_from_prediction_reverts():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    # better than before but the prediction said half of it: 100 % off > 25 %
    pipe = _pipeline(predicted_iae_d=0.5 * TUNED["Ti"] / TUNED["Kp"])
    result = _session(vehicle, clock, pipe).run()
    for axis in AXES:
        d = result.axes[axis].decision
        assert d.decision == "reverted" and "off the prediction" in d.reason
        assert vehicle.gains[axis] == ORIGINAL


@pytest.mark.parametrize("bad", [
    {**TUNED, "Kp": math.nan},
    {**TUNED, "Ti": math.inf},
    {**TUNED, "Kp": 5000.0},  # above the vehicle's bound 2000
    {**TUNED, "N": 0.0},  # below the vehicle's bound 0.001
])
def test_gate_refuses_non_finite_or_out_of_bounds_gains(bad):
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    result = _session(vehicle, clock, _pipeline(pid=bad)).run()
    assert "push" not in vehicle.calls
    for axis in AXES:
        d = result.axes[axis].decision
        assert d.decision == "skipped" and "gate refused" in d.reason
        assert vehicle.gains[axis] == ORIGINAL


def test_gate_refuses_unstable_and_low_margin_designs_unless_forced():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    result = _session(vehicle, clock, _pipeline(stable=False)).run()
    assert "push" not in vehicle.calls
    assert all("unstable" in result.axes[a].decision.reason for a in AXES)

    result = _session(vehicle, clock, _pipeline(pm=20.0)).run()
    assert "push" not in vehicle.calls
    assert all("PM (20" in result.axes[a].decision.reason for a in AXES)

    result = _session(vehicle, clock, _pipeline(pm=20.0), force=True).run()
    assert "push" in vehicle.calls
    assert all(result.axes[a].decision.decision == "kept" for a in AXES)


@pytest.mark.parametrize("gains, margins, expect", [
    (TUNED, _margins(pm=60.0, dm=0.2), []),
    (TUNED, _margins(pm=29.9, dm=0.2), ["PM"]),
    (TUNED, _margins(pm=60.0, dm=0.01), ["DM"]),
    (TUNED, _margins(pm=60.0, dm=0.2, gm_upper=1.5), ["GM_upper"]),
    (TUNED, _margins(stable=False), ["unstable"]),
    (TUNED, None, ["could not be computed"]),
    ({**TUNED, "Td": -1.0}, _margins(), ["outside the vehicle bounds"]),
])
def test_gate_function(gains, margins, expect):
    # the gate's rule set is the design's: tuning.search.Constraints (PM 30, DM 0.02 here, GM 2 both ways)
    problems = gate(gains, margins, Constraints(pm_min_deg=30.0, dm_min_s=0.02), "roll", HoverProfile())
    assert len(problems) == len(expect), problems
    for problem, word in zip(problems, expect):
        assert word in problem


def test_identification_failure_skips_the_axis_only():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    pipe = _pipeline()
    good = pipe.identify

    def identify(axis, rec):
        if axis == "pitch":
            raise NotIdentifiableError("no excitation")
        return good(axis, rec)

    pipe.identify = identify
    result = _session(vehicle, clock, pipe).run()
    assert result.axes["pitch"].decision.decision == "skipped"
    assert vehicle.gains["pitch"] == ORIGINAL
    assert result.axes["roll"].decision.decision == "kept"


def test_dry_run_pushes_nothing():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    result = _session(vehicle, clock, dry_run=True).run()
    assert "push" not in vehicle.calls
    assert all(result.axes[a].decision.decision == "dry-run" for a in AXES)
    assert all(vehicle.gains[a] == ORIGINAL for a in AXES)


def test_declined_confirmation_pushes_nothing():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    asked = []
    session = TuneSession(vehicle, _pipeline(), SessionConfig(), clock=clock,
                          confirm=lambda text: asked.append(text) or False)
    result = session.run()
    # old -> new, the predicted change and the margins are in the question
    assert len(asked) == 1 and "Kp 30 -> 117.8" in asked[0], asked
    assert "predicted IAE_d" in asked[0] and "PM 60.0 deg" in asked[0] and "DM 0.200 s" in asked[0]
    assert "push" not in vehicle.calls
    assert all(result.axes[a].decision.decision == "declined" for a in AXES)


def test_timeout_aborts_and_restores():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, test_duration=70.0)  # two tests of 70 s exceed the 120 s budget
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock, timeout_s=120.0).run()
    assert info.value.restored
    assert "budget" in info.value.reason
    assert vehicle.restored == 1
    assert all(vehicle.gains[a] == ORIGINAL for a in AXES)
    assert info.value.result.state is Phase.ABORTED


@pytest.mark.parametrize("exc, words", [
    (KeyboardInterrupt(), "interrupted"),
    (LinkLostError("udpout:127.0.0.1:1: no heartbeat from the vehicle for 3.1 s"), "no heartbeat"),
    (RuntimeError("roll at 25.0 deg left the envelope of ±20.0 deg"), "envelope"),
])
def test_abort_during_retest_restores_original_gains(exc, words):
    clock = FakeClock()
    vehicle = FakeVehicle(clock, fail_on={("test", 2): exc})
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock).run()
    assert words in info.value.reason
    assert info.value.restored and vehicle.restored == 1
    assert all(vehicle.gains[a] == ORIGINAL for a in AXES)


def test_abort_before_any_push_does_not_touch_parameters():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, fail_on={("test", 1): KeyboardInterrupt()})
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock).run()
    assert info.value.restored
    assert vehicle.restored == 0 and "push" not in vehicle.calls


def test_verify_mismatch_aborts_and_restores():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, store_scale=0.5)  # the vehicle stores half the Kp asked for
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock).run()
    assert "verify failed" in info.value.reason and "Kp" in info.value.reason
    assert vehicle.restored == 1


def test_failed_restore_is_reported_not_hidden():
    clock = FakeClock()
    lost = LinkLostError("link lost")
    vehicle = FakeVehicle(clock, fail_on={("test", 2): lost, ("restore", 1): lost})
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock).run()
    assert not info.value.restored
    assert "NOT RESTORED" in str(info.value)


def test_keep_criteria_threshold_is_configurable():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    pipe = _pipeline(predicted_iae_d=0.8 * TUNED["Ti"] / TUNED["Kp"])  # measured is 25 % above prediction
    result = _session(vehicle, clock, pipe, keep=KeepCriteria(max_prediction_error=0.3)).run()
    assert all(result.axes[a].decision.decision == "kept" for a in AXES)


def test_config_rejects_bad_axes():
    with pytest.raises(ValueError, match="axes"):
        SessionConfig(axes=("roll", "sideways"))
    with pytest.raises(ValueError, match="axes"):
        SessionConfig(axes=())


def test_gain_fields_cover_pid2dof():
    assert {g.field for g in HOVER_GAINS} == set(TUNED)


def test_telemetry_gap_in_the_first_test_skips_identification():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    real_test = vehicle.test

    def gappy(axes, plan):
        recs = real_test(axes, plan)
        for r in recs.values():
            r.max_gap = 0.5  # 50 samples lost at 100 Hz
        return recs

    vehicle.test = gappy
    result = _session(vehicle, clock).run()
    assert "push" not in vehicle.calls
    assert all("telemetry lost" in result.axes[a].decision.reason for a in AXES)


def test_telemetry_gap_in_the_retest_reverts():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    real_test = vehicle.test
    count = []

    def gappy_second(axes, plan):
        recs = real_test(axes, plan)
        count.append(1)
        for r in recs.values():
            r.max_gap = 0.5 if len(count) == 2 else 0.01
        return recs

    vehicle.test = gappy_second
    result = _session(vehicle, clock).run()
    for axis in AXES:
        assert result.axes[axis].decision.decision == "reverted"
        assert "lost telemetry" in result.axes[axis].decision.reason
        assert vehicle.gains[axis] == ORIGINAL


# --- the state machine: transitions, ticks, per-phase timeouts --------------------------------

def _moves(result):
    phases = [Phase(p) for p, _, _ in result.phases]
    return list(zip(phases, phases[1:]))


@pytest.mark.parametrize("config", [{}, {"concurrent": False}, {"dry_run": True}])
def test_every_move_is_in_the_transition_table(config):
    clock = FakeClock()
    result = _session(FakeVehicle(clock), clock, **config).run()
    for a, b in _moves(result):
        assert b in TRANSITIONS[a], (a, b)
    assert result.phases[-1][0] == "done"


def test_the_abort_check_runs_inside_the_vehicle_waits():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, test_duration=8.0)
    # 8 s per test, budget 12 s: the second test passes the budget between two of its ticks
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock, timeout_s=12.0).run()
    assert "budget of 12 s in phase re-test" in info.value.reason
    assert vehicle.ticks == 4 + 3  # stopped at the tick that saw the budget gone (3rd tick: 8 + 6 > 12)
    assert info.value.restored and all(vehicle.gains[a] == ORIGINAL for a in AXES)


def test_a_phase_past_its_own_timeout_aborts():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, test_duration=8.0)
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock, phase_timeouts={"test": 5.0}).run()
    assert "phase test exceeded its timeout of 5 s" in info.value.reason
    assert "push" not in vehicle.calls


def test_config_rejects_unknown_phase_timeouts():
    with pytest.raises(ValueError, match="phase_timeouts"):
        SessionConfig(phase_timeouts={"tset": 5.0})


# --- safe write order ----------------------------------------------------------------------

def _law(axis, model, g):
    """A loop that goes unstable when Kp is high while N is still the original's (a noisy derivative)."""
    unstable = g["Kp"] > 60.0 and g["N"] < 0.08
    return _margins(stable=not unstable)


def test_every_prefix_of_every_push_is_checked_and_safe():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    pipe = _pipeline(margins=_law)
    pipe.measure = lambda axis, rec: _measured(rec.iae_d * (20.0 if rec.gains["Kp"] == TUNED["Kp"] else 1.0))
    result = _session(vehicle, clock, pipe).run()  # worse after: pushed, then reverted
    assert vehicle.labels == ["tuned", "original"]
    # the profile's order (Kp first) would have flown Kp 117.8 with N 0.05: unstable by the law
    assert not _law("roll", None, {**ORIGINAL, "Kp": TUNED["Kp"]}).stable
    assert len(vehicle.held) == 2 * 3 * 7  # 7 gains differ per axis, written forward and back
    for axis, gains in vehicle.held:
        assert _law(axis, None, gains).stable, (axis, gains)
    for axis in AXES:
        labels = [label for label, _ in result.axes[axis].writes]
        assert labels == ["tuned", "original"]
        for _, plan in result.axes[axis].writes:
            assert all(step.check is not None and step.check.ok for step in plan.steps if step.axis == axis)
    doc = result.to_dict()["axes"]["roll"]["writes"][0]
    assert [s["key"] for s in doc["steps"] if s["axis"] == "roll"].index("N") < \
        [s["key"] for s in doc["steps"] if s["axis"] == "roll"].index("Kp")


def test_no_safe_order_refuses_the_push():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)

    def only_the_ends(axis, model, g):  # any mix of old and new is unstable, even halfway
        ends = all(g[k] == ORIGINAL[k] for k in g) or all(g[k] == TUNED[k] for k in g)
        return _margins(stable=ends)

    result = _session(vehicle, clock, _pipeline(margins=only_the_ends)).run()
    assert "push" not in vehicle.calls
    for axis in AXES:
        assert result.axes[axis].decision.decision == "skipped"
        assert "no safe write order" in result.axes[axis].decision.reason


def test_without_a_terminal_the_summary_says_so():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)

    def no_tty(text):
        raise PromptUnavailable("stdin is not a terminal")

    result = TuneSession(vehicle, _pipeline(), SessionConfig(), clock=clock, confirm=no_tty).run()
    assert "push" not in vehicle.calls
    for axis in AXES:
        d = result.axes[axis].decision
        assert d.decision == "not-asked" and "not a terminal" in d.reason and "declined" not in d.reason


# --- interrupts at any moment ---------------------------------------------------------------

@pytest.mark.parametrize("where, pushed", [
    (("connect", 1), False), (("backup", 1), False), (("test", 1), False),
    (("push", 1), True),  # a push interrupted may have landed in part: restored
    (("read_gains", 1), True), (("test", 2), True), (("check", 23), True),  # the 23rd abort check: inside the re-test
])
def test_ctrl_c_in_each_phase_leaves_a_summary_of_what_the_vehicle_holds(where, pushed):
    clock = FakeClock()
    vehicle = FakeVehicle(clock, fail_on={where: KeyboardInterrupt()})
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock).run()
    result = info.value.result
    assert "interrupted" in info.value.reason and info.value.restored
    assert vehicle.restored == (1 if pushed else 0)
    assert result.on_vehicle() == {a: "original" for a in AXES}
    assert all(vehicle.gains[a] == ORIGINAL for a in AXES)
    assert result.to_dict()["on_vehicle"] == {a: "original" for a in AXES}


def test_ctrl_c_during_the_restore_says_the_new_gains_are_on():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, fail_on={("test", 2): KeyboardInterrupt(), ("restore", 1): KeyboardInterrupt()})
    with pytest.raises(TuneAborted) as info:
        _session(vehicle, clock).run()
    assert not info.value.restored and "restoring interrupted" in info.value.reason
    assert info.value.result.on_vehicle() == {a: "designed" for a in AXES}
    assert FakeVehicle.restore_command in str(info.value)


def test_done_reports_the_gains_on_the_vehicle():
    clock = FakeClock()
    result = _session(FakeVehicle(clock), clock).run()
    assert result.on_vehicle() == {a: "designed" for a in AXES}


# --- the keep decision weighs the whole loop -----------------------------------------------

@pytest.mark.parametrize("prefer, after_iae, expect", [
    ("balanced", 0.5 * 1.20, "kept"),  # set-point IAE 20 % worse: within the 25 % tolerance
    ("balanced", 0.5 * 1.60, "reverted"),  # 60 % worse: reverted although IAE_d improved
    ("disturbance", 0.5 * 1.60, "kept"),  # traded on request
])
def test_keep_needs_tracking_not_worse_unless_traded(prefer, after_iae, expect):
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    pipe = _pipeline()
    pipe.measure = lambda axis, rec: _measured(rec.iae_d, iae=after_iae if rec.gains["Kp"] == TUNED["Kp"] else 0.5)
    # the overshoot/settling route does not rescue it: settling 3.0 s vs the reference's 3.0 s is within
    # tolerance, so make the reference tighter
    pipe.predict = lambda axis, model, g, rec: Prediction(replace(_measured(TUNED["Ti"] / TUNED["Kp"]), settling_s=2.0))
    result = _session(vehicle, clock, pipe, keep=KeepCriteria(prefer=prefer)).run()
    for axis in AXES:
        assert result.axes[axis].decision.decision == expect, result.axes[axis].decision.reason


def test_keep_needs_effort_noise_not_worse_beyond_the_factor():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    pipe = _pipeline()
    pipe.measure = lambda axis, rec: _measured(rec.iae_d, tv_hold=50.0 if rec.gains["Kp"] == TUNED["Kp"] else 10.0)
    result = _session(vehicle, clock, pipe).run()  # 5x the effort noise > 4x allowed
    for axis in AXES:
        d = result.axes[axis].decision
        assert d.decision == "reverted" and "effort noise" in d.reason
        assert d.checks["TV_hold"]["before"] == 10.0 and d.checks["TV_hold"]["after"] == 50.0


def test_a_design_that_predicts_no_improvement_is_not_pushed():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    result = _session(vehicle, clock, _pipeline(predicted_iae_d=0.2)).run()  # before: 4/30 = 0.133
    assert "push" not in vehicle.calls
    for axis in AXES:
        d = result.axes[axis].decision
        assert d.decision == "skipped" and "predicts no improvement" in d.reason


class SharedTauProfile(HoverProfile):
    """The hover's parameters, except that one ``HOV_TAU`` serves every axis (as ArduCopter's ``ATC_INPUT_TC``)."""

    def gains_to_params(self, axis, gains):
        params = super().gains_to_params(axis, {k: v for k, v in gains.items() if k != "tau"})
        return {**params, **({"HOV_TAU": float(gains["tau"])} if "tau" in gains else {})}


class SharedKeyVehicle(FakeVehicle):
    """A firmware with one parameter shared by every axis: writing ``tau`` on one axis sets it on all."""

    profile = SharedTauProfile()

    def push(self, plan, label="tuned"):
        super().push(plan, label)
        for step in plan.steps:
            if step.key == "tau":
                for axis in AXES:
                    self.gains[axis]["tau"] = step.value


def test_revert_of_one_axis_leaves_a_shared_parameter_to_the_kept_axis():
    # roll is kept, pitch and yaw are reverted: their revert must not write the shared tau back to its
    # original, or the kept roll loop would run with a value it was not tested with
    clock = FakeClock()
    vehicle = SharedKeyVehicle(clock)
    pipe = _pipeline()

    def measure(axis, rec):
        worse = axis != "roll" and rec.gains["Kp"] == TUNED["Kp"]
        return _measured(rec.iae_d * (20.0 if worse else 1.0))

    pipe.measure = measure
    result = _session(vehicle, clock, pipe).run()
    assert [result.axes[a].decision.decision for a in AXES] == ["kept", "reverted", "reverted"]
    assert vehicle.gains["roll"] == TUNED
    for axis in ("pitch", "yaw"):
        assert vehicle.gains[axis] == {**ORIGINAL, "tau": TUNED["tau"]}
        assert result.axes[axis].on_vehicle == "original"  # its own gains; tau is the kept roll's
    assert result.axes["roll"].on_vehicle == "designed"
