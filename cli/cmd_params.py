"""``mavtune params``: list, get, set (verified), back up or restore the vehicle's parameters."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from cli.common import CliError, add_json_flag, emit_json
from cli.options import add_vehicle_option, make_link, parse_connect_url, utc_stamp

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``params`` to the ``mavtune`` parser."""
    p = subparsers.add_parser("params", help="list, get, set, back up or restore the vehicle's parameters",
                              description="Any parameter of the vehicle by name, sets verified by their echo; an unknown "
                                          "name is refused, named. backup/restore cover every gain the vehicle's profile "
                                          "tunes: HOV_<AX>_* on the Hover SITL, ATC_RAT_*/ATC_ANG_* on ArduCopter "
                                          "(--vehicle, default from the heartbeat).")
    p.add_argument("action", choices=("list", "get", "set", "backup", "restore"))
    p.add_argument("names", nargs="*", metavar="NAME[=VALUE]", help="get: NAME...; set: NAME=VALUE...")
    p.add_argument("--connect", required=True, metavar="URL")
    p.add_argument("--file", metavar="JSON", help="backup file to write (backup) or read (restore)")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="wait for the vehicle's heartbeat, s (default 10)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file")
    add_vehicle_option(p)
    add_json_flag(p)
    p.set_defaults(func=_cmd_params)


def _cmd_params(args: argparse.Namespace) -> int:
    from assistant.params import ParamClient, read_backup, write_backup
    from assistant.vehicles import by_name, detect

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
    link = make_link(args, url)
    with link:
        link.wait_vehicle(args.connect_timeout)
        client = ParamClient(link)
        out: dict[str, Any]
        if args.action == "list":
            values = client.list()
            out = {"params": values}
        elif args.action == "get":
            out = {"params": client.get_known(args.names)}
        elif args.action == "set":
            client.get_known(pairs)  # an unknown name is refused before anything is written
            out = {"params": client.set_many(pairs)}
        elif args.action == "backup":
            path = Path(args.file) if args.file else Path("logs") / f"backup-{utc_stamp()}.json"
            hb = link.vehicle_heartbeat
            profile = detect(hb.autopilot, hb.type) if args.vehicle == "auto" else by_name(args.vehicle)
            values = client.get_many(profile.all_param_names(profile.axes))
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
