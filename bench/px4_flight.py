"""One PX4 SIH test flight (roll, pitch, yaw by default): airborne time, ULog download time, identified rate plants.

Starts the PX4 SIH peer ($MAVTUNE_PX4 or <repo>/../shared/peers/px4) at ``--speed``, flies each
axis's test (10 deg attitude step and back; for every axis a CA_ROTORn_CT x1.25 torque step),
lands, downloads the ULog over LOG_REQUEST and fits each axis's rate plant (torque set-point ->
body rate), next to what SIH's physics gives and what the same FOPTD fit of that physics gives, and each
torque step in torque set-point units (from the fitted plant equation) next to SIH's physics.

    python -m bench.px4_flight [--speed 5] [--axes roll,pitch,yaw]

Prints the figures and writes bench/results/px4_flight.json.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from assistant.vehicles.px4.ident import SIH
from assistant.vehicles.px4.peer import Px4NotFound, find_px4
from bench._common import print_table, write_json
from testkit.px4 import fly


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.px4_flight", description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=5.0, help="PX4 speed factor (default 5)")
    ap.add_argument("--axes", default="roll,pitch,yaw", help="axes to fly, comma-separated (default roll,pitch,yaw)")
    ap.add_argument("--out", type=Path, default=None, help="JSON path (default bench/results/px4_flight.json)")
    args = ap.parse_args(argv)
    axes = tuple(a.strip() for a in args.axes.split(",") if a.strip())
    if not axes or any(a not in ("roll", "pitch", "yaw") for a in axes):
        print(f"--axes: give roll, pitch and/or yaw, got {args.axes!r}", file=sys.stderr)
        return 2
    try:
        find_px4()
    except Px4NotFound as exc:
        print(str(exc), file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="mavtune-bench-px4-") as tmp:
        run = fly(Path(tmp), axes, speed=args.speed)
    if run.error is not None or run.download is None:
        print(f"the flight aborted: {run.error}", file=sys.stderr)
        return 1
    size = run.download.entry.size
    print(f"PX4 SIH instance {run.instance}, speed factor {run.speed:g}; hover thrust {run.hover_thrust:.3f}")
    print(f"airborne (take-off command to disarm): {run.airborne_s:.1f} s vehicle time, flight {run.flight_wall_s:.1f} s wall "
          f"({run.airborne_s / run.flight_wall_s:.2f}x)")
    print("phases (vehicle s): " + ", ".join(f"{name} {t:.2f}" for name, t in run.phases))
    for axis, t in run.tests.items():
        print(f"  {axis}: level {t.t0:.2f}, step {t.t_step:.2f}, back {t.t_back:.2f}, torque step "
              f"{t.t_dist if t.t_dist is None else round(t.t_dist, 2)}, off {t.t_off:.2f}, end {t.t_end:.2f}")
    ar = run.armed_read
    print(f"log read while armed (Hold): {ar['bytes']} B of {ar['size']} B listed in {ar['wall_s']:.2f} s wall, ULog magic {ar['ulog_magic']}")
    dl = run.download
    print(f"download after the disarm: {size / 1e6:.2f} MB in {dl.stats.wall_s:.2f} s wall ({dl.rate_mb_s:.2f} MB/s, "
          f"{dl.stats.rounds} rounds, {dl.stats.requests} requests), size settled after {dl.settle_wall_s:.2f} s")
    rows = []
    for axis, fit in run.fits.items():
        exp = run.expected[axis]
        rows.append({"axis": axis, "b0": fit.b0, "b0_lo": fit.b0_ci[0], "b0_hi": fit.b0_ci[1], "a0": fit.a0, "L": fit.L,
                     "r2": fit.fit_r2, "b0_phys": SIH.b0(axis), "b0_phys_fit": exp["b0"], "ratio": fit.b0 / exp["b0"],
                     "L_phys_fit": exp["L"], "a0_phys": SIH.a0(axis), "d_eq": run.d_eq.get(axis),
                     "d_phys": SIH.torque_step(axis, run.tests[axis].disturbance) if axis in run.d_eq else None})
    print_table(rows, [("axis", "axis", ""), ("b0", "b0", ".4g"), ("b0_lo", "b0 95% lo", ".4g"), ("b0_hi", "hi", ".4g"),
                       ("a0", "a0 1/s", ".3g"), ("L", "L s", ".3f"), ("r2", "R2", ".3f"), ("b0_phys", "b0 physics", ".4g"),
                       ("b0_phys_fit", "FOPTD of physics", ".4g"), ("ratio", "fit/physics-fit", ".3f"),
                       ("L_phys_fit", "its L", ".3f"), ("a0_phys", "a0 physics", ".3g"), ("d_eq", "torque step", ".4f"),
                       ("d_phys", "physics", ".4f")])
    print("torque step in torque set-point units: from the fitted plant equation, and SIH's physics (yaw: magnitude)")
    path = write_json("px4_flight", {
        "speed": run.speed, "airborne_s": run.airborne_s, "flight_wall_s": run.flight_wall_s,
        "hover_thrust": run.hover_thrust, "phases": run.phases, "tests": {a: t.to_dict() for a, t in run.tests.items()},
        "armed_read": ar, "download": {"bytes": size, "wall_s": dl.stats.wall_s, "mb_s": dl.rate_mb_s,
                                       "rounds": dl.stats.rounds, "settle_wall_s": dl.settle_wall_s},
        "fits": {a: f.to_dict() for a, f in run.fits.items()}, "expected": run.expected, "d_eq": run.d_eq, "table": rows,
    }, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
