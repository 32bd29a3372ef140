"""The tune session's state machine with a fake clock and a fake vehicle at the session's interface.

The fake vehicle is a parameter table plus canned test results: it stands in
for :class:`assistant.mavlink_vehicle.MavlinkVehicle` only (MAVLink itself is tested
against the real SITL process in test_assistant_mavlink.py / test_e2e_*.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from assistant.evaluation import KeepCriteria, Measured
from assistant.profiles import HoverProfile
from contract import HOVER_GAINS
from assistant.session import (
    GateLimits,
    Phase,
    Pipeline,
    SessionConfig,
    TuneAborted,
    TuneSession,
    gate,
)
from assistant.link import LinkLostError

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


def _measured(iae_d: float) -> Measured:
    return Measured(IAE=0.5, ITAE=0.5, RMSE=0.2, TV=10.0, IAE_d=iae_d, overshoot_pct=0.0, settling_s=3.0)


class FakeVehicle:
    """Parameter table + a response law: IAE_d = Ti/Kp of the gains in force (eq. (25))."""

    profile = HoverProfile()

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

    def push(self, gains, label="tuned"):
        self._maybe_fail("push")
        self.labels.append(label)
        for axis, values in gains.items():
            self.gains[axis].update({k: v * (self.store_scale if k == "Kp" else 1.0) for k, v in values.items()})

    def read_gains(self, axes):
        self._maybe_fail("read_gains")
        return {a: dict(self.gains[a]) for a in axes}

    def test(self, axes, plan):
        self._maybe_fail("test")
        self.clock.t += self.test_duration
        return {a: FakeRecord(a, dict(self.gains[a]), self.gains[a]["Ti"] / self.gains[a]["Kp"] * self.response_factor)
                for a in axes}

    def restore(self):
        self._maybe_fail("restore")
        self.restored += 1
        self.gains = {a: dict(ORIGINAL) for a in AXES}

    def check(self):
        self._maybe_fail("check")


def _pipeline(pid=TUNED, stable=True, pm=60.0, dm=0.2, predicted_iae_d=None):
    pred = TUNED["Ti"] / TUNED["Kp"] if predicted_iae_d is None else predicted_iae_d
    return Pipeline(
        identify=lambda rec: ("model-" + rec.axis, {"b0": 0.1, "L": 0.12}),
        design=lambda model: (dict(pid), {**pid, "T": 0.26}),
        assess=lambda model, p: {"stable": stable, "PM_deg": pm, "DM_s": dm, "GM": 0.08},
        predict=lambda model, p, rec: _measured(pred),
        measure=lambda rec: _measured(rec.iae_d),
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

    def measure(rec):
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
    assert all("phase margin" in result.axes[a].decision.reason for a in AXES)

    result = _session(vehicle, clock, _pipeline(pm=20.0), force=True).run()
    assert "push" in vehicle.calls
    assert all(result.axes[a].decision.decision == "kept" for a in AXES)


@pytest.mark.parametrize("pid, assessment, expect", [
    (TUNED, {"stable": True, "PM_deg": 60.0, "DM_s": 0.2}, []),
    (TUNED, {"stable": True, "PM_deg": 29.9, "DM_s": 0.2}, ["phase margin"]),
    (TUNED, {"stable": True, "PM_deg": 60.0, "DM_s": 0.01}, ["delay margin"]),
    (TUNED, {"stable": False, "PM_deg": 60.0, "DM_s": 0.2}, ["unstable"]),
    (TUNED, {"stable": True, "PM_deg": math.nan, "DM_s": 0.2}, ["phase margin"]),
    ({**TUNED, "Td": -1.0}, {"stable": True, "PM_deg": 60.0, "DM_s": 0.2}, ["outside the vehicle bounds"]),
])
def test_gate_function(pid, assessment, expect):
    problems = gate(pid, assessment, GateLimits(pm_min_deg=30.0, dm_min_s=0.02), "roll")
    assert len(problems) == len(expect)
    for problem, word in zip(problems, expect):
        assert word in problem


def test_identification_failure_skips_the_axis_only():
    clock = FakeClock()
    vehicle = FakeVehicle(clock)
    pipe = _pipeline()
    good = pipe.identify

    def identify(rec):
        if rec.axis == "pitch":
            raise ValueError("no excitation")
        return good(rec)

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
    assert len(asked) == 1 and "Kp=117.8" in asked[0]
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
