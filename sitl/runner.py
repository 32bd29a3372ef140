"""The SITL process: command line, clock and main loop.

Physics advances in whole control steps (vehicle time = steps x dt); the clock
only decides *when* in wall time the next step runs (``--speed``), and the
waiting is spent in ``select`` so that incoming MAVLink is served meanwhile.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import time
from pathlib import Path

from contract import read_signing_key

DT = 0.01
MAX_POLL_ROUNDS = 8  # bounded socket reads per control step


PROG_ENV = "MAVTUNE_SITL_PROG"  # set by `mavtune sitl`, which execs this module: its usage names that command


def prog() -> str:
    """How the simulator was invoked, for usage and error lines: ``mavtune sitl`` or ``python -m sitl``."""
    return os.environ.get(PROG_ENV) or "python -m sitl"


class SitlArgumentParser(argparse.ArgumentParser):
    """One-line errors on bad input, exit code 2 (never a traceback)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _number_above_zero(text: str, message: str) -> float:
    """``text`` as a finite float > 0; ``message`` is the error otherwise."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(message) from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(message)
    return value


def parse_speed(text: str) -> float:
    """``1``, ``K`` (> 0) or ``max`` -> speed factor (``math.inf`` for max)."""
    if text == "max":
        return math.inf
    return _number_above_zero(text, f"--speed must be a number > 0 or 'max', got {text!r}")


def _positive_float(text: str) -> float:
    return _number_above_zero(text, f"expected a number > 0, got {text!r}")


def _sysid(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sysid must be an integer 1..255, got {text!r}") from None
    if not 1 <= value <= 255:
        raise argparse.ArgumentTypeError(f"--sysid must be an integer 1..255, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = SitlArgumentParser(prog=prog(), description="Hover SITL: a simulated 3-DOF hover rig that is a MAVLink 2 vehicle.")
    p.add_argument("--link", action="append", metavar="URL", help="udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT "
                   "(repeatable; port 0 = a free one; default udpout:127.0.0.1:14550)")
    p.add_argument("--speed", type=parse_speed, default=1.0, help="1 = real time (default), K = K times real time, max = free-running")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--log-dir", default="logs", help="directory of the on-board MCAP log (default logs/)")
    p.add_argument("--no-log", action="store_true", help="do not write the on-board log")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing: key file (32 raw bytes, 64 hex digits, or a passphrase hashed with SHA-256)")
    p.add_argument("--sysid", type=_sysid, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--duration", type=_positive_float, help="run this many vehicle seconds, then exit")
    p.add_argument("--allow-remote", action="store_true", help="allow udpin/tcpin to bind a non-loopback address (default: 127.0.0.1 only)")
    p.add_argument("--json", action="store_true", help="accepted for CLI uniformity: the ready line and the final summary are always JSON")
    return p


class Stop:
    """Set by SIGINT/SIGTERM; the main loop polls it."""

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame):
        self.requested = True


def run(args) -> int:
    # Heavy imports here so that --help and argument errors are quick.
    from sitl.links import open_link
    from sitl.server import MavlinkServer
    from sitl.vehicle import Vehicle

    key = read_signing_key(args.signing_key) if args.signing_key else None  # contract.signing's format
    vehicle = Vehicle(seed=args.seed, dt=DT)
    log = None
    log_path = None
    if not args.no_log:
        from sitl.mcaplog import McapLog

        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        # The pid keeps two simulators started in the same second apart.
        log_path = Path(args.log_dir) / f"sitl-{stamp}-seed{args.seed}-{os.getpid()}.mcap"
        log = McapLog(log_path)
    server = MavlinkServer(vehicle, sysid=args.sysid, signing_key=key, log=log)
    for url in args.link or ["udpout:127.0.0.1:14550"]:
        server.add_link(open_link(url, server.make_parser, args.allow_remote))
    stop = Stop()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    ready = {"event": "ready", "links": [link.url for link in server.links], "log": str(log_path) if log_path else None}
    sys.stdout.write(json.dumps(ready) + "\n")
    sys.stdout.flush()
    try:
        if log is not None:
            log.__enter__()
            log.event(0.0, "sitl", f"start seed={args.seed} sysid={args.sysid} links={ready['links']}")
        wall0 = time.monotonic()
        steps = _loop(vehicle, server, log, args.speed, args.duration, stop)
        wall = time.monotonic() - wall0
    finally:
        server.log_service.close()
        if log is not None:
            log.close()
        for link in server.links:
            link.close()
    summary = {
        "event": "stopped",
        "vehicle_time_s": round(steps * DT, 6),
        "wall_s": round(wall, 6),
        "real_time_factor": round(steps * DT / wall, 3) if wall > 0 else None,
        **server.counters,
    }
    sys.stderr.write(json.dumps(summary) + "\n")
    return 0


def _poll(server, timeout: float) -> None:
    for _ in range(MAX_POLL_ROUNDS):
        fds = [fd for link in server.links for fd in link.filenos()]  # each round: TCP clients come and go
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout))
        except InterruptedError:
            return
        if not ready:
            return
        ready_fds = set(ready)
        for link in server.links:
            for peer, data in link.poll(ready_fds):
                server.feed(peer, data)
        server.flush()  # replies go out before the next wait
        timeout = 0.0


def _loop(vehicle, server, log, speed: float, duration, stop: Stop) -> int:
    max_steps = None if duration is None else int(round(duration / DT))
    wall0 = time.monotonic()
    steps = 0
    while not stop.requested and (max_steps is None or steps < max_steps):
        if math.isinf(speed):
            _poll(server, 0.0)
        else:
            # Serve the link until this step is due in wall time.
            due = wall0 + steps * DT / speed
            for _ in range(1000):
                remaining = due - time.monotonic()
                if remaining <= 0 or stop.requested:
                    break
                _poll(server, remaining)
        if log is not None:
            s = vehicle.physics.state
            truth = (s.roll, s.pitch, s.yaw)  # at the sample instant, before the step moves it
        sample = vehicle.step()
        server.stream(sample)
        server.flush()
        if log is not None:
            log.step(sample, vehicle.setpoint, truth=truth)
        steps += 1
    return steps


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError) as exc:
        sys.stderr.write(f"{prog()}: error: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}\n")
        return 2
