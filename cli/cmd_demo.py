"""``mavtune demo``: start the bundled simulator on a free loopback port and tune it end to end."""

from __future__ import annotations

import argparse
from typing import Any

from cli.common import CliError, add_json_flag, status
from cli.cmd_tune import add_tune_options, run_tune, session_config
from cli.options import positive

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``demo`` to the ``mavtune`` parser."""
    p = subparsers.add_parser("demo", help="start the bundled simulator and tune it end to end",
                              description="Start `mavtune sitl` on a free loopback port, tune all axes, stop it; log and report in logs/.")
    add_tune_options(p, vehicle=False)  # its simulator is the bundled Hover SITL: nothing to choose or fly
    p.add_argument("--speed", default="10", help="simulator speed: 1, K (times real time) or max (default 10)")
    p.add_argument("--seed", type=int, default=0, help="simulator noise seed (default 0)")
    add_json_flag(p)
    p.set_defaults(func=_cmd_demo, connect=None, dry_run=False, yes=True)


def _cmd_demo(args: argparse.Namespace) -> int:
    from assistant.simproc import SimulatorProcess

    session_config(args)  # bad options fail before the simulator starts
    speed = str(args.speed).strip().lower()
    if speed != "max":
        try:
            positive("--speed", float(speed))
        except ValueError:
            raise CliError(f"--speed: {args.speed!r} is not 1, K or max") from None
    sim = SimulatorProcess(speed, log_dir=args.log_dir, extra_args=["--seed", str(args.seed)])
    with sim:
        if not args.json:
            status(f"mavtune demo: simulator up on {sim.links[0]} (speed {speed}), log {sim.log}")
        code = run_tune(args, sim.connect_url, extra={"simulator": {"links": sim.links, "log": sim.log,
                                                                     "speed": speed}})
    if sim.exit_code not in (0, None):
        status(f"mavtune demo: simulator exited with code {sim.exit_code}")
    return code
