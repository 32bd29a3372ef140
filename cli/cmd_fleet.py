"""``mavtune fleet``: analyse many logs in parallel on Dask; the fleet table (CSV, Parquet) and an HTML fleet report."""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import Any

from cli.common import CliError, add_json_flag, emit_json, status
from cli.options import add_design_options, design_settings, utc_stamp

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``fleet`` to the ``mavtune`` parser."""
    p = subparsers.add_parser("fleet", help="analyse many logs in parallel (Dask): fleet table and report",
                              description="Analyse every log of PATH... (files, folders, globs, fsspec URLs; .BIN, .ulg, "
                                          ".tlog, .mcap) as `mavtune analyze` does, one Dask task per log, and write the "
                                          "fleet table (CSV and Parquet) and an HTML report with outliers flagged.")
    p.add_argument("paths", nargs="+", metavar="PATH", help="log files, folders (searched recursively), globs or fsspec URLs")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="a running dask.distributed scheduler (default: a local cluster of worker processes)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local cluster size (default: the machine's cores); refused with --scheduler")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="results cached by file hash, one JSON per log (default LOG_DIR/fleet-cache)")
    p.add_argument("--out", default=None, metavar="DIR", help="where the table and report go (default LOG_DIR)")
    p.add_argument("--vehicle-pattern", default=None, metavar="REGEX",
                   help="file-name regular expression with groups vehicle and date (default: the name before a date "
                        "YYYYMMDD[-HHMMSS]; else the folder name)")
    p.add_argument("--no-propose", action="store_true",
                   help="identify and score only, no designs (a drift check; about 10x cheaper per log)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_design_options(p)
    add_json_flag(p)
    p.set_defaults(func=_cmd_fleet)


def _check(args: argparse.Namespace) -> None:
    if args.scheduler is not None:
        if not re.fullmatch(r"(tcp|tls|inproc|ucx)://[^\s/]+(:\d+)?/?", args.scheduler):
            raise CliError(f"--scheduler: {args.scheduler!r} is not a scheduler address such as tcp://127.0.0.1:8786")
        if args.workers is not None:
            raise CliError("--workers sizes the local cluster: a remote scheduler's workers are started with `dask worker`")
    if args.workers is not None and not 1 <= args.workers <= 1024:
        raise CliError(f"--workers: {args.workers} is not in 1..1024")
    if args.vehicle_pattern is not None:
        try:
            rx = re.compile(args.vehicle_pattern)
        except re.error as exc:
            raise CliError(f"--vehicle-pattern: not a regular expression ({exc})") from None
        if "vehicle" not in rx.groupindex:
            raise CliError("--vehicle-pattern: needs a group (?P<vehicle>...) (and optionally (?P<date>...))")


def _cmd_fleet(args: argparse.Namespace) -> int:
    _check(args)
    settings = design_settings(args)
    from assistant.fleet import FleetError, expand_paths, fleet_table, flagged_vehicles, run_fleet, write_table
    from assistant.fleet.task import VEHICLE_PATTERN

    try:
        paths = expand_paths(args.paths)
        out_dir = Path(args.out or args.log_dir)
        cache = Path(args.cache_dir) if args.cache_dir else Path(args.log_dir) / "fleet-cache"
        progress = not args.no_progress and (sys.stderr.isatty() or bool(os.environ.get("MAVTUNE_PROGRESS")))
        if not args.json:
            status(f"mavtune fleet: {len(paths)} logs, " + (f"scheduler {args.scheduler}" if args.scheduler else "local cluster"))
        run = run_fleet(paths, settings, cache_dir=cache, scheduler=args.scheduler, workers=args.workers,
                        pattern=args.vehicle_pattern or VEHICLE_PATTERN, progress=progress,
                        propose=not args.no_propose)
    except FleetError as exc:
        raise CliError(str(exc)) from None
    df = fleet_table(run.records)
    flags = flagged_vehicles(df)
    stamp = utc_stamp()
    files = write_table(df, out_dir, stem=f"fleet-{stamp}")
    logs = df.drop_duplicates("file")
    out: dict[str, Any] = {"command": "fleet", "logs": len(paths), "rows": len(df), "vehicles": int(logs["vehicle"].nunique()),
                           "status": {str(k): int(v) for k, v in logs["status"].value_counts().items()},
                           "computed": run.computed, "cached": run.cached, "workers": run.workers, "scheduler": run.scheduler,
                           "wall_s": run.wall_s, "phases": run.phases, "flagged": flags, "cache_dir": str(cache), **files}
    if not args.no_report:
        from assistant.fleet.fleet_report import write_fleet_report
        from assistant.fleet.table import RULES

        try:
            out["report"] = str(write_fleet_report(out_dir / f"fleet-{stamp}.html", df, flags, out, RULES))
        except (OSError, ValueError, RuntimeError) as exc:
            status(f"mavtune fleet: report not written: {exc}")
    if args.json:
        emit_json(out)
    else:
        lines = [f"mavtune fleet: {out['logs']} logs of {out['vehicles']} vehicles ({', '.join(f'{k} {v}' for k, v in out['status'].items())}); "
                 f"computed {run.computed}, cached {run.cached}, {run.workers} workers, {run.wall_s:.1f} s"]
        lines += [f"flagged {v}: {'; '.join(why)}" for v, why in flags.items()] or ["flagged: none"]
        lines += [f"table: {files['csv']}, {files['parquet']}"] + ([f"report: {out['report']}"] if out.get("report") else [])
        sys.stdout.write("\n".join(lines) + "\n")
    return 0
