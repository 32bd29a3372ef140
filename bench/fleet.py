"""``mavtune fleet`` throughput: logs per minute with 1 and 2 workers, per-log time against ``analyze``, memory.

    python -m bench.fleet [--corpus DIR] [--logs 24] [--repeats 2] [--no-propose]

On the logs (default: a generated hover corpus, ``testkit.fleet_corpus``, the first ``--logs`` of it):

1. **Per log, in this process, both ways on the same logs** (alternating, so that a change of the machine's load
   falls on both): ``mavtune analyze LOG --no-report --json`` through ``cli.main.main`` (what a user runs, minus
   the interpreter start), and the fleet task ``assistant.fleet.task.analyze_url``. Overhead = median(task) /
   median(analyze) - 1.
2. **Throughput**: a local cluster of 1, then 2 worker processes (one thread each); its start and the warm-up
   (``client.run(task.warm)``: the imports every new worker pays once) are timed apart; then ``run_fleet`` on the
   warm cluster, an empty cache each time (connect, fingerprints, analysis: the per-log throughput). Each size
   ``--repeats`` times, alternating 1, 2, 1, 2; the load average is printed beside each run; the best run of each
   size gives the scaling (the least disturbed by the other jobs on a shared machine), the median is printed too.
3. The fleet table and HTML report of the last run, timed apart (they are the end of a run, not per log).
4. Peak RSS per worker (``ru_maxrss`` from the workers).

Closing: the cost of 10,000 logs on N machines from the measured per-log time per worker and the scaling.
Writes ``bench/results/fleet.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "fleet.json"


def _corpus(tmp: Path, n: int) -> list[str]:
    from testkit.fleet_corpus import make_corpus

    vehicles = max(1, (n + 2) // 3)
    make_corpus(tmp, seed=11, hover_vehicles=vehicles, hover_logs=3, arducopter_vehicles=0, px4_variants=0, corrupt=False)
    return sorted(str(p) for p in tmp.glob("*.mcap"))[:n]


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _cli_analyze(path: str, log_dir: Path) -> float:
    from cli.main import main

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["analyze", path, "--no-report", "--json", "--log-dir", str(log_dir)])
    dt = time.perf_counter() - t0
    if rc != 0:
        raise RuntimeError(f"mavtune analyze {path}: exit {rc}: {err.getvalue().strip()[-300:]}")
    json.loads(out.getvalue())  # exactly one JSON object, as a user gets it
    return dt


def _cluster(workers: int):
    from assistant.fleet.run import _client

    client, cluster = _client(None, workers, None)  # the local cluster mavtune fleet starts
    return cluster, client


def _pool_run(paths: list[str], settings: object, workers: int, propose: bool) -> float:
    """The same tasks on a plain process pool (no Dask), warm: the machine's own ceiling for the scaling."""
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial

    from assistant.fleet.task import analyze_url, warm

    with ProcessPoolExecutor(max_workers=workers, initializer=warm) as pool:
        list(pool.map(warm_pid, range(workers)))  # every process started and warm before the clock
        t0 = time.monotonic()
        list(pool.map(partial(analyze_url, settings=settings, propose=propose), paths))
        return time.monotonic() - t0


def warm_pid(_: int) -> int:
    time.sleep(0.5)  # holds this process so that the next warm-up call goes to another one
    return os.getpid()


def main(argv: list[str] | None = None) -> int:
    from assistant.fleet import expand_paths, fleet_table, flagged_vehicles, run_fleet
    from assistant.fleet.fleet_report import write_fleet_report
    from assistant.fleet.table import RULES
    from assistant.fleet.task import analyze_url, warm

    p = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__.splitlines()[0])
    p.add_argument("--corpus", default=None, help="folder of logs (default: generate a hover corpus)")
    p.add_argument("--logs", type=int, default=24, help="logs measured (default 24; even, so 2 workers can split them)")
    p.add_argument("--repeats", type=int, default=2, help="fleet runs per cluster size (default 2)")
    p.add_argument("--no-propose", action="store_true", help="identify only (mavtune fleet --no-propose)")
    args = p.parse_args(argv)
    if args.logs < 2:
        p.error("--logs: at least 2")
    if args.repeats < 1:
        p.error("--repeats: at least 1")
    propose = not args.no_propose
    from cli.main import build_parser
    from cli.options import design_settings

    settings = design_settings(build_parser().parse_args(["analyze", "LOG"]))  # the command's defaults, as analyze's
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp_name:
        tmp = Path(tmp_name)
        paths = expand_paths([args.corpus])[: args.logs] if args.corpus else _corpus(tmp / "corpus", args.logs)
        n = len(paths)
        print(f"{n} logs, {'full analysis' if propose else 'identify only'}; load average {_load()} on {os.cpu_count()} cores",
              flush=True)
        warm()
        _cli_analyze(paths[0], tmp)  # this process's imports and caches, once, before anything is timed
        per_log = []
        for i, path in enumerate(paths):
            load = _load()
            order = ("analyze", "task") if i % 2 == 0 else ("task", "analyze")
            row: dict = {"file": Path(path).name, "load": load}
            for way in order:
                if way == "analyze":
                    row["analyze_s"] = _cli_analyze(path, tmp) if propose else None
                else:
                    t0 = time.perf_counter()
                    rec = analyze_url(path, settings, propose=propose)
                    row["task_s"] = time.perf_counter() - t0
                    row["status"] = rec["status"]
            per_log.append(row)
        med_task = statistics.median(r["task_s"] for r in per_log)
        med_an = statistics.median(r["analyze_s"] for r in per_log) if propose else None
        overhead = med_task / med_an - 1.0 if med_an else None
        print(f"per log in process (median of {n}): analyze {med_an if med_an is None else round(med_an, 3)} s, fleet task "
              f"{med_task:.3f} s" + (f": overhead {overhead:+.1%} (target <= +10 %)" if overhead is not None else
                                     " (analyze always designs: compare with --propose)") +
              f"; load {per_log[0]['load']} -> {per_log[-1]['load']}", flush=True)
        runs: list[dict] = []
        last = None
        for rep in range(args.repeats):
            for workers in (1, 2):
                load_start = _load()
                t0 = time.monotonic()
                cluster, client = _cluster(workers)
                try:
                    client.wait_for_workers(workers, timeout=120)
                    start_s = time.monotonic() - t0
                    t1 = time.monotonic()
                    warm_by_worker = client.run(warm)
                    trim = sorted(set(client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_")).values()), key=str)
                    warm_s = time.monotonic() - t1
                    load_run = _load()
                    run = run_fleet(paths, settings, cache_dir=tmp / f"cache-{rep}-{workers}", client=client, progress=False,
                                    propose=propose)
                finally:
                    client.close()
                    cluster.close()
                peak = [m.get("peak_rss", 0) for m in run.worker_memory.values() if isinstance(m, dict)]
                entry = {"workers": workers, "repeat": rep, "load_start": load_start, "load_run": load_run, "load_end": _load(),
                         "start_s": start_s, "warm_s": warm_s, "malloc_trim_threshold": trim, "warm_import_s": sorted(warm_by_worker.values()),
                         "run_s": run.wall_s, "phases": run.phases, "logs_per_min": 60.0 * n / run.wall_s,
                         "per_log_s": run.wall_s / n, "task_s_mean": sum(r.get("seconds") or 0.0 for r in run.records) / n,
                         "peak_rss_mb": [round(x / 2**20, 1) for x in peak], "computed": run.computed}
                runs.append(entry)
                last = run
                load_pool = _load()
                pool_s = _pool_run(paths, settings, workers, propose)
                entry.update(pool_s=pool_s, pool_logs_per_min=60.0 * n / pool_s, load_pool=load_pool)
                print(f"  plain process pool, {workers} process(es), run {rep + 1}: {pool_s:.1f} s = {entry['pool_logs_per_min']:.1f} logs/min "
                      f"(load {load_pool})", flush=True)
                print(f"fleet, {workers} worker(s), run {rep + 1}: {run.wall_s:.1f} s for {n} logs = {entry['logs_per_min']:.1f} logs/min "
                      f"(connect {run.phases.get('connect', 0):.2f} s, fingerprints {run.phases.get('fingerprint', 0):.2f} s, analysis "
                      f"{run.phases.get('analyse', 0):.1f} s); cluster start {start_s:.1f} s + warm-up {warm_s:.1f} s apart; "
                      f"peak RSS per worker {entry['peak_rss_mb']} MB; load {load_start} / {load_run} / {entry['load_end']}", flush=True)
        assert last is not None
        t0 = time.perf_counter()
        df = fleet_table(last.records)
        flags = flagged_vehicles(df)
        table_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_fleet_report(tmp / "fleet.html", df, flags, {"computed": last.computed, "cached": last.cached,
                                                            "workers": last.workers, "wall_s": last.wall_s}, RULES)
        report_s = time.perf_counter() - t0
        print(f"end of the run, apart from the per-log figures: fleet table {table_s:.1f} s, HTML report {report_s:.1f} s", flush=True)
    by = {w: [r for r in runs if r["workers"] == w] for w in (1, 2)}
    best = {w: max(r["logs_per_min"] for r in by[w]) for w in (1, 2)}
    med = {w: statistics.median(r["logs_per_min"] for r in by[w]) for w in (1, 2)}
    scaling, scaling_median = best[2] / best[1], med[2] / med[1]
    pool_best = {w: max(r["pool_logs_per_min"] for r in by[w]) for w in (1, 2)}
    pool_scaling = pool_best[2] / pool_best[1]
    start = statistics.median(r["start_s"] + r["warm_s"] for r in runs)
    # 10,000 logs: each worker (one core) does 60 / best[1] s per log alone; n cores at the measured 2-worker efficiency.
    per_log_core = 60.0 / best[1]
    eff = scaling / 2.0
    cost = {}
    for machines, cores in ((1, 2), (10, 2), (10, 8), (50, 8)):
        hours = (10_000 * per_log_core / (machines * cores * eff) + start) / 3600.0
        cost[f"{machines} x {cores} cores"] = {"hours": round(hours, 2), "core_hours": round(hours * machines * cores, 1)}
    peak_all = max(x for r in runs for x in r["peak_rss_mb"]) if any(r["peak_rss_mb"] for r in runs) else None
    print(f"logs/min, best (median) of {args.repeats}: 1 worker {best[1]:.1f} ({med[1]:.1f}), 2 workers {best[2]:.1f} ({med[2]:.1f}); "
          f"scaling {scaling:.2f}x best, {scaling_median:.2f}x median (target >= 1.8); the same tasks on a plain process pool "
          f"{pool_scaling:.2f}x (the machine's ceiling under its load; Dask's own efficiency {scaling / pool_scaling:.0%})")
    print(f"cluster start + warm-up {start:.1f} s (median; paid once per run, not per log); peak RSS per worker <= {peak_all} MB")
    print(f"10,000 logs at {per_log_core:.2f} s per log per core and {eff:.0%} per-core efficiency: " +
          "; ".join(f"{k}: {v['hours']} h ({v['core_hours']} core-h)" for k, v in cost.items()))
    out = {"logs": n, "propose": propose, "cores": os.cpu_count(), "per_log_in_process": per_log,
           "analyze_s_median": med_an, "task_s_median": med_task, "overhead_per_log": overhead, "runs": runs,
           "logs_per_min_best": best, "logs_per_min_median": med, "scaling": scaling, "scaling_median": scaling_median,
           "pool_logs_per_min_best": pool_best, "pool_scaling": pool_scaling,
           "start_and_warm_s": start, "table_s": table_s, "report_s": report_s, "peak_rss_mb": peak_all,
           "cost_10000_logs": cost}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
