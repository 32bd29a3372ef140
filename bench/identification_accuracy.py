"""Identification benchmark: accuracy vs noise level and data length, and speed for 60 s of 100 Hz data.

Synthetic closed loop of the rig 0.1/s^2 e^{-0.12 s} under the paper's LQR-synth PID (Table 3), 0.04 deg
quantization plus white noise, an unknown 0.2 V bias, set-point steps of 5 deg every 10 s (the generator of
tests/test_ident_closedloop.py). Prints a table and writes bench/results/identification.json.

    python -m bench.identification_accuracy [--seeds N] [--repeats N] [--cases N] [--noise-seeds N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from identification import find_steps, fit_axis
from testkit.closedloop import RIG_B0, RIG_L, RIG_PID, closed_loop, random_case, simulate

ROOT = Path(__file__).resolve().parents[1]

NOISE_DEG = (0.0, 0.02, 0.05, 0.1, 0.2)
LENGTHS_S = (10.0, 20.0, 40.0, 60.0)


def accuracy(seeds: int) -> list[dict]:
    rows = []
    for noise in NOISE_DEG:
        for length in LENGTHS_S:
            eb, el, cover_b0, cover_L = [], [], 0, 0
            for seed in range(seeds):
                data = simulate(RIG_B0, RIG_L, t_end=length, noise_std=math.radians(noise), bias=0.2, pid=RIG_PID, seed=seed)
                fit = fit_axis(data)
                eb.append(100.0 * (fit.model.b0 / RIG_B0 - 1.0))
                el.append(1000.0 * (fit.model.L - RIG_L))
                cover_b0 += fit.b0_ci[0] <= RIG_B0 <= fit.b0_ci[1]
                cover_L += fit.L_ci[0] <= RIG_L <= fit.L_ci[1]
            rows.append(
                dict(
                    noise_deg=noise,
                    length_s=length,
                    b0_err_pct_rms=float(np.sqrt(np.mean(np.square(eb)))),
                    b0_err_pct_max=float(np.max(np.abs(eb))),
                    L_err_ms_rms=float(np.sqrt(np.mean(np.square(el)))),
                    L_err_ms_max=float(np.max(np.abs(el))),
                    b0_ci_coverage=cover_b0 / seeds,
                    L_ci_coverage=cover_L / seeds,
                    seeds=seeds,
                )
            )
    return rows


def speed(repeats: int) -> dict:
    data = simulate(RIG_B0, RIG_L, t_end=60.0, noise_std=math.radians(0.02), bias=0.2, pid=RIG_PID, seed=0)
    out = {"samples": len(data)}
    for structure in ("di", "auto"):
        times = []
        for _ in range(repeats if structure == "di" else max(1, repeats // 5)):
            t0 = time.perf_counter()
            fit_axis(data, structure)
            times.append(time.perf_counter() - t0)
        out[f"{structure}_median_s"] = statistics.median(times)
        out[f"{structure}_repeats"] = len(times)
    out["target_di_s"] = 0.2
    out["di_meets_target"] = out["di_median_s"] < 0.2
    return out


def disturbances(cases: int, noise_seed: int | None = None) -> dict:
    """The truth table of tests/test_ident_disturbance.py: bias, set-point steps, 0-3 unrecorded load steps, no set-point
    column; fraction within 3 % / 10 ms, coverage and median half-width of the 95 % intervals, and the time of each fit
    (segmentation and fit, not the simulation). ``noise_seed``: other noise on the same cases (default: the test's)."""
    rows, times = [], []
    for seed in range(cases):
        case = random_case(seed)
        data = closed_loop(case["b0"], case["L"], bias=case["bias"], loads=case["loads"], setpoints=case["setpoints"],
                           seed=case["seed"] if noise_seed is None else noise_seed + seed)
        t0 = time.perf_counter()
        try:
            fit = fit_axis(data, None, find_steps(data) or None)
        except ValueError as exc:  # the package's errors are ValueErrors: a refused case counts as a miss
            rows.append(dict(seed=seed, loads=len(case["loads"]), ok=False, error=str(exc)[:120]))
            continue
        times.append(time.perf_counter() - t0)
        rows.append(dict(seed=seed, loads=len(case["loads"]), steps_found=len(fit.disturbances),
                         b0_err_pct=100.0 * (fit.model.b0 / case["b0"] - 1.0), L_err_ms=1000.0 * (fit.model.L - case["L"]),
                         ok=abs(fit.model.b0 / case["b0"] - 1.0) < 0.03 and abs(fit.model.L - case["L"]) < 0.010,
                         b0_covered=fit.b0_ci[0] <= case["b0"] <= fit.b0_ci[1], L_covered=fit.L_ci[0] <= case["L"] <= fit.L_ci[1],
                         b0_ci_half_pct=50.0 * (fit.b0_ci[1] - fit.b0_ci[0]) / fit.model.b0,
                         L_ci_half_ms=500.0 * (fit.L_ci[1] - fit.L_ci[0])))
    good = [r for r in rows if "error" not in r]
    return {
        "cases": cases,
        "within_3pct_10ms": sum(r["ok"] for r in rows) / cases,
        "b0_ci_coverage": sum(r["b0_covered"] for r in good) / cases,
        "L_ci_coverage": sum(r["L_covered"] for r in good) / cases,
        "b0_ci_half_pct_median": statistics.median(r["b0_ci_half_pct"] for r in good) if good else None,
        "L_ci_half_ms_median": statistics.median(r["L_ci_half_ms"] for r in good) if good else None,
        "fit_median_s": statistics.median(times) if times else None,
        "rows": rows,
    }


def speed_with_disturbance(repeats: int) -> dict:
    """60 s at 100 Hz with one unrecorded 2 V load step at 30 s, and the same log without it: the fit with the
    disturbance search (default) and without disturbance terms (``disturbances=0``: one bias only)."""
    levels = (0.0875, 0.0, -0.0875, 0.0)  # rad: 5 deg steps every 10 s
    out = {}
    for name, loads in (("load", [(30.0, -2.0)]), ("clean", [])):
        data = closed_loop(RIG_B0, RIG_L, bias=0.2, loads=loads, pid=dict(RIG_PID), seed=0,
                           setpoints=[(1.0 + 10 * k, levels[k % 4]) for k in range(6)])
        for label, kw in (("auto", {}), ("off", {"disturbances": 0})):
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                try:
                    fit_axis(data, **kw)
                except ValueError:
                    pass  # with the search off the unrecorded step leaves no model: timed all the same
                times.append(time.perf_counter() - t0)
            key = f"{label}_median_s" if name == "load" else f"clean_{label}_median_s"
            out[key] = statistics.median(times)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="runs per table cell (default 8)")
    parser.add_argument("--repeats", type=int, default=15, help="timing repeats (default 15)")
    parser.add_argument("--cases", type=int, default=24, help="truth-table cases with unrecorded disturbances (default 24)")
    parser.add_argument("--noise-seeds", type=int, default=4, help="truth-table repeats with other noise (default 4)")
    parser.add_argument("--quick", action="store_true", help="2 seeds, 3 repeats, 6 cases, no other noise")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.repeats, args.cases, args.noise_seeds = 2, 3, 6, 0
    rows = accuracy(args.seeds)
    print(f"rig 0.1/s^2 e^(-0.12s), LQR-synth PID, 0.04 deg quantization + white noise, {args.seeds} seeds per cell")
    print(f"{'noise deg':>9} {'len s':>6} {'b0 rms %':>9} {'b0 max %':>9} {'L rms ms':>9} {'L max ms':>9} {'cov b0':>7} {'cov L':>6}")
    for r in rows:
        print(
            f"{r['noise_deg']:9.2f} {r['length_s']:6.0f} {r['b0_err_pct_rms']:9.3f} {r['b0_err_pct_max']:9.3f} "
            f"{r['L_err_ms_rms']:9.2f} {r['L_err_ms_max']:9.2f} {r['b0_ci_coverage']:7.2f} {r['L_ci_coverage']:6.2f}"
        )
    dist = disturbances(args.cases)
    print(f"unrecorded disturbances (truth table, {dist['cases']} seeded cases, no set-point column): "
          f"{100 * dist['within_3pct_10ms']:.0f} % within 3 %/10 ms; 95 % intervals cover b0 {100 * dist['b0_ci_coverage']:.0f} %, "
          f"L {100 * dist['L_ci_coverage']:.0f} % (median half-width b0 {dist['b0_ci_half_pct_median']:.3f} %, "
          f"L {dist['L_ci_half_ms_median']:.2f} ms); median fit {1000 * dist['fit_median_s']:.0f} ms")
    others = [disturbances(args.cases, 1000 * (k + 1)) for k in range(args.noise_seeds)]
    if others:
        n = args.cases * len(others)
        ok = sum(sum(r["ok"] for r in d["rows"]) for d in others)
        cov_b0 = sum(sum(r.get("b0_covered", False) for r in d["rows"]) for d in others)
        cov_L = sum(sum(r.get("L_covered", False) for r in d["rows"]) for d in others)
        dist["other_noise"] = dict(noise_seeds=len(others), fits=n, within_3pct_10ms=ok / n, b0_ci_coverage=cov_b0 / n,
                                   L_ci_coverage=cov_L / n)
        print(f"  the same cases with {len(others)} other noise seeds ({n} fits): {ok} within 3 %/10 ms; "
              f"95 % intervals cover b0 {100 * cov_b0 / n:.1f} %, L {100 * cov_L / n:.1f} %")
    sd = speed_with_disturbance(max(3, args.repeats // 3))
    print(f"60 s at 100 Hz with an unrecorded load step: {1000 * sd['auto_median_s']:.0f} ms with the disturbance search, "
          f"{1000 * sd['off_median_s']:.0f} ms without disturbance terms (the fit then fails: timed all the same); "
          f"the same log without the load step: {1000 * sd['clean_auto_median_s']:.0f} ms with the search, "
          f"{1000 * sd['clean_off_median_s']:.0f} ms without")
    sp = speed(args.repeats)
    print(
        f"speed, {sp['samples']} samples (60 s at 100 Hz): di median {1000 * sp['di_median_s']:.1f} ms "
        f"(target < 200 ms: {'met' if sp['di_meets_target'] else 'MISSED'}), auto median {1000 * sp['auto_median_s']:.0f} ms"
    )
    out = ROOT / "bench" / "results" / "identification.json"
    out.write_text(json.dumps({"accuracy": rows, "speed": sp, "disturbances": dist, "speed_with_disturbance": sd}, indent=2) + "\n")
    print(f"written {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
