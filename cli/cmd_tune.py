"""``mavtune tune``: back up, step-test, identify, design, gate, push, verify, re-test, keep or revert.

Heavy imports (pymavlink, numpy, tuning, matplotlib) stay inside the handlers.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from cli.common import CliError, add_json_flag, emit_json, first_line, status
from cli.options import (
    add_design_options,
    add_vehicle_option,
    design_settings,
    make_link,
    parse_axes,
    parse_connect_url,
    positive,
    utc_stamp,
)

__all__ = ["register", "add_tune_options", "run_tune", "session_config", "fmt"]


def add_tune_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--axes", default="roll,pitch,yaw", help="axes to tune, comma-separated (default roll,pitch,yaw)")
    add_vehicle_option(p)
    add_design_options(p)
    p.add_argument("--amplitude-deg", type=float, default=5.0, help="set-point step, deg (default 5)")
    p.add_argument("--disturbance", type=float, default=-2.0, metavar="V", help="disturbance step, V (default -2; 0: none)")
    p.add_argument("--envelope-deg", type=float, default=20.0, help="abort when an angle exceeds this, deg (default 20)")
    p.add_argument("--sequential", action="store_true", help="test the axes one at a time (default: all at once)")
    p.add_argument("--force", action="store_true", help="push designs the gate refuses (unsafe)")
    p.add_argument("--pm-min", type=float, default=30.0,
                   help="minimum phase margin, deg, of the design AND the push gate (default 30)")
    p.add_argument("--dm-min", type=float, default=None,
                   help="minimum delay margin, s, of the design and the gate (default: half the model delay)")
    p.add_argument("--gm-min", type=float, default=2.0,
                   help="minimum gain margin factor both ways, of the design and the gate (default 2)")
    p.add_argument("--ms-max", type=float, default=1.4,
                   help="largest maximum sensitivity Ms, of the design and the gate (default 1.4)")
    p.add_argument("--noise-max", type=float, default=None, metavar="V",
                   help="effort noise allowed per sensor step, V, of the design and the gate (default 1): "
                        "max|C S| x the encoder step")
    p.add_argument("--max-prediction-error", type=float, default=0.25,
                   help="keep only if the measured IAE_d is within this fraction of the prediction (default 0.25)")
    p.add_argument("--prefer", default="balanced", choices=("balanced", "disturbance", "tracking"),
                   help="keep decision: balanced (IAE_d better, set-point tracking and effort noise not worse "
                        "beyond tolerances; default), disturbance (trade tracking/effort for IAE_d), tracking")
    p.add_argument("--rate", type=float, default=100.0, help="telemetry rate, Hz (default 100)")
    p.add_argument("--timeout", type=float, default=None,
                   help="wall-clock budget of the session, s (default: the session's, 180)")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="wait for the vehicle's heartbeat, s (default 10)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file (32 raw bytes or 64 hex digits)")


def register(subparsers: Any) -> None:
    """Add ``tune`` to the ``mavtune`` parser."""
    p = subparsers.add_parser("tune", help="tune a vehicle over MAVLink (test, identify, design, push, verify, re-test)",
                              description="Back up, step-test, identify, design, gate, push, verify, re-test and keep or revert.")
    p.add_argument("--connect", required=True, metavar="URL", help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device")
    add_tune_options(p)
    p.add_argument("--dry-run", action="store_true", help="test, identify and design, but push nothing")
    p.add_argument("--yes", action="store_true", help="push without asking")
    add_json_flag(p)
    p.set_defaults(func=_cmd_tune)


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



def session_config(args: argparse.Namespace) -> Any:
    from assistant.evaluation import KeepCriteria
    from assistant.session import SessionConfig
    from assistant.steptest import TestPlan
    from tuning.filters import DEFAULT_EFFORT_NOISE_MAX_V
    from tuning.search import Constraints

    axes = parse_axes(args.axes)
    for name in ("settling", "delta", "rate"):
        positive(f"--{name}", getattr(args, name))
    if args.timeout is not None:
        positive("--timeout", args.timeout)
    positive("--amplitude-deg", args.amplitude_deg)
    positive("--envelope-deg", args.envelope_deg)
    positive("--pm-min", args.pm_min, allow_zero=True)
    if args.dm_min is not None:
        positive("--dm-min", args.dm_min, allow_zero=True)
    positive("--gm-min", args.gm_min)
    if args.gm_min < 1:
        raise CliError(f"--gm-min: must be a factor >= 1, got {args.gm_min}")
    positive("--max-prediction-error", args.max_prediction_error)
    if not (math.isfinite(args.ms_max) and args.ms_max > 1):
        raise CliError(f"--ms-max: must be a finite number > 1, got {args.ms_max}")
    noise_max = DEFAULT_EFFORT_NOISE_MAX_V if args.noise_max is None else args.noise_max
    if not (math.isfinite(noise_max) and 0 < noise_max <= 1e6):
        raise CliError(f"--noise-max: must be in (0, 1e6] V per sensor step, got {noise_max}")
    if not math.isfinite(args.disturbance) or abs(args.disturbance) > 10:
        raise CliError(f"--disturbance: must be within ±10 V, got {args.disturbance}")
    try:
        # Hold each step about twice the settling time: 4/(zeta wn) underestimates the 2 % settling
        # of a critically damped reference, and a step still moving would leak into IAE_d.
        plan = TestPlan(amplitude=math.radians(args.amplitude_deg), disturbance=args.disturbance,
                        envelope=math.radians(args.envelope_deg), hold=2.0 * args.settling,
                        disturb=1.5 * args.settling)
        settings = design_settings(args)
        # ONE rule set: the automatic design searches under it and the gate checks it.
        constraints = Constraints(pm_min_deg=args.pm_min, dm_min_s=args.dm_min or 0.0, gm_min=args.gm_min,
                                  ms_max=args.ms_max, noise_max_V=noise_max,
                                  effort_noise_max_V=noise_max)
        extra = {} if args.timeout is None else {"timeout_s": args.timeout}
        config = SessionConfig(axes=axes, plan=plan, concurrent=not args.sequential, dry_run=args.dry_run,
                               force=args.force, constraints=constraints,
                               dm_min_fraction=0.5 if args.dm_min is None else None,
                               keep=KeepCriteria(max_prediction_error=args.max_prediction_error, prefer=args.prefer),
                               **extra)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return config, settings


def _ask(text: str) -> bool:
    from assistant.session import PromptUnavailable

    if not sys.stdin or not sys.stdin.isatty():
        status(f"mavtune: {text}")
        raise PromptUnavailable("stdin is not a terminal, so the push could not be confirmed (use --yes to push)")
    sys.stderr.write(f"mavtune: {text}\nmavtune: push? [y/N] ")
    sys.stderr.flush()
    return sys.stdin.readline().strip().lower() in ("y", "yes")


def run_tune(args: argparse.Namespace, url: str, *, extra: dict[str, Any]) -> int:
    """Run the session, then the report and the summary; an interrupt at any point still prints
    a summary that says which gains are on the vehicle."""
    from assistant.pipeline import DefaultPipeline
    from assistant.session import TuneAborted, TuneSession
    from assistant.mavlink_vehicle import MavlinkVehicle

    config, settings = session_config(args)
    link = make_link(args, url)
    log_dir = Path(args.log_dir)
    stamp = utc_stamp()
    log_path = log_dir / f"mavtune-{stamp}.mcap"
    backup_path = log_dir / f"backup-{stamp}.json"
    progress = _Progress()
    profile = _profile(args, link)
    vehicle: Any
    pipeline: Any
    if profile is not None and profile.name == "arducopter":  # it flies its tests: its own vehicle and pipeline
        from assistant.ardupilot_vehicle import cli_session  # (a profile cannot import them: params imports profiles)

        vehicle, pipeline, config = cli_session(link, args, config, backup_path, on_phase=progress.sub)
        args.no_report = True  # the HTML report knows the hover pipeline only
    else:
        vehicle = MavlinkVehicle(link, backup_path, log_path=log_path, rate_hz=args.rate,
                                 connect_timeout=args.connect_timeout, on_phase=progress.sub, vehicle=args.vehicle)
        pipeline = DefaultPipeline(settings)
    session = TuneSession(vehicle, pipeline.as_pipeline(), config, confirm=None if args.yes else _ask,
                          on_phase=progress.phase)
    wall0 = time.monotonic()
    aborted: Exception | None = None
    interrupted: str | None = None
    result = None
    vehicle_t = t_first = None
    with _sigterm_as_interrupt():
        try:
            try:
                result = session.run()
            except TuneAborted as exc:
                aborted, result = exc, exc.result
            finally:
                vehicle_t = vehicle.telemetry.vehicle_time if vehicle.telemetry else None
                t_first = vehicle.telemetry.first_time if vehicle.telemetry else None
                try:
                    vehicle.close()
                except KeyboardInterrupt:
                    interrupted = "interrupted while closing the link"
        except KeyboardInterrupt:
            interrupted = interrupted or "interrupted"  # outside the session's own handling: a second Ctrl-C
            result = result or session.result
        if result is None or (aborted is not None and result.state.value == "aborted" and not result.phases[1:]):
            # failed before anything happened (no vehicle, bad key): one line, nothing on stdout
            cause = aborted.__cause__ if aborted is not None and aborted.__cause__ is not None else aborted
            raise _as_cli_error(cause)
        out: dict[str, Any] = {}
        for _ in range(2):  # a Ctrl-C here must not lose the summary either
            try:
                out = result.to_dict()
                out.update(command=args.command, connect=url, log=str(log_path), backup=str(backup_path),
                           wall_s=time.monotonic() - wall0,
                           vehicle_s=(vehicle_t - t_first) if vehicle_t is not None and t_first is not None else None,
                           vehicle_test_s=vehicle.test_vehicle_s, **extra)
                if hasattr(vehicle, "flight_s"):  # ArduCopter: flight figures; no MCAP yet (its DataFlash log stays on board)
                    out.update(vehicle_profile="arducopter", flight_s=vehicle.flight_s, tests_s=vehicle.tests_s,
                               close_problems=vehicle.close_problems, retested=vehicle.retested, log=None)
                break
            except KeyboardInterrupt:
                interrupted = interrupted or "interrupted"
        if not args.no_report and interrupted is None:
            try:
                from assistant.report import write_tune_report

                progress.phase("report", "")
                out["report"] = str(write_tune_report(log_dir / f"report-{stamp}.html", result, out))
            except KeyboardInterrupt:
                interrupted = "interrupted while writing the report (not written)"
            except (OSError, ValueError, RuntimeError) as exc:
                status(f"mavtune {args.command}: report not written: {exc}")
        for _ in range(2):  # the summary is the point: a Ctrl-C while it is formatted prints it again
            if interrupted is not None:
                out["interrupted"] = interrupted
            try:
                if args.json:
                    emit_json(out)
                else:
                    _print_summary(out)
                break
            except KeyboardInterrupt:
                interrupted = interrupted or "interrupted while printing the summary"
    if aborted is not None:
        status(f"mavtune {args.command}: error: {aborted}")
        return 1
    if interrupted is not None:
        status(f"mavtune {args.command}: {interrupted}; {_on_vehicle_line(out)}")
        return 130
    return 0


def _profile(args: argparse.Namespace, link: Any) -> Any:
    """The profile ``--vehicle`` names, or (``auto``) the one the first HEARTBEAT matches; the link stays open.

    ``None`` when no vehicle answers or none matches: the session then reports it as before.
    """
    from assistant.link import LinkError, LinkTimeoutError
    from assistant.profiles import ProfileError, by_name, detect

    if args.vehicle != "auto":
        return by_name(args.vehicle)
    try:
        link.open()
        link.wait_vehicle(args.connect_timeout)
        hb = link.wait("HEARTBEAT", timeout=3.0)
        return detect(hb.autopilot, hb.type)
    except (LinkError, LinkTimeoutError, ProfileError):
        return None


def _on_vehicle_line(out: dict[str, Any]) -> str:
    """Which gains the vehicle holds, per axis, in words."""
    words = {"original": "original gains", "designed": "NEW gains", "mix": "A MIX (see restore)",
             "unknown": "UNKNOWN gains"}
    text = ", ".join(f"{a}: {words.get(v, v)}" for a, v in (out.get("on_vehicle") or {}).items())
    return f"on the vehicle: {text}" if text else "on the vehicle: unchanged"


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


def fmt(value: Any, spec: str = ".4g") -> str:
    return "-" if value is None else format(value, spec)


def _pair(before: dict[str, Any], after: dict[str, Any], key: str, spec: str = ".4g") -> str:
    return f"{fmt(before.get(key), spec)} -> {fmt(after.get(key), spec)}"


def _print_summary(out: dict[str, Any]) -> None:
    lines = [f"mavtune {out['command']}: {out['state']}  (vehicle time in tests {fmt(out.get('vehicle_test_s'), '.1f')} s "
             f"of {fmt(out.get('vehicle_s'), '.1f')} s, wall {fmt(out.get('wall_s'), '.1f')} s)",
             f"{'axis':6} {'decision':9} {'b0':>7} {'L':>6} {'T':>6} {'Kp':>7} {'Ti':>6} {'Td':>6}  "
             f"{'IAE_d before -> after (pred.)':>30}  {'set-point IAE':>17}  {'effort TV_hold V/s (pred.)':>27}"]
    for axis, o in out["axes"].items():
        model, gains, design = o.get("model") or {}, o.get("gains") or {}, o.get("design") or {}
        before, after, pred = o.get("before") or {}, o.get("after") or {}, o.get("predicted") or {}
        decision = (o.get("decision") or {}).get("decision", "-")
        lines.append(f"{axis:6} {decision:9} {fmt(model.get('b0')):>7} {fmt(model.get('L'), '.3f'):>6} "
                     f"{fmt(design.get('T'), '.3f'):>6} {fmt(gains.get('Kp')):>7} {fmt(gains.get('Ti'), '.3f'):>6} "
                     f"{fmt(gains.get('Td'), '.3f'):>6}  "
                     f"{_pair(before, after, 'IAE_d') + ' (' + fmt(pred.get('IAE_d')) + ')':>30}  "
                     f"{_pair(before, after, 'IAE'):>17}  "
                     f"{_pair(before, after, 'TV_hold', '.3g') + ' (' + fmt(pred.get('TV_hold'), '.3g') + ')':>27}")
        reason = (o.get("decision") or {}).get("reason")
        if reason:
            lines.append(f"       {reason}")
        atc = (design.get("arducopter") or {}).get("params")
        if atc:  # ArduCopter: the firmware's values the design maps to
            lines.append("       " + ", ".join(f"{k}={v:.4g}" for k, v in atc.items()
                                              if not k.endswith(("_FF", "_FLTT", "_IMAX"))))
    lines.append(_on_vehicle_line(out) + ("" if out.get("restored") is not False else
                                          f"; finish the restore with: {out.get('restore_command')}"))
    if out.get("interrupted"):
        lines.append(f"note: {out['interrupted']}")
    for key in ("log", "backup", "report"):
        if out.get(key):
            lines.append(f"{key}: {out[key]}")
    sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()


def _cmd_tune(args: argparse.Namespace) -> int:
    url = parse_connect_url(args.connect)
    return run_tune(args, url, extra={})
