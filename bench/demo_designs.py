"""``mavtune demo`` with each design: what a user gets on the bundled vehicle, measured.

    python -m bench.demo_designs [--quick] [--speed 10] [--out bench/results/demo_designs.json]

Runs ``mavtune demo --json --no-report`` (the SITL as a real process, loopback MAVLink)
once per design setting, the same simulator seed each time, and prints per axis the kept
IAE_d (rad·s/V, measured on the vehicle after the push) and the effort's total variation
during the hold (``TV_hold``, V/s: the measured noise), with the design's Ms on the
identified model. The baseline is the paper's own design (``--method paper``), pushed with
``--force`` because its Ms (about 2.3) is above the gate's default 1.4; the ratios are
against it, run in the same process. ``--quick``: the default design and the baseline only.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bench._common import ROOT, print_table, write_json

AXES = ("roll", "pitch", "yaw")
BASELINE = ("paper (Ms ~2.3, forced)", ["--method", "paper", "--force"])
SETTINGS = [
    ("ude-opt default (Ms 1.4, robust)", []),
    ("ude-opt Ms 2.0, robust", ["--ms-max", "2.0"]),
    ("ude-opt Ms 2.0, noise 0.8 V, robust", ["--ms-max", "2.0", "--noise-max", "0.8"]),
]
_WALL_LIMIT_S = 600.0  # one demo run; it takes 10-40 s on this machine


def run_demo(extra: list[str], speed: str) -> dict:
    """One ``mavtune demo --json`` run; its JSON object (``RuntimeError`` with stderr's tail if it failed)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "cli.main", "demo", "--json", "--no-report", "--log-dir", tmp,
               "--speed", speed, "--seed", "0", *extra]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=_WALL_LIMIT_S)
    if proc.returncode != 0 or not proc.stdout.strip():
        raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}: {proc.stderr.strip()[-400:]}")
    return json.loads(proc.stdout)


def axis_figures(result: dict, axis: str) -> dict:
    a = result["axes"].get(axis, {})
    decision = a.get("decision") or {}
    after = a.get("after") or {}
    design = a.get("design") or {}
    kept = decision.get("decision") == "kept"
    return {"decision": decision.get("decision"), "IAE_d": after.get("IAE_d") if kept else None,
            "TV_hold": after.get("TV_hold") if kept else None, "Ms": design.get("Ms"),
            "before_IAE_d": (a.get("before") or {}).get("IAE_d"), "reason": decision.get("reason")}


def _ratio(x: float | None, base: float | None) -> float | None:
    return x / base if x is not None and base else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the default design and the baseline only")
    ap.add_argument("--speed", default="10", help="simulator speed (default 10)")
    ap.add_argument("--out", type=Path, default=None, help="default bench/results/demo_designs.json")
    args = ap.parse_args(argv)

    runs = [BASELINE, *(SETTINGS[:1] if args.quick else SETTINGS)]
    figures: dict[str, dict] = {}
    for name, extra in runs:
        print(f"demo: {name} ...", file=sys.stderr, flush=True)
        result = run_demo(extra, args.speed)
        figures[name] = {axis: axis_figures(result, axis) for axis in AXES}

    base = figures[BASELINE[0]]
    rows = []
    for name, per_axis in figures.items():
        for axis in AXES:
            f, b = per_axis[axis], base[axis]
            rows.append({"design": name, "axis": axis, **f, "IAE_d_ratio": _ratio(f["IAE_d"], b["IAE_d"]),
                         "TV_ratio": _ratio(f["TV_hold"], b["TV_hold"])})
    print_table(rows, [("design", "design", ""), ("axis", "axis", ""), ("decision", "decision", ""),
                       ("Ms", "Ms (model)", ".3g"), ("IAE_d", "IAE_d kept", ".4g"), ("IAE_d_ratio", "/ paper", ".2f"),
                       ("TV_hold", "TV_hold V/s", ".3g"), ("TV_ratio", "/ paper", ".2f")])
    path = write_json("demo_designs", {"baseline": BASELINE[0], "speed": args.speed, "rows": rows}, args.out)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
