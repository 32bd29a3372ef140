"""Speed of the cascade numerics of an ArduCopter tune (issue 20): margins, simulation, mapping, one axis's gate.

    python -m bench.cascade_speed [--repeat 5] [--no-old-gate] [--quick] [--out bench/results/cascade_speed.json]

On the identified ArduCopter SITL roll model ``310.2/(s + 2.065) e^{-Ls}``, L = 0.01166 s of fit plus
0.01 s, the half period of the 50 Hz telemetry hold (as ``assistant/vehicles/arducopter/pipeline.py`` forms it),
with the design ``ArduCopterPipeline`` makes (``ude-opt``, 0.3 s settling) mapped onto ``ATC_*`` from
ArduCopter's default gains. Medians over ``--repeat`` runs (the machine is shared):

- ``ap_margins``: the new path (python-control's frequency-data algorithm on the exact loop), uncached
  and cached, against ``control.stability_margins`` of the FRD (the old path, still reachable as
  ``tuning.cascade.margins(..., method="frd")``), with the largest relative difference of the figures;
- ``settles`` (uncached) and the simulation of one 5 s test (the prediction);
- ``map_design``;
- one axis's gate as ``TuneSession`` runs it: ``assess`` of the design and of the vehicle's gains,
  ``gate``, and ``plan_writes`` over the write-order prefixes through ``TuneSession._prefix_check``,
  with the new margins and (one run, unless ``--no-old-gate``) the old ones;
- the design itself (``tuning.design``, ``ude-opt``): not these numerics, but the rest of what the
  session computes in the air between the tests.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from bench._common import print_table, write_json

RATE = {"b0": 310.2, "a0": 2.065, "L": 0.01166 + 0.01}
DEFAULTS = {"ATC_ANG_RLL_P": 4.5, "ATC_RAT_RLL_P": 0.135, "ATC_RAT_RLL_I": 0.135, "ATC_RAT_RLL_D": 0.0036,
            "ATC_RAT_RLL_FF": 0.0, "ATC_RAT_RLL_D_FF": 0.0, "ATC_RAT_RLL_FLTT": 20.0, "ATC_RAT_RLL_FLTE": 0.0,
            "ATC_RAT_RLL_FLTD": 20.0, "ATC_RAT_RLL_IMAX": 0.5, "ATC_ACCEL_R_MAX": 110000.0, "ATC_INPUT_TC": 0.15}


def _timed(fn, repeat: int, *, warmup: int = 1) -> dict:
    """Median wall and CPU time of ``fn()`` over ``repeat`` runs after ``warmup`` (s).

    CPU time (this process) is what a quiet machine's wall clock would be for this single-threaded
    work; on the shared machine the wall clock also counts the waits for a core.
    """
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return {"median_s": statistics.median(walls), "cpu_median_s": statistics.median(cpus), "min_s": min(walls),
            "repeats": repeat}


def _design():
    from identification import PlantModel
    from tuning import ReferenceModel, design

    model = PlantModel.from_tf([RATE["b0"]], [1.0, RATE["a0"], 0.0], RATE["L"])
    return model, lambda: design(model, ReferenceModel.from_settling(0.3), method="ude-opt", T="auto", gm_min=1.6)


def _gate_session(model: Any, mapping: Any):
    """A ``TuneSession`` on one roll axis with the ArduCopter pipeline, as the profile's ``session_parts`` builds it (no link)."""
    from assistant.ardupilot_model import axis_to_params
    from assistant.vehicles.arducopter.pipeline import ArduCopterPipeline, gate_constraints
    from assistant.vehicles.arducopter.profile import ArduCopterProfile
    from assistant.session import SessionConfig, TuneSession

    params = axis_to_params("roll", mapping.gains)
    vehicle: Any = SimpleNamespace(current=dict(DEFAULTS), mapped={"roll": params}, design_fields={}, on_tick=None,
                                   plan=SimpleNamespace(amplitude=math.radians(10.0)))
    vehicle.profile = ArduCopterProfile(vehicle.mapped)
    pipeline = ArduCopterPipeline(vehicle)
    pipeline.rate_models["roll"] = dict(RATE)
    pipeline.mappings["roll"] = mapping
    config = SessionConfig(axes=("roll",), gate_constraints=gate_constraints(None), dm_min_fraction=None)
    session = TuneSession(vehicle, pipeline.as_pipeline(), config)
    o = session.result.axes["roll"]
    o.plant, o.original, o.gains, o.constraints = model, dict(DEFAULTS), dict(params), gate_constraints(None)
    return session


def _gate(session: Any) -> dict[str, Any]:
    """What ``TuneSession._gate_axis`` computes before the prediction: assess x2, gate, the safe write order."""
    from assistant.params import plan_writes
    from assistant.session import gate

    o = session.result.axes["roll"]
    calls = [0]
    check = session._prefix_check

    def counted(axis, gains):
        calls[0] += 1
        return check(axis, gains)

    o.margins = session._assess("roll", o.gains)
    o.original_margins = session._assess("roll", o.original)
    refused = gate(o.gains, o.margins, o.constraints, "roll", session.vehicle.profile)
    plan = plan_writes({"roll": o.original}, {"roll": o.gains}, counted)
    return {"refused": refused, "writes": len(plan.steps), "prefix_checks": calls[0], "safe": plan.safe}


def _clear_caches() -> None:
    from tuning import cascade

    cascade._margins_cached.cache_clear()
    cascade._settles_cached.cache_clear()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-old-gate", action="store_true", help="skip the gate with the old (FRD) margins (~1 min)")
    ap.add_argument("--quick", action="store_true", help="one repeat, no old gate (the smoke test)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat, args.no_old_gate = 1, True
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")

    import assistant.vehicles.arducopter.pipeline as vehicle_mod
    from assistant.ardupilot_model import AtcAxis, ap_margins, axis_from_params, map_design, settles, simulate_ap
    from tuning import cascade

    model, run_design = _design()
    result: list[Any] = []
    design_t = _timed(lambda: result.append(run_design()), 1)  # warm: imports paid before the flight
    d = result[0]
    pid, wc = d.pid.to_dict(), float(d.margins.wc)
    current = axis_from_params("roll", DEFAULTS)
    mapping = map_design(pid, current, wc=wc, input_tc=0.3 / 5.83 * 2.0, envelope_rad=math.radians(5.0))
    g: AtcAxis = mapping.gains
    rows, out = [], {"model": RATE, "mapped": g.to_dict()}

    def row(name: str, t: dict, note: str = "") -> None:
        rows.append({"what": name, "median_ms": 1e3 * t["median_s"], "cpu_ms": 1e3 * t["cpu_median_s"],
                     "min_ms": 1e3 * t["min_s"], "note": note})
        out[name] = t

    new_m, old_m = ap_margins(RATE, g), cascade.margins(RATE, g.cascade, g.form, method="frd").to_dict()
    diff = max(abs(new_m[k] - old_m[k]) / abs(old_m[k]) for k in new_m if math.isfinite(old_m[k]) and old_m[k])
    out["margins"], out["margins_max_rel_diff"] = new_m, diff

    def uncached_margins():
        _clear_caches()
        ap_margins(RATE, g)

    row("ap_margins_old_frd", _timed(lambda: cascade.margins(RATE, g.cascade, g.form, method="frd"),
                                          max(1, args.repeat // 2)), "control.stability_margins(control.frd)")
    row("ap_margins", _timed(uncached_margins, args.repeat), f"max rel diff to the FRD {diff:.1e}")
    row("ap_margins_cached", _timed(lambda: ap_margins(RATE, g), args.repeat))

    def uncached_settles():
        _clear_caches()
        settles(RATE, g)

    row("settles", _timed(uncached_settles, args.repeat), "4 s at 400 Hz, uncached")
    row("simulate_test", _timed(lambda: simulate_ap(RATE, g, t_end=5.0, amplitude=math.radians(10.0),
                                                         t_step=0.5, t_back=2.0, dist=0.05, t_dist=3.0, t_off=4.5),
                                     args.repeat), "5 s test at 400 Hz (the prediction)")
    row("map_design", _timed(lambda: map_design(pid, current, wc=wc, input_tc=0.103,
                                                     envelope_rad=math.radians(5.0)), args.repeat))
    session = _gate_session(model, mapping)
    info: dict[str, Any] = {}

    def gate_new():
        _clear_caches()
        info.update(_gate(session))

    row("gate_axis", _timed(gate_new, args.repeat), "assess x2 + gate + every write-order prefix")
    out["gate_axis"].update(info)
    if not args.no_old_gate:
        real = vehicle_mod.ap_margins
        vehicle_mod.ap_margins = lambda rate, gains, **kw: cascade.margins(rate, gains.cascade, gains.form,
                                                                           method="frd", **kw).to_dict()
        old: dict[str, Any] = {}
        try:
            t_old = _timed(lambda: old.update(_gate(session)), 1, warmup=0)
        finally:
            vehicle_mod.ap_margins = real
        row("gate_axis_old_frd", {**t_old, **old}, "the same with the FRD margins (one run)")
    row("design", design_t, "tuning.design ude-opt (one run, not these numerics)")
    print_table(rows, [("what", "what", ""), ("median_ms", "wall ms", ".3g"), ("cpu_ms", "CPU ms", ".3g"),
                       ("min_ms", "min wall ms", ".3g"), ("note", "", "")])
    print(f"gate: {info['prefix_checks']} prefix checks for {info['writes']} writes (safe order: {info['safe']})")
    path = write_json("cascade_speed", out, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
