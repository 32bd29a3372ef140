"""Benchmark: one `design(...)` per axis (ude-opt nominal and robust; the paper's search in T), median of repeated runs.

Axes: the hover rig's roll/pitch (0.1/s^2 e^-0.12s) and a yaw-like axis with another b0 and a
small a1. Prints a table and writes bench/results/design.json. Target (docs/architecture.md): < 1 s per axis.

    python -m bench.design [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

from identification.models import PlantModel
from tuning import ReferenceModel, design

AXES = {
    "roll": PlantModel.double_integrator(0.1, 0.12),
    "pitch": PlantModel.double_integrator(0.1, 0.12),
    "yaw": PlantModel(b0=0.06, a0=0.0, a1=0.3, L=0.12),
}


def bench(repeat: int) -> dict:
    ref = ReferenceModel.from_settling(3.0)
    rows = {}
    for axis, model in AXES.items():
        design(model, ref, delta=1.0)  # warm-up (imports, solver set-up)
        box = ((0.9 * model.b0, 1.1 * model.b0), (0.9 * model.L, 1.1 * model.L))
        for label, kwargs in (("ude_opt", {}), ("ude_opt_robust", {"box": box}),
                              ("paper_with_tradeoff", {"method": "paper", "T": "auto"}),
                              ("paper_search_only", {"method": "paper", "T": "auto", "tradeoff_points": 0}),
                              ("paper_with_mu_min", {"method": "paper", "T": "auto", "mu_min": 0.0063, "tradeoff_points": 0})):
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                des = design(model, ref, delta=1.0, **kwargs)
                times.append(time.perf_counter() - t0)
            rows.setdefault(axis, {})[label] = {
                "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
                "T": des.T, "binding": des.search.binding if des.search else des.optimization["binding"],
                "lmi_solves": des.search.lmi_solves if des.search else 1,
                "margin_evaluations": len(des.search.history) if des.search else des.optimization["evaluations"],
                "PM_deg": des.margins.pm_deg, "mu_bar": des.mu_bar, "Ms": des.margins.ms, "IAE_d": des.evaluation.sim.IAE_d,
            }
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rows = bench(args.repeat)
    print(f"{'axis':6} {'variant':20} {'median s':>9} {'min s':>7} {'T s':>7} {'LMI':>4} {'evals':>5}  binding")
    for axis, variants in rows.items():
        for label, r in variants.items():
            print(f"{axis:6} {label:20} {r['median_s']:9.3f} {r['min_s']:7.3f} {r['T']:7.4f} {r['lmi_solves']:4d} "
                  f"{r['margin_evaluations']:5d}  {'; '.join(r['binding'])}")
    out = {"benchmark": "design per axis (ude-opt, paper T=auto)", "repeat": args.repeat, "target_s": 1.0,
           "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
           "axes": rows}
    path = Path(__file__).resolve().parent / "results" / "design.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
