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
from collections.abc import Mapping
from typing import Any, Iterator

from cli.common import CliError, add_json_flag, emit_json, first_line, status
from cli.options import (
    AxisValues,
    add_design_options,
    axis_values,
    add_vehicle_option,
    design_settings,
    make_link,
    parse_axes,
    parse_connect_url,
    positive,
    utc_stamp,
)

__all__ = ["register", "add_tune_options", "run_tune", "session_config", "fmt"]


def add_tune_options(p: argparse.ArgumentParser, *, demo: bool = False) -> None:
    """The options of :data:`assistant.vehicles.tune_options.TUNE_OPTIONS`, unset (``None``) unless given.

    What is left out takes the connected vehicle's default (``VehicleProfile.resolve_options``); a
    given option the vehicle cannot honour is refused. ``demo`` (the bundled simulator) offers no
    ``--vehicle`` and no ``--no-fly``.
    """
    from cli.options import _per_vehicle

    def d(dest: str) -> str:
        return _per_vehicle(dest)

    p.add_argument("--axes", default=None, help="axes to tune, comma-separated (default roll,pitch,yaw)")
    if not demo:
        add_vehicle_option(p)
        p.add_argument("--no-fly", action="store_true", default=None,
                       help="the pilot flies (a multirotor); mavtune only commands the tests")
        between = p.add_mutually_exclusive_group()
        between.add_argument("--land-between", action="store_true", default=None,
                             help="a multirotor lands after each test and takes off for the next, so it never hovers "
                                  "while mavtune computes (default on ArduCopter: it lands when the design, timed on "
                                  "the ground, would cost more armed time than a landing and a take-off; elsewhere "
                                  "it holds in the air)")
        between.add_argument("--hover-between", action="store_false", dest="land_between", default=None,
                             help="a multirotor holds in the air while mavtune computes (overrides ArduCopter's "
                                  "automatic decision)")
        p.add_argument("--pilot-on-sticks", action="store_true", default=None,
                       help="a pilot is on the sticks and takes over after a lost link: fly even when the vehicle's "
                            "own GCS failsafe (ArduPilot FS_GCS_ENABLE, PX4 NAV_DLL_ACT) would not land or return it "
                            "(default: refuse)")
    add_design_options(p, vehicle_defaults=True)
    p.add_argument("--amplitude-deg", type=float, default=None, help=f"set-point step, deg (default {d('amplitude_deg')})")
    from assistant.vehicles import PROFILES

    units = "; ".join(f"{name}: {cls.disturbance_unit}" for name, cls in PROFILES.items())
    p.add_argument("--disturbance", type=float, default=None,
                   help=f"disturbance step, in the vehicle's unit ({units}); 0: none (default {d('disturbance')})")
    p.add_argument("--disturbance-test", default=None, choices=("injection", "sysid", "engine"),
                   help="how the disturbance test is made: the vehicle's own injection (default), ArduCopter's "
                        "SYSID mixer chirp (sysid, any ArduCopter), or the ArduPilot SITL's SIM_ENGINE_MUL "
                        "torque step (engine, SITL only); ArduCopter's default is sysid")
    p.add_argument("--envelope-deg", type=float, default=None,
                   help=f"abort when an angle exceeds this, deg (default {d('envelope_deg')})")
    p.add_argument("--sequential", action="store_true", default=None,
                   help="tune the axes one at a time: test, design, push, re-test each (default: all at once)")
    p.add_argument("--force", action="store_true", default=None, help="push designs the gate refuses (unsafe)")
    p.add_argument("--pm-min", type=float, default=None,
                   help="minimum phase margin, deg, of the design AND the push gate (default 30)")
    p.add_argument("--dm-min", type=float, default=None,
                   help="minimum delay margin, s, of the design and the gate (default: half the model delay)")
    p.add_argument("--gm-min", type=float, default=None,
                   help=f"minimum gain margin factor both ways, of the design and the gate (default {d('gm_min')})")
    p.add_argument("--ms-max", type=axis_values("--ms-max"), default=None, metavar="MS|AXIS=MS,...",
                   help="largest maximum sensitivity Ms, of the design and the gate (default 1.4); per axis as "
                        "roll=2.2,pitch=2.5 (a bare number among them: the other axes'), where the vehicle allows it")
    p.add_argument("--noise-max", type=axis_values("--noise-max"), default=None, metavar="U|AXIS=U,...",
                   help="effort noise allowed per sensor step, in the vehicle's effort unit (V on an on-board 2-DOF PID), of the design "
                        "and the gate (default 1): max|C S| x the sensor step; on PX4 the refined loop's max|C_w S|, torque "
                        "set-point per rad/s of gyro noise (default: that of the gains in force); per axis as for --ms-max")
    p.add_argument("--max-prediction-error", type=float, default=None,
                   help="keep only if the measured IAE_d is within this fraction of the prediction (default 0.25)")
    p.add_argument("--prefer", default=None, choices=("balanced", "disturbance", "tracking"),
                   help="keep decision: balanced (IAE_d better, set-point tracking and effort noise not worse "
                        "beyond tolerances; default), disturbance (trade tracking/effort for IAE_d), tracking")
    p.add_argument("--rate", type=float, default=None, help=f"telemetry rate, Hz (default {d('rate')})")
    p.add_argument("--timeout", type=float, default=None,
                   help="wall-clock budget of the session, s (default: the session's, 180)")
    p.add_argument("--connect-timeout", type=float, default=None, help="wait for the vehicle's heartbeat, s (default 10)")
    p.add_argument("--restore-budget", type=float, default=None, metavar="S",
                   help="wall-clock seconds a restore may take to put the gains back and read them back (default 40)")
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



def given_options(args: argparse.Namespace) -> dict[str, Any]:
    """``dest -> value`` of every tune option on ``args`` (``None``: not given)."""
    from assistant.vehicles import TUNE_OPTIONS
    from assistant.vehicles.tune_options import PER_AXIS

    given = {o.dest: getattr(args, o.dest, None) for o in TUNE_OPTIONS}
    for dest in PER_AXIS:  # a bound given per axis: its bare value (or none) and the axes' own
        value = given[dest]
        if isinstance(value, AxisValues):
            given[dest], given[dest + "_axes"] = value.default, dict(value.axes)
    return given



def check_given(args: argparse.Namespace) -> None:
    """The checks of :func:`check_options` that need no vehicle: the given values, before connecting."""
    from assistant.vehicles.tune_options import GENERIC_DEFAULTS

    given = {k: v for k, v in given_options(args).items() if v is not None}
    # the step inside the envelope: when both are given; a step alone beyond every vehicle's envelope too
    check_options({**GENERIC_DEFAULTS, **given, "given": frozenset(given)},
                  cross={"amplitude_deg", "envelope_deg"} <= set(given))
    if "amplitude_deg" in given and "envelope_deg" not in given:
        from assistant.vehicles import PROFILES

        envelopes: dict[float, list[str]] = {}
        for name, cls in PROFILES.items():
            envelopes.setdefault(float(cls.tune_defaults.get("envelope_deg", GENERIC_DEFAULTS["envelope_deg"])), []).append(name)
        if float(given["amplitude_deg"]) >= max(envelopes):
            text = ", ".join(f"{e:g} deg on {' and '.join(names)}" for e, names in sorted(envelopes.items()))
            raise CliError(f"--amplitude-deg: the step must stay inside the envelope (below --envelope-deg, by default "
                           f"{text}), got {float(given['amplitude_deg']):g} deg")


def check_options(options: dict[str, Any], *, cross: bool = True) -> None:
    """Checks that hold on every vehicle (ranges, combinations); CliError naming the option."""
    from assistant.vehicles.tune_options import PER_AXIS

    parse_axes(str(options["axes"]))
    for name in ("settling", "delta", "rate", "amplitude_deg", "envelope_deg", "connect_timeout", "restore_budget"):
        positive("--" + name.replace("_", "-"), float(options[name]))
    if options["timeout"] is not None:
        positive("--timeout", options["timeout"])
    positive("--pm-min", options["pm_min"], allow_zero=True)
    if options["dm_min"] is not None:
        positive("--dm-min", options["dm_min"], allow_zero=True)
    positive("--gm-min", options["gm_min"])
    if options["gm_min"] < 1:
        raise CliError(f"--gm-min: must be a factor >= 1, got {options['gm_min']}")
    positive("--max-prediction-error", options["max_prediction_error"])
    axes = parse_axes(str(options["axes"]))
    for dest in PER_AXIS:
        flag = "--" + dest.replace("_", "-")
        per = options.get(dest + "_axes") or {}
        for axis in per:
            if axis not in axes:
                raise CliError(f"{flag}: {axis} is not among --axes {','.join(axes)}")
        for where, value in [("", options[dest]), *((f" ({axis})", v) for axis, v in per.items())]:
            if dest == "ms_max" and not (math.isfinite(value) and value > 1):
                raise CliError(f"{flag}{where}: must be a finite number > 1, got {value}")
            if dest == "noise_max" and value is not None and not (math.isfinite(value) and 0 < value <= 1e6):
                raise CliError(f"{flag}{where}: must be in (0, 1e6] per sensor step, got {value}")
    if not math.isfinite(options["disturbance"]):
        raise CliError(f"--disturbance: must be a finite number, got {options['disturbance']}")
    if cross and options["amplitude_deg"] >= options["envelope_deg"]:
        raise CliError(f"--amplitude-deg: the step must stay inside the envelope (below --envelope-deg "
                       f"{options['envelope_deg']:g} deg), got {options['amplitude_deg']:g} deg")
    if options["restore_budget"] > 3600:
        raise CliError(f"--restore-budget: must be at most 3600 s, got {options['restore_budget']:g} s")
    if "robust" in options.get("given", ()) and options["robust"] and (options["method"] == "paper"
                                                                         or str(options["T"]) != "auto"):
        raise CliError("--robust: the paper's design (--method paper or a fixed --T) is not robust-designed; "
                       "leave --robust out or use --method ude-opt")


def margin_floors(options: Mapping[str, Any]) -> tuple[float, float]:
    """The PM (deg) and GM floors of a session: ``--pm-min``/``--gm-min``, or those an ``--ms-max`` implies.

    A given ``--ms-max`` without ``--pm-min`` (``--gm-min``) lowers the default floor to the margin
    every loop within that Ms has (``tuning.search.margins_of_ms``), so the default 30 deg does not
    silently override the user's robustness bound; a floor the user gave is kept as given.
    """
    from tuning.search import margins_of_ms

    given = options.get("given", frozenset())
    pm_min, gm_min = float(options["pm_min"]), float(options["gm_min"])
    if "ms_max" in given:
        pm_ms, gm_ms = margins_of_ms(float(options["ms_max"]))
        if "pm_min" not in given:
            pm_min = min(pm_min, pm_ms)
        if "gm_min" not in given:
            gm_min = max(1.0, min(gm_min, gm_ms))
    return pm_min, gm_min


def session_config(options: dict[str, Any]) -> Any:
    """The generic session config and design settings of resolved tune ``options`` (a vehicle may adapt them)."""
    from assistant.evaluation import KeepCriteria
    from assistant.session import SessionConfig
    from assistant.vehicles.tune_options import PER_AXIS, axis_options
    from tuning.filters import DEFAULT_EFFORT_NOISE_MAX_V
    from tuning.search import Constraints

    check_options(options)
    axes = parse_axes(str(options["axes"]))

    def rules(opts: Mapping[str, Any]) -> Any:
        noise_max = DEFAULT_EFFORT_NOISE_MAX_V if opts["noise_max"] is None else float(opts["noise_max"])
        pm_min, gm_min = margin_floors(opts)
        return Constraints(pm_min_deg=pm_min, dm_min_s=float(opts["dm_min"] or 0.0), gm_min=gm_min,
                           ms_max=float(opts["ms_max"]), noise_max_V=noise_max, effort_noise_max_V=noise_max)

    try:
        settings = design_settings(options)
        # ONE rule set: the automatic design searches under it and the gate checks it.
        constraints = rules(options)
        # an axis with a bound of its own: the same rule set with its value (the floors its Ms implies too)
        axis_constraints = {axis: rules(axis_options(options, axis)) for axis in axes
                            if any(axis in (options.get(d + "_axes") or {}) for d in PER_AXIS)}
        extra: dict[str, Any] = {} if options["timeout"] is None else {"timeout_s": float(options["timeout"])}
        config = SessionConfig(axes=axes, concurrent=not options["sequential"], dry_run=bool(options["dry_run"]),
                               force=bool(options["force"]), constraints=constraints, axis_constraints=axis_constraints,
                               dm_min_fraction=0.5 if options["dm_min"] is None else None,
                               keep=KeepCriteria(max_prediction_error=float(options["max_prediction_error"]),
                                                 prefer=str(options["prefer"])),
                               **extra)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return config, settings


def resolve(profile: Any, args: argparse.Namespace) -> dict[str, Any]:
    """The options of a session of ``args`` on ``profile``'s vehicle: given, else the vehicle's defaults."""
    from assistant.vehicles import OptionRefused

    given = given_options(args)
    try:
        options = profile.resolve_options(given)
    except OptionRefused as exc:
        raise CliError(str(exc)) from None
    options["given"] = frozenset(k for k, v in given.items() if v is not None)
    return options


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
    from assistant.session import TuneAborted, TuneSession
    from assistant.vehicles import ProfileError

    check_given(args)  # bad input fails before any traffic
    link = make_link(args, url)
    profile = _profile(args, link)  # the vehicle is known from here on: its defaults apply
    options = resolve(profile, args)
    config, settings = session_config(options)
    log_dir = Path(args.log_dir)
    stamp = utc_stamp()
    log_path = log_dir / f"mavtune-{stamp}.mcap"
    backup_path = log_dir / f"backup-{stamp}.json"
    progress = _Progress()
    try:
        parts = profile.session_parts(link, options, config, settings, backup_path=backup_path, log_path=log_path,
                                      on_phase=progress.sub)
    except (ProfileError, ValueError) as exc:
        link.close()
        raise CliError(first_line(exc)) from None
    vehicle = parts.vehicle
    session = TuneSession(vehicle, parts.pipeline, parts.config, confirm=None if args.yes else _ask,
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
                out.update(vehicle_profile=profile.name, **parts.summary())
                break
            except KeyboardInterrupt:
                interrupted = interrupted or "interrupted"
        if not args.no_report and interrupted is None:
            try:
                from assistant.report import write_tune_report

                progress.phase("report", "")
                out["report"] = str(write_tune_report(log_dir / f"report-{stamp}.html", result, out,
                                                     loop_response=parts.pipeline.loop_response))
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

    Raises
    ------
    CliError
        No vehicle answered within ``--connect-timeout``, or none of the profiles knows it.
    """
    from assistant.link import LinkError, LinkTimeoutError
    from assistant.vehicles import ProfileError, by_name, detect

    forced = None if getattr(args, "vehicle", "auto") == "auto" else by_name(args.vehicle)
    timeout = 10.0 if args.connect_timeout is None else float(args.connect_timeout)
    try:
        link.open()
        link.wait_vehicle(timeout)
    except (LinkError, LinkTimeoutError) as exc:  # said now: the session would only wait as long again
        link.close()
        raise CliError(first_line(exc)) from None
    hb = link.vehicle_heartbeat
    try:
        found = detect(hb.autopilot, hb.type)
    except ProfileError as exc:
        if forced is not None:
            return forced  # a vehicle no profile knows: --vehicle is how to force one
        link.close()
        raise CliError(first_line(exc)) from None
    if forced is not None and forced.name != found.name:
        link.close()
        raise CliError(f"--vehicle {args.vehicle}: the vehicle on {link.url} is {found.name} "
                       f"(HEARTBEAT autopilot {hb.autopilot}, type {hb.type}): use --vehicle {found.name} or auto")
    return found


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
        atc = (design.get(out.get("vehicle_profile") or "") or {}).get("params")
        if atc:  # a cascade firmware: the values the design maps to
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
