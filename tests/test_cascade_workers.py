"""The cascade pipeline's worker processes (``CascadePipeline(workers=2)``): the rate fits and the designs of
two axes side by side give exactly what this process gives one axis after the other, a fit that fails says why
where it is used, and the workers stop with the pipeline. On PX4's SIH step-test ULog (shared/data/px4-sih).
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from assistant.vehicles.px4.flight import Px4Test
from assistant.vehicles.px4.ulog import read_records

ROOT = Path(__file__).resolve().parents[1]
ULG = ROOT.parent / "shared" / "data" / "px4-sih" / "px4-sih-steps.ulg"
pytestmark = pytest.mark.skipif(not ULG.is_file(), reason=f"the PX4 SIH step-test ULog is not at {ULG}")

# the data README's timeline: each axis's 10 deg step and back (as tests/test_px4_ulog_offline.py)
STEPS = {"roll": (36.0, 37.512, 39.600, 41.6), "pitch": (49.912, 51.412, 53.512, 55.5)}


def _records():
    tests = {a: Px4Test(axis=a, t0=t0, t_step=ts, t_back=tb, t_dist=None, t_off=te, t_end=te,
                        amplitude=math.radians(10.0), disturbance=0.0) for a, (t0, ts, tb, te) in STEPS.items()}
    return read_records(ULG, tests)


def _pipeline(workers: int):
    from assistant.vehicles.cascade_session import CascadePipeline
    from assistant.vehicles.px4.analysis import read_params
    from assistant.vehicles.px4.firmware import PX4_FIRMWARE
    from assistant.vehicles.px4.flight import Px4Plan

    vehicle = SimpleNamespace(current=read_params(ULG), mapped={}, plan=Px4Plan(disturbance=0.0), quality=None,
                              prefit=None)
    return CascadePipeline(vehicle, PX4_FIRMWARE, must_improve=False, workers=workers)


def _designs(pipe, records, *, side_by_side: bool):
    from tuning.search import Constraints

    if side_by_side:
        pipe.prefit(records)
    jobs = {}
    for axis, rec in records.items():
        ident = pipe.identify(axis, rec)
        jobs[axis] = (pipe.model(axis, ident), Constraints(ms_max=2.0, pm_min_deg=30.0, gm_min=1.6), ident)
    if side_by_side:
        return pipe.design_many(jobs)
    return {axis: pipe.design(axis, *job) for axis, job in jobs.items()}


def test_side_by_side_is_what_one_process_gives():
    records = _records()
    one = _pipeline(0)
    expected = _designs(one, records, side_by_side=False)
    two = _pipeline(2)
    assert two._pool is None and two.vehicle.prefit is None  # built, not started: no process yet
    two.start()
    try:
        assert two.vehicle.prefit == two.prefit  # the vehicle fits its records side by side before its data check
        got = _designs(two, records, side_by_side=True)
    finally:
        two.close()
    assert two._pool is None
    for axis in STEPS:
        # the same numerics on the same data in another process: equal to the last bit
        assert got[axis].params == expected[axis].params, axis
        assert two.rate_models[axis] == one.rate_models[axis]
        assert two.mappings[axis][1] == one.mappings[axis][1] and two.vehicle.mapped[axis] == one.vehicle.mapped[axis]
        assert got[axis].info["px4"]["rate_box"] == expected[axis].info["px4"]["rate_box"] is not None  # the box held


def test_a_fit_that_fails_in_a_worker_says_why_where_it_is_used():
    from dataclasses import replace

    from identification import IdentificationError

    records = _records()
    flat = replace(records["pitch"], u=records["pitch"].u * 0.0)  # no input step: nothing to identify
    pipe = _pipeline(2)
    pipe.start()
    try:
        pipe.prefit({"roll": records["roll"], "pitch": flat})
        assert id(records["roll"]) in pipe._fits  # the other axis's fit is kept
        with pytest.raises(IdentificationError):
            pipe._fit_rate(flat)
        with pytest.raises((IdentificationError, ValueError)):
            pipe.identify("pitch", flat)
    finally:
        pipe.close()


def test_workers_must_be_a_count():
    with pytest.raises(ValueError, match="workers"):
        _pipeline(-1)
