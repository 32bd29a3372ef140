"""Airborne time: the phase split of the armed time, and the cheaper design ArduCopter's session runs in the air.

The split (:class:`assistant.airtime.AirTime`) is arithmetic on marks: checked against
intervals worked out by hand. The design with one finalist (what ``ArduCopterPipeline`` runs,
to spend less time hovering) is checked against the default two on rate plants about the one
the ArduCopter SITL peer's README gives (b0 311, a0 2.1 /s, L 12 ms + the 10 ms telemetry hold),
±25 % in b0 and a0 and ±30 % in L: the same design, to the solver's own accuracy.
"""

from __future__ import annotations

import math

import pytest

from assistant.airtime import COMPUTE_PHASES, AirTime
from assistant.pipeline import DesignSettings, design_for
from identification import PlantModel
from tuning.search import Constraints
from tuning.problem import Seeds
from tuning.errors import SpecError


def test_armed_time_splits_over_the_phases():
    at = AirTime()
    # vehicle s, wall s, cpu s: ground phases, armed at 12, compute 20-30, landed at 40
    at.mark("backup", 5.0, 0.0, 0.0)
    at.mark("take-off", 10.0, 0.5, 0.1)
    at.armed(12.0)
    at.mark("test", 15.0, 1.0, 0.2)
    at.mark("test: data check", 20.0, 1.5, 0.3)
    at.mark("design", 22.0, 1.7, 0.5)
    at.mark("gate", 29.0, 2.4, 1.1)
    at.mark("land", 30.0, 2.5, 1.2)
    at.disarmed(40.0)
    at.mark("landed", 40.5, 3.5, 1.3)
    s = at.summary(41.0, wall_now=4.0, cpu_now=1.4)
    p = s["phases"]
    assert p["backup"]["armed_s"] == 0.0 and p["backup"]["wall_s"] == pytest.approx(0.5)
    assert p["take-off"]["armed_s"] == pytest.approx(3.0)  # armed at 12 of 10..15
    assert p["test"]["armed_s"] == pytest.approx(5.0)
    assert p["design"]["armed_s"] == pytest.approx(7.0) and p["design"]["cpu_s"] == pytest.approx(0.6)
    assert p["land"]["armed_s"] == pytest.approx(10.0)  # disarmed at 40 of 30..40.5
    assert p["landed"]["armed_s"] == 0.0
    assert s["armed_s"] == pytest.approx(28.0)
    assert sum(v["armed_s"] for v in p.values()) == pytest.approx(s["armed_s"])
    assert s["compute_armed_s"] == pytest.approx(2.0 + 7.0 + 1.0)
    assert s["compute_wall_s"] == pytest.approx(0.2 + 0.7 + 0.1)
    assert s["compute_cpu_s"] == pytest.approx(0.2 + 0.6 + 0.1)
    assert set(COMPUTE_PHASES) >= {"design", "gate", "identify"}


def test_phases_entered_again_add_up_and_an_open_span_counts_to_now():
    at = AirTime()
    at.armed(0.0)
    at.mark("test", 0.0, 0.0, 0.0)
    at.mark("design", 5.0, 1.0, 0.0)
    at.mark("test", 8.0, 2.0, 0.0)  # --land-between flies the re-test after a landing: here, again armed
    at.disarmed(9.0)
    at.armed(20.0)
    s = at.summary(26.0, wall_now=3.0, cpu_now=0.0)
    assert s["phases"]["test"]["armed_s"] == pytest.approx(5.0 + 1.0 + 6.0)
    assert s["armed_s"] == pytest.approx(9.0 + 6.0)
    assert list(s["phases"]) == ["test", "design"]


def test_marks_without_vehicle_time_count_wall_only():
    at = AirTime()
    at.mark("connect", None, 0.0, 0.0)
    at.mark("backup", 3.0, 0.2, 0.0)
    s = at.summary(4.0, wall_now=0.3, cpu_now=0.0)
    assert s["phases"]["connect"] == {"armed_s": 0.0, "wall_s": pytest.approx(0.2), "cpu_s": 0.0}
    with pytest.raises(ValueError, match="phase"):
        at.mark("", 1.0)


def test_finalists_is_checked():
    with pytest.raises(SpecError, match="finalists"):
        Seeds(finalists=0)


@pytest.mark.parametrize("b0, a0, L", [(311.0, 2.1, 0.022), (233.0, 2.6, 0.0154), (389.0, 1.6, 0.0286)])
def test_one_finalist_gives_the_same_arducopter_design(b0, a0, L):
    """ArduCopter's session settings: settling 0.3 s, Ms 1.4, GM 1.6, PM 30 deg, DM half the delay, noise 1."""
    model = PlantModel.from_tf([b0], [1.0, a0, 0.0], L)
    c = Constraints(pm_min_deg=30.0, dm_min_s=0.5 * L, gm_min=1.6, ms_max=1.4, noise_max_V=1.0)
    settings = DesignSettings(settling=0.3, robust=False)
    two = design_for(model, settings, c, None, settling=0.3)
    one = design_for(model, settings, c, None, settling=0.3, finalists=1)
    i2, i1 = (d.to_dict()["optimization"]["iae_d_sampled"] for d in (two, one))
    # the solver's surrogate accuracy is 1 % (free gains must beat the Table 1 row by that); seen: equal to 1e-5
    assert i1 <= i2 * 1.01, (i1, i2)
    assert math.isclose(one.margins.ms, two.margins.ms, rel_tol=5e-3)
    for k in ("Kp", "Ti", "Td"):
        assert math.isclose(getattr(one.pid, k), getattr(two.pid, k), rel_tol=0.02), (k, one.pid, two.pid)
