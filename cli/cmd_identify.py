"""``mavtune identify``: fit each axis's plant model from a log (CSV, MCAP, tlog, DataFlash)."""

from __future__ import annotations

import argparse
import math

from cli.common import CliError, add_json_flag, emit_json, status

__all__ = ["register"]


def _window(text: str) -> tuple[float, float]:
    parts = text.split(":")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"window must be T0:T1 in s, got {text!r}")
    try:
        t0, t1 = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"window must be T0:T1 in s, got {text!r}") from None
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise argparse.ArgumentTypeError(f"window needs finite T0 < T1, got {text!r}")
    return t0, t1


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def register(subparsers) -> None:
    """Add the ``identify`` subcommand."""
    p = subparsers.add_parser(
        "identify",
        help="fit b0/s^2 e^(-Ls) (or FOPTD/SOPTD) per axis from a log, with confidence intervals",
        description="Fit each axis's model from logged closed-loop step data by output error (simulating the model "
        "from the measured input u + d). The JSON is accepted by `mavtune design --model-file`.",
    )
    p.add_argument("log", help="CSV (header row), MCAP, MAVLink .tlog, ArduPilot DataFlash .bin or PX4 .ulg file")
    p.add_argument("--axis", choices=("roll", "pitch", "yaw", "all"), default="all", help="axis to fit (default all in the log)")
    p.add_argument("--structure", choices=("di", "foptd", "soptd", "auto"), default=None,
                   help="model structure (default: by the data: foptd b0/(s+a0) for a rate loop, di b0/s^2 for an angle)")
    p.add_argument("--loop", choices=("auto", "rate", "angle"), default="auto",
                   help="loop of an on-board log to fit (default auto: the rate loop where the log has it)")
    p.add_argument("--disturbances", default="auto", metavar="N|auto",
                   help="most unrecorded input steps to look for (default auto: one per 8 s, count by BIC; 0: none)")
    p.add_argument("--window", type=_window, metavar="T0:T1", help="fit only this time window (s); default: the step tests found in the log")
    p.add_argument("--time", default="t", metavar="COL", help="CSV time column, s (default t)")
    p.add_argument("--input", default="u", metavar="COL", help="CSV input column, V (default u)")
    p.add_argument("--output", default="y", metavar="COL", help="CSV output column, rad (default y)")
    p.add_argument("--u-limit", type=_positive, default=10.0, metavar="V", help="actuator limit |u| (default 10 V)")
    p.add_argument("--no-u-limit", action="store_true", help="no actuator limit (e.g. normalized ArduPilot outputs)")
    p.add_argument("--delay-max", type=_positive, default=0.5, metavar="S", help="upper bound of the delay search (default 0.5 s)")
    p.add_argument("--plot", metavar="FILE.png", help="write data vs model and residual plots")
    p.add_argument("--strict", action="store_true", help="exit non-zero when the data cannot identify the model")
    add_json_flag(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from identification import IdentificationError, NotIdentifiableError, fit_axis, read_log
    from identification.box import conditional_box
    from identification.segment import find_steps

    if args.plot and not args.plot.lower().endswith(".png"):
        raise CliError(f"--plot: the file name must end in .png, got {args.plot!r}")
    data = read_log(args.log, None if args.axis == "all" else args.axis, time=args.time, input=args.input, output=args.output,
                    loop=args.loop)
    disturbances = args.disturbances
    if disturbances != "auto":
        try:
            disturbances = int(disturbances)
        except ValueError:
            raise CliError(f"--disturbances: {args.disturbances!r} is not a count or auto") from None
    fits, errors, windows_used = {}, {}, {}
    for name, axis_data in data.items():
        windows = [args.window] if args.window else find_steps(axis_data) or None
        windows_used[name] = "given" if args.window else ("found" if windows else "all data")
        normalized = "normalized" in axis_data.units  # ArduPilot/PX4 outputs: -1..1, no 10 V limit
        u_limit = None if args.no_u_limit or (normalized and args.u_limit == 10.0) else args.u_limit
        status(f"identify {name}: {len(axis_data)} samples, {f'{len(windows)} window(s)' if windows else 'all data'}, "
               f"{axis_data.loop} loop, structure {args.structure or 'by the data'}"
               + (f"; fields: {axis_data.units}" if axis_data.units else ""))
        for t0, t1, why in axis_data.excluded:
            status(f"identify {name}: left out {t0:.2f}..{t1:.2f} s ({why})")
        try:
            fits[name] = fit_axis(axis_data, args.structure, windows, delay_bounds=(0.0, args.delay_max), u_limit=u_limit,
                                  strict=args.strict, disturbances=disturbances)
            # the box `mavtune design --robust` holds: b0 and L each with the other parameters held
            box = conditional_box(axis_data, fits[name], u_limit=u_limit)
            if box is not None:
                fits[name].extra["box_ci"] = {"b0": list(box[0]), "L": list(box[1]),
                                              "how": "95 %, each with the model's other parameters held"}
        except NotIdentifiableError as exc:
            if args.strict:
                raise
            errors[name] = str(exc)
            status(f"identify {name}: not identifiable: {exc}")
        except IdentificationError as exc:
            raise CliError(f"{name}: {exc}") from None
    if not fits:
        raise NotIdentifiableError("; ".join(f"{a}: {m}" for a, m in errors.items()) or "no axis could be identified")
    if args.plot:
        from identification.plot import plot_fits

        plot_fits(data, fits, args.plot, u_limit=None if args.no_u_limit else args.u_limit)
        status(f"identify: plot written to {args.plot}")
    axes = {}
    for name, f in fits.items():
        entry = f.to_dict()
        entry["windows_from"] = windows_used[name]
        axes[name] = entry
    result = {"source": str(args.log), "structure": args.structure or "by the data", "axes": axes}
    if errors:
        result["errors"] = errors
    if args.json:
        emit_json(result)
    else:
        for name, f in fits.items():
            lo, hi = f.b0_ci
            llo, lhi = f.L_ci
            powers = f.model.order + (1 if f.loop == "rate" else 0)  # b0: output unit / s^order per input unit
            print(f"{name:5s} {f.model.describe():40s} b0 [{lo:.4g}, {hi:.4g}] rad/s^{powers} per input unit  "
                  f"L [{llo:.4g}, {lhi:.4g}] s  R^2 {f.fit_r2:.4f}")
            if f.units:
                print(f"      fields: {f.units}")
            for d in f.disturbances:
                print(f"      disturbance: {d.describe()} (+- {d.size_se:.2g}), modelled")
            um = f.unmodelled or {}
            if um.get("significant"):
                bound = (f"the model times 1/({um['tau']:.3g} s + 1) covers a fit one lag richer up to {um['band'][1]:.3g} rad/s"
                         if um.get("tau") is not None else "a fit one lag richer differs by more than a lag can bound")
                print(f"      unmodelled dynamics: {bound}")
            for w in f.warnings:
                print(f"      warning: {w}")
        for name, msg in errors.items():
            print(f"{name:5s} not identifiable: {msg}")
    return 0
