"""Identification under model mismatch: FOPTD/SOPTD fits of step tests of higher-order processes.

    python -m bench.identification_mismatch [--quick] [--out bench/results/identification_mismatch.json]

The processes: the higher-order and non-minimum-phase ones of ``bench/quality.py`` and the paper's Examples 1
and 2 (``1/(s+1)^4``). Each is step-tested open loop (a unit input step) and closed loop (a unit set-point step
under the SIMC PI of its half-rule FOPTD), 0.5 % white noise on ``y``; the record lasts 40 times ``L + sum of
lags`` at 8000 samples, the step at 1/20 of it, the delay searched up to 2.5 times ``L + sum of lags`` (the
issue's Example 2 case: 160 s at 50 Hz, the step at 8 s, ``--delay-max 10``). Each record is fitted by
``fit_axis`` (``u_limit=None``, disturbances ``auto``) as FOPTD and SOPTD and compared with the direct
least-squares fit of the same structure (``testkit.openloop.ls_reference``). Pass: R^2 within 0.5 % of the
reference, a positive gain, no unrecorded input change reported (the records have none). Prints the table
(with the unmodelled-lag bound ``tau_u`` and the time of each fit) and writes the JSON.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from bench._common import RESULTS, TrueProcess, half_rule, print_table, write_json

R2_TOL = 0.005  #: R^2 of the fit at most this far below the direct least-squares fit's (the issue's 0.5 %)
SAMPLES = 8000
STRUCTURES = ("foptd", "soptd")
MODES = ("open", "closed")


def mismatch_processes(quick: bool = False) -> list[TrueProcess]:
    """The higher-order and non-minimum-phase processes of ``bench.quality`` and its Examples 1 and 2."""
    from bench.quality import processes

    keep = []
    for proc, *_ in processes():
        if proc.name.startswith(("ex1", "ex2")) or proc.family in ("higher-order", "non-minimum-phase"):
            keep.append(proc)
    if quick:
        keep = [p for p in keep if p.name.startswith("ex2") or p.name == "1/(s+1)^3"]
    return keep


def record(proc: TrueProcess, mode: str, seed: int = 0):
    """``(data, delay_max)``: the step test of ``proc`` (``mode`` "open" or "closed")."""
    from testkit.openloop import closed_loop_step, step_test
    from tuning.classic import classic_tunings

    scale = proc.L + sum(proc.lags)
    t_end = 40.0 * scale
    dt = t_end / SAMPLES
    if mode == "open":
        data = step_test(proc.num, proc.den, proc.L, t_end=t_end, dt=dt, t_step=t_end / 20.0, seed=seed)
    else:
        simc = [c for c in classic_tunings(half_rule(proc, 1), methods=("simc",)) if c.applicable][0].pid
        data = closed_loop_step(proc.num, proc.den, proc.L, dict(Kp=simc.Kp, Ti=simc.Ti), t_end=t_end, dt=dt,
                                t_step=t_end / 20.0, seed=seed)
    return data, 2.5 * scale


def run_case(proc: TrueProcess, mode: str, seed: int = 0) -> list[dict]:
    """One record of ``proc``, fitted in each structure, against the direct least-squares fits."""
    from identification import NotIdentifiableError, fit_axis
    from testkit.openloop import ls_reference

    data, delay_max = record(proc, mode, seed)
    refs = {"foptd": ls_reference(data, "foptd", delay_max=delay_max)}
    refs["soptd"] = ls_reference(data, "soptd", delay_max=delay_max, start=refs["foptd"])
    rows = []
    for structure in STRUCTURES:
        t0 = time.perf_counter()
        try:
            fit = fit_axis(data, structure, delay_bounds=(0.0, delay_max), u_limit=None)
            error = ""
        except NotIdentifiableError as exc:
            fit, error = None, str(exc)
        wall = time.perf_counter() - t0
        ref = refs[structure]
        row = dict(process=proc.name, mode=mode, structure=structure, ref_r2=ref["r2"], ref_K=ref["K"], ref_T=ref["T"],
                   ref_L=ref["L"], wall_s=wall, error=error)
        if fit is not None:
            m = fit.model
            row.update(model=m.describe(), gain=m.b0 / m.a0 if m.a0 else None, L=m.L, r2=fit.fit_r2,
                       disturbances=[d.to_dict() for d in fit.disturbances], unmodelled=fit.unmodelled)
            row["passed"] = bool(fit.fit_r2 >= ref["r2"] - R2_TOL and m.b0 > 0 and m.a0 > 0 and not fit.disturbances)
        else:
            row["passed"] = False
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="Example 2 and 1/(s+1)^3 only")
    parser.add_argument("--out", type=Path, default=RESULTS / "identification_mismatch.json")
    args = parser.parse_args(argv)
    rows = []
    for proc in mismatch_processes(args.quick):
        for mode in MODES:
            rows.extend(run_case(proc, mode))
            print(f"{proc.name} {mode}: " + ", ".join(f"{r['structure']} {'ok' if r['passed'] else 'FAIL'}" for r in rows[-2:]), file=sys.stderr, flush=True)
    for r in rows:
        r["steps"] = len(r.get("disturbances", []))
        r["tau_u"] = (r.get("unmodelled") or {}).get("tau")
        r["verdict"] = "ok" if r["passed"] else "FAIL"
        r.setdefault("model", "refused: " + r["error"][:40])
    print_table(rows, [("process", "process", ""), ("mode", "test", ""), ("structure", "fit", ""), ("model", "model", ""),
                       ("r2", "R2", ".5f"), ("ref_r2", "R2 LS", ".5f"), ("steps", "steps", "d"), ("tau_u", "tau_u s", ".3g"),
                       ("wall_s", "wall s", ".2f"), ("verdict", "", "")])
    passed = sum(r["passed"] for r in rows)
    walls = [r["wall_s"] for r in rows]
    summary = dict(cases=len(rows), passed=passed, r2_tol=R2_TOL, median_wall_s=statistics.median(walls),
                   max_wall_s=max(walls), samples=SAMPLES)
    print(f"\n{passed}/{len(rows)} pass (R^2 within {R2_TOL:g} of least squares, positive gain, no unrecorded "
          f"step); fit wall time median {summary['median_wall_s']:.2f} s, max {summary['max_wall_s']:.2f} s")
    write_json("identification_mismatch", dict(summary=summary, rows=rows), args.out)
    return 0 if passed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
