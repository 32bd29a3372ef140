"""Speed: design with the T search per axis, identification of 60 s at 100 Hz, SITL real-time factor, PARAM round trip.

    python -m bench.speed [--quick] [--repeat 5] [--out bench/results/speed.json]

Medians of repeated runs (the machine is shared: read medians and ratios). Each figure has a
baseline measured in the same process where one is meaningful, so the ratio carries over to
another machine:

- design ``ude-opt`` (the default) per hover axis, nominal and robust (a +-10 % (b0, L) box), the
  paper's ``T="auto"`` search, against one ``design`` at a fixed T (the evaluation without a search);
- ``mavtune design`` as the user runs it (fresh interpreters, imports included; wall and CPU medians)
  against a bare ``python -c pass`` and against importing the libraries it needs alone, with one run
  split into library imports / mavtune's imports / the design and ``-X importtime`` per package;
- ``fit_axis`` on 60 s of 100 Hz closed-loop data (testkit.closedloop, the generator of bench/identification_accuracy.py), against
  a plain ``numpy.linalg.lstsq`` of the same number of samples and 4 regressors;
- the SITL's own real-time factor at --speed max: headless, with the MCAP log, streaming the
  100 Hz telemetry (bench/sitl_speed.py);
- PARAM_SET -> PARAM_VALUE round trip with the SITL at --speed 1 and max (bench/sitl_speed.py),
  against a bare UDP echo round trip on loopback in this process.

Targets (docs/architecture.md): design < 1 s per axis with the robust check, `mavtune design` < 1.5 s wall,
identification < 0.2 s, SITL >= 100x real time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from bench._common import median_time, print_table, write_json

_HERE = Path(__file__).resolve().parent

AXES = {"roll/pitch": (0.1, 0.12), "yaw": (0.05, 0.12)}  # b0 rad/(V s^2), L s (sitl/param_table.py: yaw b0 is half)


def _wall_cpu(fn, repeat: int) -> dict:
    """Median wall and CPU time of ``fn()`` over ``repeat`` runs after one warm-up (s).

    CPU time (this process) is what a quiet machine's wall clock would be for single-threaded
    work: on the shared machine the wall clock also counts the waits for a core.
    """
    fn()
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return {"median_s": statistics.median(walls), "cpu_median_s": statistics.median(cpus), "min_s": min(walls)}


def design_speed(repeat: int) -> list[dict]:
    from identification import PlantModel
    from tuning import ReferenceModel, design
    from tuning.classic import classic_tunings

    ref = ReferenceModel.from_settling(3.0)
    rows = []
    for axis, (b0, L) in AXES.items():
        model = PlantModel.double_integrator(b0, L)
        box = ((0.9 * b0, 1.1 * b0), (0.9 * L, 1.1 * L))  # a +-10 % (b0, L) box: 4 corners + nominal
        opt = design(model, ref)
        paper = design(model, ref, method="paper", T="auto", tradeoff_points=0)
        fixed = median_time(lambda: design(model, ref, T=paper.T), repeat)
        ude = _wall_cpu(lambda: design(model, ref), repeat)
        robust = _wall_cpu(lambda: design(model, ref, box=box), repeat)
        search = median_time(lambda: design(model, ref, method="paper", T="auto", tradeoff_points=0), repeat)
        classic = median_time(lambda: classic_tunings(model), repeat)
        rows.append({"axis": axis, "load_1min": os.getloadavg()[0], "cores": os.cpu_count(),
                     "T": paper.T, "ude_opt_s": ude["median_s"], "ude_opt_robust_s": robust["median_s"],
                     "ude_opt_cpu_s": ude["cpu_median_s"], "ude_opt_robust_cpu_s": robust["cpu_median_s"],
                     "paper_auto_s": search["median_s"], "fixed_T_s": fixed["median_s"], "classic_s": classic["median_s"],
                     "ratio_ude_to_fixed": ude["median_s"] / fixed["median_s"],
                     "solver_evaluations": opt.optimization["evaluations"],
                     "meets_1s": robust["median_s"] < 1.0, "meets_1s_cpu": robust["cpu_median_s"] < 1.0,
                     "seed": opt.seed, "repeats": repeat})
    return rows


#: ``mavtune design`` for the hover roll axis, as a user types it.
CLI_DESIGN = ["design", "--num", "0.1", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3", "--json"]
#: The libraries that command imports (python-control brings matplotlib.pyplot; cvxpy is for mu_bar).
CLI_LIBRARIES = ("numpy", "scipy.optimize", "scipy.signal", "control", "cvxpy")
_SPLIT = """import json, sys, time
t0 = time.perf_counter()
import {libs}
t1 = time.perf_counter()
from cli.main import main
import tuning, tuning.udeopt
t2 = time.perf_counter()
rc = main({args!r})
t3 = time.perf_counter()
sys.stderr.write(json.dumps({{"libraries_s": t1 - t0, "project_s": t2 - t1, "compute_s": t3 - t2, "rc": rc}}))
"""


def _fresh(cmd: list[str]) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall and CPU time (user + sys) of ``cmd`` in a fresh process, s, and its result."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    run = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=120, cwd=_HERE.parent)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), run


def import_times(stderr: str) -> dict:
    """Cumulative import time (s) per top-level package from ``python -X importtime`` output.

    A package's figure is the time of the imports it triggered first (a module shared with an
    earlier import counts there). ``matplotlib.pyplot`` is given apart: python-control imports it.
    """
    out: dict[str, float] = {}
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = line.split("|", 2)
        if not cum.strip().isdigit():
            continue  # the header line
        depth = (len(name) - len(name.lstrip(" "))) // 2
        name = name.strip()
        if depth == 0:
            top = name.split(".")[0]
            out[top] = out.get(top, 0.0) + int(cum) / 1e6
        if name == "matplotlib.pyplot":
            out["matplotlib.pyplot"] = int(cum) / 1e6
    return out


def cli_design_wall(repeat: int) -> dict:
    """``mavtune design`` as the user runs it: fresh interpreters, imports included (wall clock, s).

    Beside the medians: a bare ``python -c pass``, the libraries' import alone (the floor no
    change to mavtune can go below), one run split into library imports / mavtune's imports /
    the computation, and the ``-X importtime`` figures per package.
    """
    cmd = [sys.executable, "-m", "cli", *CLI_DESIGN]
    libs = ", ".join(CLI_LIBRARIES)
    runs = [_fresh(cmd)[:2] for _ in range(repeat)]
    bare = [_fresh([sys.executable, "-c", "pass"])[0] for _ in range(repeat)]
    floor = [_fresh([sys.executable, "-c", f"import {libs}"])[:2] for _ in range(repeat)]
    splits = []
    for _ in range(repeat):
        r = _fresh([sys.executable, "-c", _SPLIT.format(libs=libs, args=CLI_DESIGN)])[2]
        splits.append(json.loads(r.stderr[r.stderr.rindex("{"):]))
    imports = import_times(_fresh([sys.executable, "-X", "importtime", "-m", "cli", *CLI_DESIGN])[2].stderr)
    wall = statistics.median(w for w, _ in runs)
    return {"wall_median_s": wall, "cpu_median_s": statistics.median(c for _, c in runs), "runs": [w for w, _ in runs],
            "python_startup_s": statistics.median(bare),
            "libraries_import_s": statistics.median(w for w, _ in floor),
            "libraries_import_cpu_s": statistics.median(c for _, c in floor),
            "split": {k: statistics.median(s[k] for s in splits) for k in ("libraries_s", "project_s", "compute_s")},
            "import_times_s": {k: v for k, v in sorted(imports.items(), key=lambda kv: -kv[1]) if v >= 0.005},
            "libraries": list(CLI_LIBRARIES), "meets_1.5s": wall < 1.5, "repeats": repeat}


def identification_speed(repeat: int) -> dict:
    import numpy as np

    from testkit import closedloop as bench_ident  # the identification tests' generator
    from identification import fit_axis

    data = bench_ident.simulate(bench_ident.RIG_B0, bench_ident.RIG_L, t_end=60.0, noise_std=math.radians(0.02),
                                bias=0.2, pid=bench_ident.RIG_PID, seed=0)
    n = len(data.t)
    fit = median_time(lambda: fit_axis(data, "di"), repeat)
    X = np.column_stack([np.ones(n), data.t, data.u, data.y])
    lstsq = median_time(lambda: np.linalg.lstsq(X, data.y, rcond=None), repeat)
    return {"samples": n, "fit_di_s": fit["median_s"], "lstsq_s": lstsq["median_s"],
            "ratio_fit_to_lstsq": fit["median_s"] / lstsq["median_s"], "meets_0.2s": fit["median_s"] < 0.2,
            "repeats": repeat}


def sitl_speed(repeat: int, duration: float) -> dict:
    from bench import sitl_speed as bench_sitl

    out = {}
    for label, fn in (("headless", lambda: bench_sitl.rtf_headless(duration, log=False)),
                      ("with_log", lambda: bench_sitl.rtf_headless(duration, log=True)),
                      # the streaming run must last long enough in wall time for the client to connect: at
                      # speed max 60 vehicle s were 0.4 s of wall clock, and a first run (no bytecode yet) missed it
                      ("streaming_100Hz", lambda: bench_sitl.rtf_streaming_sitl_side(max(5 * duration, 300.0)))):
        vals = [fn() for _ in range(repeat)]
        out[label] = {"rtf_median": statistics.median(vals), "rtf_min": min(vals), "runs": vals}
    out["duration_vehicle_s"] = duration
    out["meets_100x"] = out["headless"]["rtf_median"] >= 100.0
    return out


def _udp_echo_ms(n: int) -> float:
    """Median round trip of a 30-byte datagram to an echo thread on 127.0.0.1, ms."""
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(0.5)
    stop = threading.Event()

    def echo():
        while not stop.is_set():
            try:
                data, addr = server.recvfrom(2048)
            except socket.timeout:
                continue
            server.sendto(data, addr)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.settimeout(1.0)
    lat = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            client.sendto(b"x" * 30, server.getsockname())
            client.recvfrom(2048)
            lat.append((time.perf_counter() - t0) * 1000.0)
    finally:
        stop.set()
        th.join(2.0)
        client.close()
        server.close()
    return statistics.median(lat)


def param_speed(n: int) -> dict:
    from bench import sitl_speed as bench_sitl

    echo = _udp_echo_ms(n)
    out = {"udp_echo_median_ms": echo}
    for speed in ("1", "max"):
        r = bench_sitl.param_round_trip(speed, n)
        r["ratio_to_udp_echo"] = r["median_ms"] / echo
        out[f"speed_{speed}"] = r
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat, short SITL runs (smoke test)")
    parser.add_argument("--repeat", type=int, default=5, help="timing repeats (default 5; SITL runs: 3)")
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default bench/results/speed.json)")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    rep = 1 if args.quick else args.repeat
    print("  design ...", file=sys.stderr, flush=True)
    des = design_speed(rep)
    print("  mavtune design (fresh processes) ...", file=sys.stderr, flush=True)
    cli = cli_design_wall(rep if args.quick else 5)
    print("  identification ...", file=sys.stderr, flush=True)
    ident = identification_speed(rep if args.quick else 3 * rep)
    print("  sitl ...", file=sys.stderr, flush=True)
    sitl = sitl_speed(1 if args.quick else 3, 3.0 if args.quick else 60.0)
    print("  params ...", file=sys.stderr, flush=True)
    params = param_speed(20 if args.quick else 200)

    rows = [{"what": f"design ude-opt, {d['axis']} (nominal / robust 4 corners [CPU]; paper T=auto)",
             "value": f"{1000 * d['ude_opt_s']:.0f} / {1000 * d['ude_opt_robust_s']:.0f} ms "
                      f"[{1000 * d['ude_opt_cpu_s']:.0f} / {1000 * d['ude_opt_robust_cpu_s']:.0f}]; {1000 * d['paper_auto_s']:.0f} ms",
             "baseline": f"fixed T {1000 * d['fixed_T_s']:.0f} ms", "ratio": f"{d['ratio_ude_to_fixed']:.1f}x",
             "target": "< 1 s robust " + ("met" if d["meets_1s"] else "MISSED")
             + f" (CPU {'met' if d['meets_1s_cpu'] else 'MISSED'}; load {d['load_1min']:.1f} on {d['cores']} cores)"}
            for d in des]
    rows.append({"what": f"`mavtune design` wall clock [CPU], hover axis, fresh process (median of {cli['repeats']})",
                 "value": f"{cli['wall_median_s']:.2f} s [{cli['cpu_median_s']:.2f}]",
                 "baseline": f"python startup {cli['python_startup_s']:.2f} s; importing {', '.join(cli['libraries'])} "
                             f"alone {cli['libraries_import_s']:.2f} s [{cli['libraries_import_cpu_s']:.2f}]",
                 "ratio": f"{cli['wall_median_s'] / cli['libraries_import_s']:.2f}x",
                 "target": "< 1.5 s " + ("met" if cli["meets_1.5s"] else "MISSED")})
    sp, it = cli["split"], cli["import_times_s"]
    rows.append({"what": "`mavtune design` split (fresh process): library imports / mavtune imports / computation",
                 "value": f"{sp['libraries_s']:.2f} / {sp['project_s']:.2f} / {sp['compute_s']:.2f} s",
                 "baseline": "-X importtime: " + ", ".join(f"{k} {v:.2f}" for k, v in list(it.items())[:6]) + " s",
                 "ratio": "-", "target": "-"})
    rows.append({"what": f"identification di, {ident['samples']} samples (60 s at 100 Hz)",
                 "value": f"{1000 * ident['fit_di_s']:.0f} ms", "baseline": f"lstsq {1000 * ident['lstsq_s']:.2f} ms",
                 "ratio": f"{ident['ratio_fit_to_lstsq']:.0f}x",
                 "target": "< 0.2 s " + ("met" if ident["meets_0.2s"] else "MISSED")})
    for k in ("headless", "with_log", "streaming_100Hz"):
        rows.append({"what": f"SITL real-time factor, {k}", "value": f"{sitl[k]['rtf_median']:.0f}x", "baseline": "-",
                     "ratio": "-", "target": (">= 100x " + ("met" if sitl[k]["rtf_median"] >= 100 else "MISSED"))
                     if k == "headless" else "-"})
    for sp in ("1", "max"):
        r = params[f"speed_{sp}"]
        rows.append({"what": f"PARAM_SET round trip, --speed {sp} (median / p90)",
                     "value": f"{r['median_ms']:.2f} / {r['p90_ms']:.2f} ms",
                     "baseline": f"UDP echo {params['udp_echo_median_ms']:.3f} ms", "ratio": f"{r['ratio_to_udp_echo']:.0f}x",
                     "target": f"{r['answered']}/{r['sent']} answered"})
    print_table(rows, [("what", "what", ""), ("value", "median", ""), ("baseline", "baseline (same process)", ""),
                       ("ratio", "ratio", ""), ("target", "target", "")])
    out = write_json("speed", {"design": des, "cli_design": cli, "identification": ident, "sitl": sitl, "params": params,
                               "quick": args.quick}, args.out)
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
