"""Tune time: full 3-axis tunes of the Hover SITL with ``mavtune tune``, vehicle and wall seconds, messages.

    python -m bench.tune_time [--quick] [--repeat 3] [--out bench/results/tune_time.json]

Each run starts ``python -m sitl --link udpin:127.0.0.1:0 --speed S --log-dir TMP`` as a process
(it logs on board and serves the log: the assistant identifies from the downloaded test
windows; ``--no-log`` runs, labelled "telemetry", show the 100 Hz telemetry fallback),
puts a counting UDP relay on loopback between it and the assistant (MAVLink messages and bytes
counted each way by walking the frames of every datagram), and runs ``mavtune tune --yes --json``
(``python -m cli``, all defaults: settling 3 s, T auto, axes tested at once, verify
re-test included). Reported per run: the assistant's vehicle seconds (first to last telemetry),
vehicle seconds inside step tests, wall seconds, the SITL's own vehicle time from its stop
summary, the bytes the vehicle sent per vehicle second (what a telemetry radio would carry at
``--speed 1``; a 57600-baud radio carries under 6 kB/s) and per wall second, the LOG_DATA
share of them, and the log-download wall time (from the assistant's own progress lines:
"log download" to the next phase); per axis from single-axis tunes (``--axes roll`` ...). At
--speed max (medians of ``--repeat`` runs) and at --speed 1 (one run; skipped with --quick).

For scale (figures, not tests): docs/architecture.md's target is <= 30 s of vehicle time with the
verification re-test and < 10 s wall at max speed; PX4's autotune documents about 40 s;
ArduCopter's AUTOTUNE needed about 430 s simulated for three axes (issue 6).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench._common import ROOT, CountingRelay, print_table, write_json

TARGET_VEHICLE_S = 30.0
TARGET_WALL_MAX_S = 10.0
PX4_S = 40.0
ARDUCOPTER_S = 430.0


def _sitl_summary(stderr_text: str) -> dict:
    lines = [x for x in stderr_text.splitlines() if x.startswith('{"event": "stopped"')]
    return json.loads(lines[-1]) if lines else {}


TARGET_BYTES_PER_S = 5000.0  # what a 57600-baud telemetry radio carries, with margin
LOG_DATA_ID = 120


def _download_wall_s(stderr_text: str) -> float:
    """Wall seconds between each "log download" progress line and the next line, summed."""
    import re

    stamps = [(float(m.group(1)), "log download" in line) for line in stderr_text.splitlines()
              if (m := re.match(r"mavtune \[\s*([0-9.]+) s\]", line))]
    return sum(b[0] - a[0] for a, b in zip(stamps, stamps[1:]) if a[1])


def one_tune(speed: str, axes: str = "roll,pitch,yaw", *, sequential: bool = False, relay: bool = True,
             seed: int = 0, timeout_s: float = 300.0, onboard_log: bool = True) -> dict:
    """One ``mavtune tune`` of a fresh SITL; returns timings, message and byte counts and the outcome."""
    from sitl.process import SitlProcess

    with tempfile.TemporaryDirectory() as tmp:
        log_args = ["--log-dir", str(Path(tmp) / "sitl")] if onboard_log else ["--no-log"]
        return _one_tune(SitlProcess(["--speed", speed, *log_args, "--seed", str(seed)]), tmp, speed, axes,
                         sequential=sequential, relay=relay, timeout_s=timeout_s)


def _one_tune(sitl, tmp: str, speed: str, axes: str, *, sequential: bool, relay: bool, timeout_s: float) -> dict:
    with sitl as sim:
        rel = CountingRelay(("127.0.0.1", sim.port), lifetime=timeout_s + 30) if relay else None
        port = rel.client_port if rel else sim.port
        cmd = [sys.executable, "-m", "cli", "tune", "--connect", f"udpout:127.0.0.1:{port}", "--yes", "--json",
               "--no-report", "--log-dir", tmp, "--axes", axes, "--timeout", str(timeout_s)]
        if sequential:
            cmd.append("--sequential")
        t0 = time.monotonic()
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s + 60, cwd=ROOT,
                             env=dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg"))
        wall_process = time.monotonic() - t0
        counts = rel.close() if rel else None
        by_id = rel.by_id if rel else None
        sim.stop()
        summary = _sitl_summary(sim.stderr_text)
    if run.returncode != 0 or not run.stdout.strip():
        return {"speed": speed, "axes": axes, "ok": False, "error": (run.stderr.strip().splitlines() or ["?"])[-1],
                "wall_process_s": wall_process}
    source = "log" if "data source: log" in run.stderr else "telemetry"
    down_bytes = counts["down"]["bytes"] if counts else None
    vehicle_total = summary.get("vehicle_time_s")
    out = json.loads(run.stdout)
    from pymavlink.dialects.v20 import ardupilotmega as mav

    def names(table):
        return {mav.mavlink_map[i].msgname if i in mav.mavlink_map else str(i): n
                for i, n in sorted(table.items(), key=lambda kv: -kv[1])}

    return {
        "speed": speed, "axes": axes, "sequential": sequential,
        "ok": out.get("state") == "done" and all(_decided(o.get("decision") or {}) for o in out.get("axes", {}).values()),
        "state": out.get("state"), "abort_reason": out.get("abort_reason"),
        "vehicle_s": out.get("vehicle_s"), "vehicle_test_s": out.get("vehicle_test_s"),
        "wall_s": out.get("wall_s"), "wall_process_s": wall_process,
        "sitl_vehicle_s": summary.get("vehicle_time_s"), "sitl_rtf": summary.get("real_time_factor"),
        "sitl_received": summary.get("received"),
        "messages_up": counts["up"]["messages"] if counts else None,
        "messages_down": counts["down"]["messages"] if counts else None,
        "datagrams_up": counts["up"]["datagrams"] if counts else None,
        "datagrams_down": counts["down"]["datagrams"] if counts else None,
        "source": source,
        "bytes_down": down_bytes,
        "bytes_up": counts["up"]["bytes"] if counts else None,
        "bytes_per_vehicle_s": down_bytes / vehicle_total if down_bytes and vehicle_total else None,
        "bytes_per_wall_s": down_bytes / out["wall_s"] if down_bytes and out.get("wall_s") else None,
        "log_data_msgs": by_id["down"].get(LOG_DATA_ID, 0) if by_id else None,
        "download_wall_s": _download_wall_s(run.stderr),
        "by_type_up": names(by_id["up"]) if by_id else None,
        "by_type_down": dict(list(names(by_id["down"]).items())[:8]) if by_id else None,
        "decisions": {a: (o.get("decision") or {}).get("decision") for a, o in out.get("axes", {}).items()},
        "decision_reasons": {a: (o.get("decision") or {}).get("reason") for a, o in out.get("axes", {}).items()},
    }


def _decided(decision: dict) -> bool:
    """An axis the session finished: kept, reverted, or skipped because its design predicts no gain."""
    return decision.get("decision") in ("kept", "reverted") or (
        decision.get("decision") == "skipped" and "predicts no improvement" in (decision.get("reason") or ""))


def _median(runs: list[dict], key: str):
    vals = [r[key] for r in runs if r.get("ok") and isinstance(r.get(key), (int, float))]
    return statistics.median(vals) if vals else None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one 3-axis tune at the fast speed and one at max (smoke test)")
    parser.add_argument("--repeat", type=int, default=3, help="3-axis tunes per speed (default 3)")
    parser.add_argument("--axes", default="roll,pitch,yaw",
                        help="the axes of the per-speed tunes (default roll,pitch,yaw; the test suite's smoke run: roll)")
    parser.add_argument("--fast", default="10", help="the fast speed the per-axis runs use (default 10: see README)")
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default bench/results/tune_time.json)")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    runs: list[dict] = []

    def run(label: str, **kw) -> dict:
        print(f"  {label} ...", file=sys.stderr, flush=True)
        r = one_tune(**kw)
        r["label"] = label
        runs.append(r)
        return r

    repeat = 1 if args.quick else args.repeat
    fast = args.fast
    which = "3 axes" if args.axes == "roll,pitch,yaw" else args.axes
    full_fast = [run(f"{which}, --speed {fast} #{i + 1}", speed=fast, seed=i, axes=args.axes) for i in range(repeat)]
    full_max = [run(f"{which}, --speed max #{i + 1}", speed="max", seed=i, axes=args.axes) for i in range(repeat)]
    if not args.quick:
        run(f"3 axes, --speed {fast}, telemetry (--no-log)", speed=fast, onboard_log=False)
        run(f"3 axes, --speed {fast}, no relay", speed=fast, relay=False)
        run(f"3 axes sequential, --speed {fast}", speed=fast, sequential=True)
        for axis in ("roll", "pitch", "yaw"):
            run(f"{axis} only, --speed {fast}", speed=fast, axes=axis)
        run("3 axes, real time (--speed 1)", speed="1")
    for r in runs:
        r["outcome"] = r.get("error") or ("/".join(f"{a[0]}:{d}" for a, d in r["decisions"].items())
                                          + (f" ({r['abort_reason']})" if r.get("abort_reason") else ""))
    print_table(runs, [("label", "run", ""), ("outcome", "outcome", ""), ("vehicle_s", "vehicle s", ".1f"),
                       ("vehicle_test_s", "in tests s", ".1f"), ("sitl_vehicle_s", "sitl s", ".1f"),
                       ("wall_s", "wall s", ".2f"), ("wall_process_s", "wall incl. start s", ".2f"),
                       ("messages_up", "msgs up", "d"), ("messages_down", "msgs down", "d"),
                       ("source", "data", ""), ("bytes_per_vehicle_s", "B/vehicle s", ".0f"),
                       ("bytes_per_wall_s", "B/wall s", ".0f"), ("log_data_msgs", "LOG_DATA", "d"),
                       ("download_wall_s", "download s", ".2f")])
    keys = ("vehicle_s", "vehicle_test_s", "wall_s", "wall_process_s", "messages_up", "messages_down",
            "bytes_per_vehicle_s", "bytes_per_wall_s", "download_wall_s", "bytes_down")
    summary = {
        "fast_speed": fast,
        "fast_3axis": {k: _median(full_fast, k) for k in keys},
        "fast_3axis_ok": f"{sum(r['ok'] for r in full_fast)}/{len(full_fast)}",
        "max_speed_3axis": {k: _median(full_max, k) for k in keys},
        "max_speed_3axis_ok": f"{sum(r['ok'] for r in full_max)}/{len(full_max)}",
        "real_time_3axis": next(({k: r.get(k) for k in keys} for r in runs if r["speed"] == "1" and r.get("ok")), None),
        "runs_ok": sum(r.get("ok", False) for r in runs), "runs": len(runs),
        "targets": {"vehicle_s": TARGET_VEHICLE_S, "wall_max_speed_s": TARGET_WALL_MAX_S,
                    "px4_autotune_s": PX4_S, "arducopter_autotune_sitl_s": ARDUCOPTER_S},
    }
    m = summary["fast_3axis"]
    summary["targets"]["bytes_per_vehicle_s"] = TARGET_BYTES_PER_S
    mx = summary["max_speed_3axis"]
    print(f"--speed max: {summary['max_speed_3axis_ok']} complete tunes (every axis kept or reverted)"
          + (f", wall {mx['wall_s']:.2f} s (median), log download {mx['download_wall_s']:.2f} s wall"
             if mx["wall_s"] is not None else ""))
    if m["bytes_per_vehicle_s"] is not None:
        print(f"vehicle -> assistant at --speed {fast}: {m['bytes_per_vehicle_s']:.0f} B per vehicle second averaged over "
              f"the tune (target < {TARGET_BYTES_PER_S:g}: {'met' if m['bytes_per_vehicle_s'] < TARGET_BYTES_PER_S else 'MISSED'}), "
              f"{m['bytes_down']:.0f} B in all; log download {m['download_wall_s']:.2f} s wall")
    if m["vehicle_s"] is not None:
        print(f"3-axis tune at --speed {fast} (median of {len(full_fast)}): {m['vehicle_s']:.1f} s vehicle "
              f"of which {m['vehicle_test_s']:.1f} s in step tests incl. the re-test (target <= {TARGET_VEHICLE_S:g} s: "
              f"{'met' if m['vehicle_test_s'] <= TARGET_VEHICLE_S else 'MISSED'}; the rest is the simulator running "
              f"on while the assistant identifies, designs and pushes), {m['wall_s']:.2f} s wall "
              f"(target < {TARGET_WALL_MAX_S:g} s at max speed: {'met' if m['wall_s'] < TARGET_WALL_MAX_S else 'MISSED'}); "
              f"PX4 autotune ~{PX4_S:g} s, ArduCopter AUTOTUNE ~{ARDUCOPTER_S:g} s")
    out = write_json("tune_time", {"runs": runs, "summary": summary, "quick": args.quick}, args.out)
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
