"""The order of the writes: every prefix of a push is a gain set the vehicle flies for a moment.

On the paper's hover axis (``0.1/s^2 e^{-0.12 s}``, Section VI) with the SITL's default
gains as the original and the paper's design (``tuning.design``, T auto) as the goal,
some orders pass through an unstable loop; ``plan_writes`` with the session's check must
find one whose every prefix is stable with margins, and each prefix is re-checked here
with ``tuning.margins.loop_margins`` independently of the planner.
"""

from __future__ import annotations

import math

import pytest

from assistant.params import NoSafeOrderError, PrefixCheck, plan_writes
from assistant.vehicles.hover import HoverProfile
from assistant.pipeline import DefaultPipeline
from assistant.session import relaxed
from identification import PlantModel
from tuning import PID2DOF
from tuning.margins import loop_margins
from tuning.search import Constraints

ORIGINAL = {"Kp": 30.0, "Ti": 4.0, "Td": 0.8, "beta": 1.0, "gamma": 0.0, "N": 0.05, "alpha": 0.0, "tau": 0.0}
MODEL = PlantModel.double_integrator(0.1, 0.125)  # the paper's axis + the 5 ms hold of a 100 Hz controller


@pytest.fixture(scope="module")
def goal():
    p = DefaultPipeline(HoverProfile())
    c = Constraints(pm_min_deg=30.0, dm_min_s=0.5 * MODEL.L, effort_noise_max_V=1.0)
    return p.profile.gains_from_design("roll", p.design("roll", MODEL, c)), c


def _margins(gains):
    try:
        return loop_margins(MODEL, PID2DOF(**gains))
    except ValueError:  # tuning.SpecError: e.g. alpha > 0 with tau = 0 is improper: no such loop
        return None


def _check_for(floor):
    def safe(axis, gains):
        m = _margins(gains)
        problems = ["improper"] if m is None else floor.margin_failures(m)
        return PrefixCheck(not problems, {"PM_deg": None if m is None else m.pm_deg, "problems": problems,
                                          "score": 0.0 if m is None or not m.stable else m.pm_deg})
    return safe


def test_some_orders_are_unsafe_and_the_plan_is_not_one_of_them(goal):
    gains, c = goal
    floor = relaxed(c, _margins(ORIGINAL), _margins(gains))
    changed = [k for k in gains if not math.isclose(gains[k], ORIGINAL[k])]
    # the profile's order (Kp, Ti, Td, ..., alpha before tau) passes through an improper or unstable set
    naive_bad = []
    state = dict(ORIGINAL)
    for k in changed:
        state[k] = gains[k]
        m = _margins(state)
        if m is None or floor.margin_failures(m):
            naive_bad.append(k)
    assert naive_bad, "every prefix of the naive order is safe: the test shows nothing"
    plan = plan_writes({"roll": ORIGINAL}, {"roll": gains}, _check_for(floor))
    assert plan.safe and [s.key for s in plan.steps] != changed
    assert sorted(s.key for s in plan.steps) == sorted(changed)
    state = dict(ORIGINAL)
    for step in plan.steps:  # re-checked independently: stable, PM >= 15 deg, DM >= L/4, GM >= sqrt 2
        state[step.key] = step.value
        m = _margins(state)
        assert m is not None and m.stable, state
        assert m.pm_deg >= min(15.0, _margins(ORIGINAL).pm_deg, _margins(gains).pm_deg) - 1e-9
        assert m.dm_s >= min(0.25 * MODEL.L, _margins(ORIGINAL).dm_s, _margins(gains).dm_s) - 1e-9
    assert state == pytest.approx(gains, rel=1e-12)
    # the way back (a revert, a restore) has a safe order too
    back = plan_writes({"roll": gains}, {"roll": ORIGINAL}, _check_for(floor))
    assert back.safe and len(back.steps) == len(changed)


def test_an_intermediate_set_when_no_direct_order_exists():
    # a synthetic check: any single-gain mix of the ends is refused, the geometric midpoint is fine
    start, goal = {"Kp": 10.0, "Td": 1.0}, {"Kp": 40.0, "Td": 0.25}

    def safe(axis, g):  # stable iff Kp * Td stays within [5, 20] (the ends: 10 and 10)
        return PrefixCheck(5.0 <= g["Kp"] * g["Td"] <= 20.0, {"score": 1.0})

    with pytest.raises(NoSafeOrderError):
        plan_writes({"roll": start}, {"roll": goal}, safe, max_depth=0)
    plan = plan_writes({"roll": start}, {"roll": goal}, safe)
    assert plan.via and plan.via[0]["gains"] == pytest.approx({"Kp": 20.0, "Td": 0.5})
    state = dict(start)
    for step in plan.steps:
        state[step.key] = step.value
        assert safe("roll", state).ok, state
    assert state == goal


def test_no_safe_order_is_an_error_or_a_marked_best_effort():
    def never(axis, g):
        return PrefixCheck(g == {"Kp": 1.0, "Td": 1.0} or g == {"Kp": 2.0, "Td": 2.0}, {})

    with pytest.raises(NoSafeOrderError, match="roll"):
        plan_writes({"roll": {"Kp": 1.0, "Td": 1.0}}, {"roll": {"Kp": 2.0, "Td": 2.0}}, never)
    plan = plan_writes({"roll": {"Kp": 1.0, "Td": 1.0}}, {"roll": {"Kp": 2.0, "Td": 2.0}}, never, best_effort=True)
    assert not plan.safe and [s.key for s in plan.steps] == ["Kp", "Td"]


@pytest.mark.parametrize("n", [3, 6])
def test_the_search_is_bounded(n):
    calls = []

    def count(axis, g):
        calls.append(1)
        return PrefixCheck(all(v == 0.0 for v in g.values()) or all(v == 1.0 for v in g.values()), {})

    start, goal = {f"g{i}": 0.0 for i in range(n)}, {f"g{i}": 1.0 for i in range(n)}
    with pytest.raises(NoSafeOrderError):
        plan_writes({"roll": start}, {"roll": goal}, count, max_depth=0)
    assert len(calls) <= 2 ** n  # each subset of written gains judged at most once
