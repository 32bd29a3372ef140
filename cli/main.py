"""The ``mavtune`` command: dispatches to one module per command.

Each ``cli/cmd_*.py`` module has a ``register(subparsers)`` that adds its
command with ``set_defaults(func=...)``; ``func(args)`` returns the exit code.
Heavy imports (cvxpy, pymavlink, matplotlib) stay inside the ``func``s so that
``mavtune --help`` is quick. ``mavtune sitl`` execs the simulator as its own process.
"""

from __future__ import annotations

import os
import sys
import traceback
from typing import Sequence

from cli import cmd_analyze, cmd_demo, cmd_design, cmd_fleet, cmd_identify, cmd_params, cmd_tune
from cli.common import OneLineParser, first_line

# Command modules in the order their commands appear in --help (a missing one is an ImportError).
_COMMANDS = (cmd_design, cmd_identify, cmd_tune, cmd_demo, cmd_analyze, cmd_fleet, cmd_params)


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="mavtune",
        description="MAVLink flight-control tuning assistant (UDE-based 2-DOF PID, LMI robustness trade-off).",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of unexpected errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.add_parser("sitl", help="run the bundled Hover simulator (see `mavtune sitl --help`)", add_help=False)
    for module in _COMMANDS:
        module.register(sub)
    return parser


def _run_sitl(argv: Sequence[str]) -> int:
    # The simulator is its own process: the assistant reaches it only over MAVLink.
    os.environ["MAVTUNE_SITL_PROG"] = "mavtune sitl"  # sitl.runner.PROG_ENV: its --help and errors name this command
    os.execv(sys.executable, [sys.executable, "-m", "sitl", *argv])
    return 0  # not reached


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "sitl":
        return _run_sitl(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        sys.stderr.write("mavtune: interrupted\n")
        return 130
    except (ValueError, OSError, ConnectionError, TimeoutError, RuntimeError) as exc:
        # Project errors subclass these builtins; the message is written for the user.
        if args.debug:
            traceback.print_exc()
        sys.stderr.write(f"mavtune {args.command}: error: {first_line(exc)}\n")
        return 2
    except Exception as exc:  # noqa: BLE001 - last resort: one line, never a traceback unless asked
        if args.debug:
            traceback.print_exc()
        sys.stderr.write(f"mavtune {args.command}: internal error: {type(exc).__name__}: {exc} (rerun with --debug)\n")
        return 3


if __name__ == "__main__":
    sys.exit(main())
