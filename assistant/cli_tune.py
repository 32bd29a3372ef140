"""``mavtune tune | demo | analyze | params``: the assistant's commands.

Heavy imports (pymavlink, numpy, tuning, matplotlib) stay inside the handlers.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import sys
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from assistant.cli_common import CliError, add_json_flag, emit_json, first_line, status

__all__ = ["register", "parse_connect_url", "parse_axes"]

_AXES = ("roll", "pitch", "yaw")
_URL_RE = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:]+):([^:]+)$")


def parse_connect_url(url: str) -> str:
    """Check a connection string before opening it; returns it stripped.

    Accepts ``udpin:``, ``udpout:``, ``udp:``, ``tcp:``, ``tcpin:`` with a host
    and a port, or a serial device path (``/dev/...``, optionally ``,BAUD``).
    """
    url = url.strip()
    m = _URL_RE.match(url)
    if m:
        try:
            port = int(m.group(3))
        except ValueError:
            raise CliError(f"--connect: port {m.group(3)!r} is not a number in {url!r}") from None
        low = 0 if m.group(1) in ("udpin", "tcpin") else 1
        if not low <= port <= 65535:
            raise CliError(f"--connect: port {port} out of range {low}..65535 in {url!r}")
        return url
    device = url.split(",", 1)[0]
    if device.startswith(("/dev/", "COM")) or os.path.exists(device):
        if "," in url and not url.split(",", 1)[1].isdigit():
            raise CliError(f"--connect: baud {url.split(',', 1)[1]!r} is not a number in {url!r}")
        if not os.path.exists(device):
            raise CliError(f"--connect: serial device {device} does not exist")
        return url
    raise CliError(f"--connect: {url!r} is not a connection string (udpin:HOST:PORT, udpout:HOST:PORT, "
                   "tcp:HOST:PORT or a serial device)")


def parse_axes(text: str) -> tuple[str, ...]:
    """``roll,pitch`` -> ``("roll", "pitch")``, checked."""
    axes = tuple(a.strip().lower() for a in text.split(",") if a.strip())
    if not axes:
        raise CliError("--axes: give at least one of roll, pitch, yaw")
    for axis in axes:
        if axis not in _AXES:
            raise CliError(f"--axes: {axis!r} is not one of roll, pitch, yaw")
    if len(set(axes)) != len(axes):
        raise CliError(f"--axes: repeated axis in {text!r}")
    return axes


def _positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise CliError(f"{name}: must be a finite number {'>=' if allow_zero else '>'} 0, got {value}")
    return value


def _parse_T(text: str) -> Any:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise CliError(f"--T: {text!r} is neither 'auto' nor a number") from None
    return _positive("--T", value)


def _stamp() -> str:
    return datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")


# --- shared options -------------------------------------------------------------------
def _add_design_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--settling", type=float, default=3.0, metavar="S", help="set-point settling time, s (default 3)")
    p.add_argument("--delta", type=float, default=1.0, metavar="D", help="H-infinity disturbance rejection level (default 1)")
    p.add_argument("--T", default="auto", metavar="auto|VALUE", help="UDE filter time constant, s, or auto (LMI trade-off; default)")
    p.add_argument("--log-dir", default="logs", metavar="DIR", help="where the log, backup and report go (default logs/)")
    p.add_argument("--no-report", action="store_true", help="do not write the HTML report")


def _add_tune_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--axes", default="roll,pitch,yaw", help="axes to tune, comma-separated (default roll,pitch,yaw)")
    _add_design_options(p)
    p.add_argument("--amplitude-deg", type=float, default=5.0, help="set-point step, deg (default 5)")
    p.add_argument("--disturbance", type=float, default=-2.0, metavar="V", help="disturbance step, V (default -2; 0: none)")
    p.add_argument("--envelope-deg", type=float, default=20.0, help="abort when an angle exceeds this, deg (default 20)")
    p.add_argument("--sequential", action="store_true", help="test the axes one at a time (default: all at once)")
    p.add_argument("--force", action="store_true", help="push designs the gate refuses (unsafe)")
    p.add_argument("--pm-min", type=float, default=30.0, help="minimum phase margin, deg (default 30)")
    p.add_argument("--dm-min", type=float, default=0.02, help="minimum delay margin, s (default 0.02)")
    p.add_argument("--max-prediction-error", type=float, default=0.25,
                   help="keep only if the measured IAE_d is within this fraction of the prediction (default 0.25)")
    p.add_argument("--rate", type=float, default=100.0, help="telemetry rate, Hz (default 100)")
    p.add_argument("--timeout", type=float, default=180.0, help="wall-clock budget of the session, s (default 180)")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="wait for the vehicle's heartbeat, s (default 10)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file (32 raw bytes or 64 hex digits)")
    p.add_argument("--vehicle", choices=("auto", "hover", "arducopter"), default="auto",
                   help="vehicle profile (default auto: from the HEARTBEAT)")
    p.add_argument("--no-fly", action="store_true", help="ArduCopter: the pilot flies; mavtune only commands the tests")


def register(subparsers: Any) -> None:
    """Add ``tune``, ``demo``, ``analyze`` and ``params`` to the ``mavtune`` parser."""
    p = subparsers.add_parser("tune", help="tune a vehicle over MAVLink (test, identify, design, push, verify, re-test)",
                              description="Back up, step-test, identify, design, gate, push, verify, re-test and keep or revert.")
    p.add_argument("--connect", required=True, metavar="URL", help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device")
    _add_tune_options(p)
    p.add_argument("--dry-run", action="store_true", help="test, identify and design, but push nothing")
    p.add_argument("--yes", action="store_true", help="push without asking")
    add_json_flag(p)
    p.set_defaults(func=_cmd_tune)

    p = subparsers.add_parser("demo", help="start the bundled simulator and tune it end to end",
                              description="Start `mavtune sitl` on a free loopback port, tune all axes, stop it; log and report in logs/.")
    _add_tune_options(p)
    p.add_argument("--speed", default="10", help="simulator speed: 1, K (times real time) or max (default 10)")
    p.add_argument("--seed", type=int, default=0, help="simulator noise seed (default 0)")
    add_json_flag(p)
    p.set_defaults(func=_cmd_demo, connect=None, dry_run=False, yes=True)

    p = subparsers.add_parser("analyze", help="identify, propose gains and score the responses of a log (no vehicle)",
                              description="Offline: identify each axis of an MCAP (ours), CSV or tlog, propose gains, score the tests found.")
    p.add_argument("log", metavar="LOG", help="log file (.mcap, .csv, .tlog, .bin)")
    p.add_argument("--axis", default=None, help="one axis only (roll, pitch, yaw); default every axis in the log")
    p.add_argument("--time", default="t", help="CSV time column (default t)")
    p.add_argument("--input", default="u", help="CSV input column (default u)")
    p.add_argument("--output", default="y", help="CSV output column (default y)")
    _add_design_options(p)
    add_json_flag(p)
    p.set_defaults(func=_cmd_analyze)

    p = subparsers.add_parser("params", help="list, get, set, back up or restore the vehicle's parameters",
                              description="Parameter protocol with verified sets; backup/restore cover every HOV_<AX>_* gain.")
    p.add_argument("action", choices=("list", "get", "set", "backup", "restore"))
    p.add_argument("names", nargs="*", metavar="NAME[=VALUE]", help="get: NAME...; set: NAME=VALUE...")
    p.add_argument("--connect", required=True, metavar="URL")
    p.add_argument("--file", metavar="JSON", help="backup file to write (backup) or read (restore)")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="wait for the vehicle's heartbeat, s (default 10)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file")
    add_json_flag(p)
    p.set_defaults(func=_cmd_params)


# --- link ----------------------------------------------------------------------------
def _make_link(args: argparse.Namespace, url: str) -> Any:
    from assistant.link import Link, read_signing_key

    key = None
    if getattr(args, "signing_key", None):
        try:
            key = read_signing_key(args.signing_key)
        except FileNotFoundError:
            raise CliError(f"--signing-key: {args.signing_key} does not exist") from None
        except (OSError, ValueError) as exc:
            raise CliError(f"--signing-key: {exc}") from None
    _positive("--connect-timeout", args.connect_timeout)
    # 5 missed heartbeats (not 3): a loaded 2-core machine can starve the simulator for seconds
    return Link(url, signing_key=key, lost_after=5.0)


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM behaves like Ctrl-C during a tune, so the gains are restored either way."""
    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _design_settings(args: argparse.Namespace) -> Any:
    """``--settling``, ``--delta``, ``--T`` (the options of :func:`_add_design_options`), checked."""
    from assistant.pipeline import DesignSettings

    try:
        return DesignSettings(settling=_positive("--settling", args.settling), delta=_positive("--delta", args.delta),
                              T=_parse_T(args.T))
    except ValueError as exc:
        raise CliError(str(exc)) from None


# --- tune ----------------------------------------------------------------------------
def _session_config(args: argparse.Namespace) -> Any:
    from assistant.evaluation import KeepCriteria
    from assistant.session import GateLimits, SessionConfig
    from assistant.steptest import TestPlan

    axes = parse_axes(args.axes)
    for name in ("settling", "delta", "rate", "timeout"):
        _positive(f"--{name}", getattr(args, name))
    _positive("--amplitude-deg", args.amplitude_deg)
    _positive("--envelope-deg", args.envelope_deg)
    _positive("--pm-min", args.pm_min, allow_zero=True)
    _positive("--dm-min", args.dm_min, allow_zero=True)
    _positive("--max-prediction-error", args.max_prediction_error)
    if not math.isfinite(args.disturbance) or abs(args.disturbance) > 10:
        raise CliError(f"--disturbance: must be within ±10 V, got {args.disturbance}")
    try:
        # Hold each step about twice the settling time: 4/(zeta wn) underestimates the 2 % settling
        # of a critically damped reference, and a step still moving would leak into IAE_d.
        plan = TestPlan(amplitude=math.radians(args.amplitude_deg), disturbance=args.disturbance,
                        envelope=math.radians(args.envelope_deg), hold=2.0 * args.settling,
                        disturb=1.5 * args.settling)
        settings = _design_settings(args)
        config = SessionConfig(axes=axes, plan=plan, concurrent=not args.sequential, dry_run=args.dry_run,
                               force=args.force, limits=GateLimits(pm_min_deg=args.pm_min, dm_min_s=args.dm_min),
                               keep=KeepCriteria(max_prediction_error=args.max_prediction_error), timeout_s=args.timeout)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return config, settings


def _ask(text: str) -> bool:
    if not sys.stdin or not sys.stdin.isatty():
        status(f"mavtune: {text} -> not asked (stdin is not a terminal; use --yes to push)")
        return False
    sys.stderr.write(f"mavtune: {text} [y/N] ")
    sys.stderr.flush()
    return sys.stdin.readline().strip().lower() in ("y", "yes")


def _run_tune(args: argparse.Namespace, url: str, *, extra: dict[str, Any]) -> int:
    from assistant.pipeline import DefaultPipeline
    from assistant.session import TuneAborted, TuneSession
    from assistant.vehicle import MavlinkVehicle

    config, settings = _session_config(args)
    link = _make_link(args, url)
    log_dir = Path(args.log_dir)
    stamp = _stamp()
    log_path = log_dir / f"mavtune-{stamp}.mcap"
    backup_path = log_dir / f"backup-{stamp}.json"
    progress = _Progress()
    if _vehicle_kind(args, link) == "arducopter":  # ArduCopter specifics live in its profile
        from assistant.profiles.arducopter import cli_session

        vehicle, pipeline, config = cli_session(link, args, config, backup_path, on_phase=progress.sub)
        args.no_report = True  # the HTML report knows the hover pipeline only
    else:
        vehicle = MavlinkVehicle(link, backup_path, log_path=log_path, rate_hz=args.rate,
                                 connect_timeout=args.connect_timeout, on_phase=progress.sub)
        pipeline = DefaultPipeline(settings)
    session = TuneSession(vehicle, pipeline.as_pipeline(), config, confirm=None if args.yes else _ask,
                          on_phase=progress.phase)
    wall0 = time.monotonic()
    aborted: Exception | None = None
    result = None
    try:
        with _sigterm_as_interrupt():
            try:
                result = session.run()
            except TuneAborted as exc:
                aborted, result = exc, exc.result
            finally:
                vehicle_t = vehicle.telemetry.vehicle_time if vehicle.telemetry else None
                t_first = vehicle.telemetry.first_time if vehicle.telemetry else None
                vehicle.close()
    except KeyboardInterrupt:
        raise  # a second Ctrl-C while closing: cli.py reports it
    if result is None or (aborted is not None and result.state.value == "aborted" and not result.phases[1:]):
        # failed before anything happened (no vehicle, bad key): one line, nothing on stdout
        cause = aborted.__cause__ if aborted is not None and aborted.__cause__ is not None else aborted
        raise _as_cli_error(cause)
    out = result.to_dict()
    out.update(command=args.command, connect=url, log=str(log_path), backup=str(backup_path),
               wall_s=time.monotonic() - wall0,
               vehicle_s=(vehicle_t - t_first) if vehicle_t is not None and t_first is not None else None,
               vehicle_test_s=vehicle.test_vehicle_s, **extra)
    if hasattr(vehicle, "flight_s"):
        out.update(vehicle_profile="arducopter", flight_s=vehicle.flight_s, tests_s=vehicle.tests_s,
                   close_problems=vehicle.close_problems)
    if not args.no_report:
        try:
            from assistant.report import write_tune_report

            out["report"] = str(write_tune_report(log_dir / f"report-{stamp}.html", result, pipeline, out))
        except (OSError, ValueError, RuntimeError) as exc:
            status(f"mavtune {args.command}: report not written: {exc}")
    if args.json:
        emit_json(out)
    else:
        _print_summary(out)
    if aborted is not None:
        status(f"mavtune {args.command}: error: {aborted}")
        return 1
    return 0


def _vehicle_kind(args: argparse.Namespace, link: Any) -> str:
    """``--vehicle``, or from the first HEARTBEAT (the link is left open for the session)."""
    kind = getattr(args, "vehicle", "hover") or "hover"
    if kind != "auto":
        return kind
    from assistant.link import LinkError, LinkTimeoutError
    from assistant.profiles.arducopter import is_arducopter

    try:
        link.open()
        link.wait_vehicle(args.connect_timeout)
        hb = link.wait("HEARTBEAT", timeout=3.0)
    except (LinkError, LinkTimeoutError):
        return "hover"  # the session reports the failure to connect as before
    return "arducopter" if is_arducopter(hb) else "hover"


def _as_cli_error(exc: BaseException | None) -> Exception:
    if isinstance(exc, KeyboardInterrupt):
        return CliError("interrupted before any change; nothing to restore")
    if exc is None:
        return CliError("tune failed")
    return CliError(first_line(exc))


class _Progress:
    """Phase lines on stderr, from the first phase after connecting (errors before stay one line)."""

    def __init__(self) -> None:
        self._axes = ""
        self._live = False
        self._t0 = time.monotonic()

    def phase(self, phase: Any, axes: str) -> None:
        name = getattr(phase, "value", str(phase))
        if name == "connect":
            return
        self._live = True
        self._axes = axes
        status(f"mavtune [{time.monotonic() - self._t0:6.2f} s] {axes or '-'}: {name}")

    def sub(self, text: str) -> None:
        if self._live:
            status(f"mavtune [{time.monotonic() - self._t0:6.2f} s] {self._axes}:   {text}")


def _fmt(value: Any, spec: str = ".4g") -> str:
    return "-" if value is None else format(value, spec)


def _print_summary(out: dict[str, Any]) -> None:
    lines = [f"mavtune {out['command']}: {out['state']}  (vehicle time in tests {_fmt(out.get('vehicle_test_s'), '.1f')} s "
             f"of {_fmt(out.get('vehicle_s'), '.1f')} s, wall {_fmt(out.get('wall_s'), '.1f')} s)",
             f"{'axis':6} {'decision':9} {'b0':>8} {'L':>6} {'T':>6} {'Kp':>8} {'Ti':>6} {'Td':>6} "
             f"{'IAE_d before':>12} {'after':>8} {'predicted':>9}"]
    for axis, o in out["axes"].items():
        model, design = o.get("model") or {}, o.get("design") or {}
        before, after, pred = o.get("before") or {}, o.get("after") or {}, o.get("predicted") or {}
        decision = (o.get("decision") or {}).get("decision", "-")
        lines.append(f"{axis:6} {decision:9} {_fmt(model.get('b0')):>8} {_fmt(model.get('L'), '.3f'):>6} "
                     f"{_fmt(design.get('T'), '.3f'):>6} {_fmt(design.get('Kp')):>8} {_fmt(design.get('Ti'), '.3f'):>6} "
                     f"{_fmt(design.get('Td'), '.3f'):>6} {_fmt(before.get('IAE_d')):>12} {_fmt(after.get('IAE_d')):>8} "
                     f"{_fmt(pred.get('IAE_d')):>9}")
        reason = (o.get("decision") or {}).get("reason")
        if reason:
            lines.append(f"       {reason}")
    for key in ("log", "backup", "report"):
        if out.get(key):
            lines.append(f"{key}: {out[key]}")
    sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()


def _cmd_tune(args: argparse.Namespace) -> int:
    url = parse_connect_url(args.connect)
    return _run_tune(args, url, extra={})


def _cmd_demo(args: argparse.Namespace) -> int:
    from assistant.simproc import SimulatorProcess

    _session_config(args)  # bad options fail before the simulator starts
    speed = str(args.speed).strip().lower()
    if speed != "max":
        try:
            _positive("--speed", float(speed))
        except ValueError:
            raise CliError(f"--speed: {args.speed!r} is not 1, K or max") from None
    sim = SimulatorProcess(speed, log_dir=args.log_dir, extra_args=["--seed", str(args.seed)])
    with sim:
        if not args.json:
            status(f"mavtune demo: simulator up on {sim.links[0]} (speed {speed}), log {sim.log}")
        code = _run_tune(args, sim.connect_url, extra={"simulator": {"links": sim.links, "log": sim.log,
                                                                     "speed": speed}})
    if sim.exit_code not in (0, None):
        status(f"mavtune demo: simulator exited with code {sim.exit_code}")
    return code


# --- analyze ---------------------------------------------------------------------------
def _cmd_analyze(args: argparse.Namespace) -> int:
    from identification import read_log

    from assistant.analysis import analyze_log

    axis = args.axis
    if axis is not None and axis not in _AXES:
        raise CliError(f"--axis: {axis!r} is not one of roll, pitch, yaw")
    settings = _design_settings(args)
    data = read_log(args.log, axis, time=args.time, input=args.input, output=args.output)
    live = sys.stderr.isatty() and not args.json  # piped stderr stays one line on error
    out, pipeline = analyze_log(data, settings, progress=(lambda text: status(f"mavtune analyze: {text}")) if live else None)
    if all("error" in entry for entry in out["axes"].values()):
        first = next(iter(out["axes"].items()), (None, {"error": "no axis in the log"}))
        raise CliError(f"{first[0] or 'log'}: {first[1]['error']}" if first[0] else first[1]["error"])
    out = {"command": "analyze", "log": str(args.log), **out}
    if not args.no_report:
        try:
            from assistant.report import write_analyze_report

            path = Path(args.log_dir) / f"analyze-{Path(args.log).stem}-{_stamp()}.html"
            out["report"] = str(write_analyze_report(path, data, out, pipeline))
        except (OSError, ValueError, RuntimeError) as exc:
            status(f"mavtune analyze: report not written: {exc}")
    if args.json:
        emit_json(out)
    else:
        _print_analyze(out)
    return 0


def _print_analyze(out: dict[str, Any]) -> None:
    lines = [f"mavtune analyze {out['log']}"]
    for axis, o in out["axes"].items():
        if o.get("error"):
            lines.append(f"{axis}: {o['error']}")
            continue
        m, d = o["model"], o.get("design") or {}
        lines.append(f"{axis}: model b0={m['b0']:.4g} L={m['L']:.3f} s (R²={m['fit_r2']:.3f}); proposed "
                     + (", ".join(f"{k}={d[k]:.4g}" for k in ("Kp", "Ti", "Td", "beta", "N", "alpha", "tau", "T") if k in d)
                        if d else f"no design ({o.get('design_error')})"))
        for i, s in enumerate(o.get("tests", [])):
            lines.append(f"   test {i + 1} at {s['t_step']:.2f} s: IAE={s['IAE']:.4g} overshoot={s['overshoot_pct']:.1f}% "
                         f"settling={_fmt(s['settling_s'], '.2f')} s IAE_d={_fmt(s['IAE_d'])}")
    if out.get("report"):
        lines.append(f"report: {out['report']}")
    sys.stdout.write("\n".join(lines) + "\n")


# --- params ----------------------------------------------------------------------------
def _cmd_params(args: argparse.Namespace) -> int:
    from assistant.params import AXES, ParamClient, gain_param_names, read_backup, write_backup

    url = parse_connect_url(args.connect)
    pairs: dict[str, float] = {}
    if args.action == "set":
        if not args.names:
            raise CliError("params set: give NAME=VALUE pairs")
        for item in args.names:
            name, sep, value = item.partition("=")
            if not sep or not name:
                raise CliError(f"params set: {item!r} is not NAME=VALUE")
            try:
                pairs[name] = float(value)
            except ValueError:
                raise CliError(f"params set: {value!r} is not a number (for {name})") from None
            if not math.isfinite(pairs[name]):
                raise CliError(f"params set: {name} must be finite, got {value}")
    if args.action == "get" and not args.names:
        raise CliError("params get: give parameter names")
    if args.action == "restore":
        if not args.file:
            raise CliError("params restore: give --file BACKUP.json")
        restore_values = read_backup(args.file)
    link = _make_link(args, url)
    with link:
        link.wait_vehicle(args.connect_timeout)
        client = ParamClient(link)
        if args.action == "list":
            values = client.list()
            out = {"params": values}
        elif args.action == "get":
            out = {"params": client.get_many(args.names)}
        elif args.action == "set":
            out = {"params": client.set_many(pairs)}
        elif args.action == "backup":
            path = Path(args.file) if args.file else Path("logs") / f"backup-{_stamp()}.json"
            values = client.get_many(gain_param_names(AXES))
            write_backup(path, values, source=url)
            out = {"params": values, "file": str(path)}
        else:
            out = {"params": client.set_many(restore_values), "file": args.file}
    out = {"command": f"params {args.action}", "connect": url, **out}
    if args.json:
        emit_json(out)
    else:
        for name, value in out["params"].items():
            sys.stdout.write(f"{name:16} {value:.6g}\n")
        if out.get("file"):
            sys.stdout.write(f"file: {out['file']}\n")
    return 0
