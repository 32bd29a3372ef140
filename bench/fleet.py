"""``mavtune fleet`` throughput: logs per minute with 1 and 2 workers, per-log time against ``analyze``, memory.

    python -m bench.fleet [--corpus DIR] [--logs 12] [--no-propose]

On the logs (default: a generated hover corpus, ``testkit.fleet_corpus``, the first ``--logs`` of it):

1. ``analyze``: each log analysed in this process, one after the other (``assistant.fleet.task.analyze_url``,
   the function ``mavtune analyze`` and each fleet task run), CPU and wall time per log; and two of them as
   ``mavtune analyze --no-report --json`` processes (what a user runs, interpreter start included).
2. ``mavtune fleet`` through :func:`assistant.fleet.run_fleet` on a local cluster of 1, then 2 worker processes,
   each with an empty cache: wall time including the cluster's start, logs per minute, the workers' peak RSS.

Scaling = rate(2) / rate(1); overhead per log = (wall(1 worker) / logs) / mean in-process analyze wall - 1.
The machine's load (``os.getloadavg``) is printed and stored: on a shared machine the figures move with it.
Writes ``bench/results/fleet.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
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


def main(argv: list[str] | None = None) -> int:
    from assistant.fleet import expand_paths, run_fleet
    from assistant.fleet.task import analyze_url
    from assistant.pipeline import DesignSettings

    p = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__.splitlines()[0])
    p.add_argument("--corpus", default=None, help="folder of logs (default: generate a hover corpus)")
    p.add_argument("--logs", type=int, default=12, help="logs measured (default 12)")
    p.add_argument("--no-propose", action="store_true", help="identify only (mavtune fleet --no-propose)")
    args = p.parse_args(argv)
    propose = not args.no_propose
    settings = DesignSettings()
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp_name:
        tmp = Path(tmp_name)
        paths = expand_paths([args.corpus])[: args.logs] if args.corpus else _corpus(tmp / "corpus", args.logs)
        n = len(paths)
        print(f"{n} logs; load average {load0[0]:.1f} on {os.cpu_count()} cores", flush=True)
        single = []
        for path in paths:
            w0, c0 = time.perf_counter(), time.process_time()
            rec = analyze_url(path, settings, propose=propose)
            single.append({"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0, "status": rec["status"]})
        mean_wall = sum(s["wall_s"] for s in single) / n
        mean_cpu = sum(s["cpu_s"] for s in single) / n
        print(f"analyze in process: {mean_wall:.2f} s wall, {mean_cpu:.2f} s CPU per log", flush=True)
        cli = []
        for path in paths[:2]:
            w0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "cli", "analyze", path, "--no-report", "--json", "--log-dir", str(tmp)],
                           cwd=ROOT, capture_output=True, check=False, timeout=900)
            cli.append(time.perf_counter() - w0)
        print(f"mavtune analyze as a process: {sum(cli) / len(cli):.2f} s wall per log", flush=True)
        runs = {}
        for workers in (1, 2):
            run = run_fleet(paths, settings, cache_dir=tmp / f"cache{workers}", workers=workers, progress=False, propose=propose)
            task_s = [r.get("seconds") or 0.0 for r in run.records]
            peak = [m.get("peak_rss", 0) for m in run.worker_memory.values() if isinstance(m, dict)]
            runs[workers] = {"wall_s": run.wall_s, "logs_per_min": 60.0 * n / run.wall_s, "task_s_mean": sum(task_s) / n,
                             "peak_rss_mb": [round(x / 2**20, 1) for x in peak], "computed": run.computed, "workers": run.workers}
            print(f"fleet, {workers} worker(s): {run.wall_s:.1f} s wall, {runs[workers]['logs_per_min']:.1f} logs/min, "
                  f"task {runs[workers]['task_s_mean']:.2f} s per log, peak RSS per worker {runs[workers]['peak_rss_mb']} MB", flush=True)
    load1 = os.getloadavg()
    scaling = runs[2]["logs_per_min"] / runs[1]["logs_per_min"]
    overhead = (runs[1]["wall_s"] / n) / mean_wall - 1.0
    task_overhead = runs[1]["task_s_mean"] / mean_wall - 1.0
    per_log_cpu = mean_cpu
    cost = {f"{machines} machines x {cores} cores": round(10_000 * per_log_cpu / (machines * cores) / 60.0, 1)
            for machines, cores in ((1, 2), (10, 8), (50, 16))}
    print(f"scaling 2 vs 1 worker: {scaling:.2f}x (target >= 1.8); per-log overhead over analyze: {overhead:+.0%} "
          f"(whole run incl. cluster start; the task itself {task_overhead:+.0%}; target <= +10 %)")
    print(f"load average {load0[0]:.1f} -> {load1[0]:.1f}: shared cores, the figures are a lower bound of this machine idle")
    print("10,000 logs at the measured CPU per log, ideal scaling (minutes): " + ", ".join(f"{k}: {v}" for k, v in cost.items()))
    out = {"logs": n, "propose": propose, "load_before": load0, "load_after": load1, "cores": os.cpu_count(),
           "analyze_in_process": {"wall_s_mean": mean_wall, "cpu_s_mean": mean_cpu, "per_log": single},
           "analyze_cli_wall_s": cli, "fleet": runs, "scaling": scaling, "overhead_per_log": overhead,
           "task_overhead": task_overhead, "cost_10000_logs_min": cost}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
