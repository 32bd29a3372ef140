"""``mavtune analyze``: identify, propose gains and score the responses of a log, with no vehicle."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from cli.common import CliError, add_json_flag, emit_json, status
from cli.cmd_tune import fmt
from cli.options import add_design_options, design_settings, utc_stamp
from contract import AXES

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``analyze`` to the ``mavtune`` parser."""
    p = subparsers.add_parser("analyze", help="identify, propose gains and score the responses of a log (no vehicle)",
                              description="Offline: identify each axis of an MCAP (ours), CSV, tlog, DataFlash or PX4 ULog log, "
                                      "propose gains, score the tests found.")
    p.add_argument("log", metavar="LOG", help="log file (.mcap, .csv, .tlog, .bin, .ulg)")
    p.add_argument("--axis", default=None, help="one axis only (roll, pitch, yaw); default every axis in the log")
    p.add_argument("--time", default="t", help="CSV time column (default t)")
    p.add_argument("--input", default="u", help="CSV input column (default u)")
    p.add_argument("--output", default="y", help="CSV output column (default y)")
    add_design_options(p)
    add_json_flag(p)
    p.set_defaults(func=_cmd_analyze)


def _cmd_analyze(args: argparse.Namespace) -> int:
    from identification import read_log

    from assistant.analysis import analyze_log

    axis = args.axis
    if axis is not None and axis not in AXES:
        raise CliError(f"--axis: {axis!r} is not one of roll, pitch, yaw")
    settings = design_settings(args)
    data = read_log(args.log, axis, time=args.time, input=args.input, output=args.output)
    live = sys.stderr.isatty() and not args.json  # piped stderr stays one line on error
    out, pipeline = analyze_log(data, settings, progress=(lambda text: status(f"mavtune analyze: {text}")) if live else None)
    if not out["axes"]:
        raise CliError("no axis in the log")
    out = {"command": "analyze", "log": str(args.log), **out}
    out["flight"] = _flight(data, out, args.log)  # every readable log gives a report, identified or not
    if not args.no_report:
        try:
            from assistant.report import write_analyze_report

            path = Path(args.log_dir) / f"analyze-{Path(args.log).stem}-{utc_stamp()}.html"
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
    own = out.get("vehicle")  # a vehicle's log: its proposal is in its own parameters, below
    own_proposal = out.get(own) if own else None
    for axis, o in out["axes"].items():
        if o.get("error"):
            lines.append(f"{axis}: {o['error']}")
            continue
        m, d = o["model"], o.get("design") or {}
        extra = "".join(f" {k}={m[k]:.4g}" for k in ("a0", "a1") if k in m)
        lines.append(f"{axis}: {o.get('loop', 'angle')} loop, model {m.get('structure', 'di')} b0={m['b0']:.4g}{extra} "
                     f"{_delay_text(o.get('delay'), m['L'])} (R²={m['fit_r2']:.3f}); proposed "
                     + (", ".join(f"{k}={d[k]:.4g}" for k in ("Kp", "Ti", "Td", "beta", "N", "alpha", "tau", "T") if k in d)
                        if d else (f"no design ({o['design_error']})" if o.get("design_error") else
                              (_own_pointer(own, own_proposal, axis) if own else "nothing")))
                     + "".join(f"\n   note: {n}" for n in o.get("notes", []) + m.get("warnings", []))
                     + (f"\n   fields: {o['units']}" if o.get("units") else ""))
        for i, s in enumerate(o.get("tests", [])):
            lines.append(f"   test {i + 1} at {s['t_step']:.2f} s: IAE={s['IAE']:.4g} overshoot={s['overshoot_pct']:.1f}% "
                         f"settling={fmt(s['settling_s'], '.2f')} s IAE_d={fmt(s['IAE_d'])}")
    vehicle = out.get("vehicle")
    proposal = out.get(vehicle) if vehicle else None
    if isinstance(proposal, dict) and isinstance(proposal.get("error"), str):
        lines.append(f"{vehicle}: {proposal['error']}")
        proposal = None
    for axis, o in (proposal or {}).items():  # a vehicle's log: the proposal in its own parameters
        if not isinstance(o, dict):
            continue
        m = o.get("model") or {}
        lines.append(f"{vehicle} {axis}: " + (o["error"] if o.get("error") else
                     ", ".join(f"{k}={v:.4g}" for k, v in o["proposed"].items()) +
                     f"  (PM {o['margins_proposed']['PM_deg']:.0f} deg, GM {o['margins_proposed']['GM']:.2f}; "
                     f"designed for {_delay_text(o.get('delay'), m.get('L', float('nan')))})"))
    lines += _flight_lines(out.get("flight") or {})
    if out.get("report"):
        lines.append(f"report: {out['report']}")
    sys.stdout.write("\n".join(lines) + "\n")


def _delay_text(delay: dict[str, float] | None, fallback: float) -> str:
    """The delay the design uses, with its parts: ``L=0.0129 s (fit 0.0117 + hold 0.0012)``."""
    if not delay:
        return f"L={fallback:.4f} s"
    return f"L={delay['design_s']:.4f} s (fit {delay['fit_s']:.4f} + hold {delay['hold_s']:.4f})"


def _own_pointer(own: str, proposal: Any, axis: str) -> str:
    """Where an axis's proposal is on a vehicle's log: its own parameters below, or why there is none."""
    entry = proposal.get(axis) if isinstance(proposal, dict) else None
    if isinstance(entry, dict) and entry.get("proposed"):
        return f"in {own} parameters, below"
    if isinstance(entry, dict) and entry.get("error"):
        return f"no {own} proposal ({entry['error']})"
    if isinstance(proposal, dict) and isinstance(proposal.get("error"), str):
        return f"no {own} proposal (below)"
    return f"no {own} proposal for {axis}"


def _flight(data: Any, out: dict[str, Any], log: str) -> dict[str, Any]:
    from assistant.loghealth import flight_summary

    return flight_summary(data, out, log)


def _flight_lines(flight: dict[str, Any]) -> list[str]:
    """Tracking, rate noise, gains in force and margins per axis; the test to fly where nothing was identified."""
    lines = []
    for axis, f in (flight.get("axes") or {}).items():
        tr, sp, m = f.get("tracking"), f.get("spectrum"), f.get("margins")
        parts = []
        if tr:
            parts.append(f"tracking error rms {tr['rms']:.3g} {tr['unit']} (max {tr['max_abs']:.3g})")
        if sp:
            parts.append(f"rate noise rms {sp['rms']:.3g} rad/s, above {sp['rms_above_hz']:g} Hz {fmt(sp['rms_above'], '.3g')}, "
                         f"peak {fmt(sp['peak_hz'], '.3g')} Hz")
        if f.get("gains"):
            parts.append("gains " + ", ".join(f"{k}={v:.4g}" for k, v in f["gains"].items()))
        if m:
            parts.append(f"margins PM {fmt(m.get('PM_deg'), '.0f')} deg, GM {fmt(m.get('GM'), '.2f')}, Ms {fmt(m.get('Ms'), '.2f')}")
        lines.append(f"{axis} in flight: " + "; ".join(parts))
        if f.get("why_not_identified") != "identified":
            lines.append(f"   to identify {axis}, fly: {f['test']}")
    return lines
