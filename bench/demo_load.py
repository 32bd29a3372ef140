"""``mavtune demo`` on a busy machine: with CPU-burning processes beside it, at --speed 10 and max.

    python -m bench.demo_load [--quick] [--burners 2] [--repeat 1] [--out bench/results/demo_load.json]

Each run starts ``--burners`` processes that spin the CPU (``python -c`` busy loops that end
by themselves after ``--burn-s`` wall seconds, and are stopped by pid when the run ends),
then ``mavtune demo --json --no-report`` in a temporary directory, and records whether it
finished with every axis kept or reverted, its wall time, the data source of its tests
(the vehicle's log or telemetry) and the load average. A baseline without burners runs in
the same process first. ``--quick``: one loaded run at --speed 10 only.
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

from bench._common import ROOT, print_table, write_json

_BURN = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end:\n    pass\n"


def start_burners(n: int, seconds: float) -> list[subprocess.Popen]:
    """``n`` busy-loop processes that end by themselves after ``seconds`` s (monotonic)."""
    return [subprocess.Popen([sys.executable, "-c", _BURN.format(s=float(seconds))]) for _ in range(n)]


def stop_burners(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)


def one_demo(speed: str, burners: int, burn_s: float, timeout_s: float = 240.0) -> dict:
    procs = start_burners(burners, burn_s) if burners else []
    try:
        time.sleep(0.5 if burners else 0.0)  # the burners are spinning before the demo starts
        load0 = os.getloadavg()[0]
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.monotonic()
            run = subprocess.run([sys.executable, "-m", "cli", "demo", "--speed", speed, "--json",
                                  "--no-report", "--log-dir", tmp], capture_output=True, text=True,
                                 timeout=timeout_s, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg"))
            wall = time.monotonic() - t0
        load1 = os.getloadavg()[0]
    finally:
        stop_burners(procs)
    out = json.loads(run.stdout) if run.stdout.strip() else {}
    decisions = {a: (o.get("decision") or {}).get("decision") for a, o in out.get("axes", {}).items()}
    ok = run.returncode == 0 and out.get("state") == "done" and decisions and all(
        d in ("kept", "reverted") for d in decisions.values())
    return {"speed": speed, "burners": burners, "ok": bool(ok), "wall_s": wall, "load_avg_1min": max(load0, load1),
            "source": "log" if "data source: log" in run.stderr else "telemetry",
            "decisions": decisions, "error": None if ok else (out.get("abort_reason") or (run.stderr.strip().splitlines() or ["?"])[-1])}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one loaded run at --speed 10 only")
    parser.add_argument("--burners", type=int, default=2, help="CPU-burning processes (default 2, the core count here)")
    parser.add_argument("--burn-s", type=float, default=120.0, help="burner lifetime, s (default 120)")
    parser.add_argument("--repeat", type=int, default=1, help="loaded runs per speed (default 1)")
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default bench/results/demo_load.json)")
    args = parser.parse_args(argv)
    if args.burners < 0 or args.repeat < 1 or not args.burn_s > 0:
        parser.error("--burners must be >= 0, --repeat >= 1, --burn-s > 0")
    runs = []
    plan = [("10", args.burners)] if args.quick else [("10", 0)] + [(s, args.burners) for s in ("10", "max")
                                                                    for _ in range(args.repeat)]
    for speed, n in plan:
        print(f"  demo --speed {speed} with {n} burners ...", file=sys.stderr, flush=True)
        r = one_demo(speed, n, args.burn_s)
        r["label"] = f"--speed {speed}, {n} burners"
        r["outcome"] = "ok " + "/".join(f"{a[0]}:{d}" for a, d in r["decisions"].items()) if r["ok"] else f"FAILED: {r['error']}"
        runs.append(r)
    print_table(runs, [("label", "run", ""), ("outcome", "outcome", ""), ("source", "data", ""),
                       ("wall_s", "wall s", ".2f"), ("load_avg_1min", "load", ".1f")])
    loaded = [r for r in runs if r["burners"]]
    print(f"loaded demos passed: {sum(r['ok'] for r in loaded)}/{len(loaded)}")
    path = write_json("demo_load", {"runs": runs, "quick": args.quick, "burners": args.burners}, args.out)
    print(f"written {path}")
    return 0 if all(r["ok"] for r in loaded) else 1


if __name__ == "__main__":
    sys.exit(main())
