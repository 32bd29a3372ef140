"""Record the example on-board log ``logs/example-hover.mcap``.

``python -m sitl.example [PATH] [--seed N]``: 10 s of vehicle time on the default
gains, armed at 0 s, a roll set-point step of 5 deg at 1 s, a pitch step of
-5 deg at 2 s, a -2 V roll disturbance step from 5 s to the end. The vehicle is
driven in process through the same calls the MAVLink server makes, so the log
is what ``python -m sitl`` would write for the same commands, step for step.
"""

from __future__ import annotations

import argparse
import math
import sys

from sitl.mcaplog import McapLog
from sitl.vehicle import Vehicle

DURATION = 10.0


def record(path, seed: int = 0) -> int:
    """Write the example log to ``path``; returns the number of control steps."""
    v = Vehicle(seed=seed)
    steps = int(round(DURATION / v.dt))

    def arm(log) -> None:
        v.arm(True)
        log.event(v.time, "example", "armed")

    def roll_step(log) -> None:
        v.set_setpoint(math.radians(5), 0.0, 0.0)
        log.event(v.time, "example", "roll step 5 deg")

    def pitch_step(log) -> None:
        v.set_setpoint(math.radians(5), math.radians(-5), 0.0)
        log.event(v.time, "example", "pitch step -5 deg")

    def disturb(log) -> None:
        v.set_disturbance(0, -2.0)
        log.disturbance(v.time, 1, -2.0)

    schedule = {0: arm, 100: roll_step, 200: pitch_step, 500: disturb}
    with McapLog(path) as log:
        log.event(0.0, "example", f"sitl.example seed={seed}")
        for k in range(steps):
            if k in schedule:
                schedule[k](log)
            s = v.physics.state
            truth = (s.roll, s.pitch, s.yaw)
            sample = v.step()
            log.step(sample, v.setpoint, truth=truth)
    return steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.example", description=__doc__.splitlines()[0])
    p.add_argument("path", nargs="?", default="logs/example-hover.mcap")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    steps = record(args.path, args.seed)
    sys.stderr.write(f"wrote {args.path}: {steps} control steps\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
