"""Options and argument checks the ``mavtune`` commands share (connection, axes, design settings)."""

from __future__ import annotations

import argparse
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from cli.common import CliError
from contract import AXES

__all__ = ["parse_connect_url", "parse_axes", "positive", "parse_T", "utc_stamp", "add_design_options",
           "design_settings", "make_link", "add_vehicle_option", "AxisValues", "axis_values"]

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
        if axis not in AXES:
            raise CliError(f"--axes: {axis!r} is not one of roll, pitch, yaw")
    if len(set(axes)) != len(axes):
        raise CliError(f"--axes: repeated axis in {text!r}")
    return axes


@dataclass(frozen=True)
class AxisValues:
    """A bound given per axis: ``--ms-max roll=2.2,pitch=4.5`` (``default``: a bare number among them, the other axes')."""

    default: float | None
    axes: dict[str, float]


def axis_values(flag: str) -> Callable[[str], "float | AxisValues"]:
    """The argparse type of a bound that may be given per axis: ``1.6``, ``roll=2.2,pitch=4.5`` or ``1.6,pitch=4.5``.

    A bare number alone is returned as a float; with ``AXIS=VALUE`` items an :class:`AxisValues`.
    """

    def parse(text: str) -> "float | AxisValues":
        default: float | None = None
        per: dict[str, float] = {}
        for item in (part.strip() for part in text.split(",")):
            if not item:
                continue
            name, sep, value = item.partition("=")
            try:
                number = float(value if sep else name)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{value if sep else name!r} is not a number (give VALUE or "
                                                 f"AXIS=VALUE,...; e.g. {flag} roll=2.2,pitch=4.5)") from None
            if not sep:
                if default is not None:
                    raise argparse.ArgumentTypeError(f"two values for the other axes in {text!r}")
                default = number
                continue
            axis = name.strip().lower()
            if axis not in AXES:
                raise argparse.ArgumentTypeError(f"{axis!r} is not one of {', '.join(AXES)} in {text!r}")
            if axis in per:
                raise argparse.ArgumentTypeError(f"{axis} given twice in {text!r}")
            per[axis] = number
        if not per:
            if default is None:
                raise argparse.ArgumentTypeError(f"no value in {text!r}")
            return default
        return AxisValues(default=default, axes=per)

    return parse


def positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise CliError(f"{name}: must be a finite number {'>=' if allow_zero else '>'} 0, got {value}")
    return value


def parse_T(text: str) -> Any:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise CliError(f"--T: {text!r} is neither 'auto' nor a number") from None
    return positive("--T", value)


def utc_stamp() -> str:
    return datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")


def add_design_options(p: argparse.ArgumentParser, *, vehicle_defaults: bool = False) -> None:
    """``--settling``, ``--delta``, ``--T``, ``--method``, ``--(no-)robust``, ``--log-dir``, ``--no-report``.

    With ``vehicle_defaults`` (``tune``, ``demo``) an option left out is ``None`` and the connected
    vehicle's default applies (``assistant.vehicles.VehicleProfile.resolve_options``).
    """
    unset = vehicle_defaults
    p.add_argument("--settling", type=float, default=None if unset else 3.0, metavar="S",
                   help="set-point settling time, s (default " + (_per_vehicle("settling") if unset else "3") + ")")
    p.add_argument("--delta", type=float, default=None if unset else 1.0, metavar="D",
                   help="H-infinity disturbance rejection level (default 1)")
    p.add_argument("--T", default=None if unset else "auto", metavar="auto|VALUE",
                   help="UDE filter time constant, s (the paper's design at that T), or auto (default)")
    p.add_argument("--method", choices=("ude-opt", "paper"), default=None,
                   help="ude-opt: the paper's structure with IAE_d minimized under Ms, noise and margin bounds "
                        "(default); paper: Table 1 with the LMI choice of T")
    p.add_argument("--robust", dest="robust", action=argparse.BooleanOptionalAction, default=None if unset else True,
                   help="hold the constraints at the corners of the identified 95 %% (b0, L) box too; --no-robust: "
                        "design for the identified model only (default " + (_per_vehicle("robust") if unset else "robust") + ")")
    p.add_argument("--log-dir", default="logs", metavar="DIR", help="where the log, backup and report go (default logs/)")
    p.add_argument("--no-report", action="store_true", help="do not write the HTML report")


def _per_vehicle(dest: str) -> str:
    """``hover 5, arducopter 10``: each vehicle's default of tune option ``dest`` (its own or the generic one)."""
    from assistant.vehicles import PROFILES
    from assistant.vehicles.tune_options import GENERIC_DEFAULTS

    def text(v: Any) -> str:
        if isinstance(v, bool):
            return "on" if v else "off"
        return f"{v:g}" if isinstance(v, float) else str(v)

    values = {name: cls.tune_defaults.get(dest, GENERIC_DEFAULTS[dest]) for name, cls in PROFILES.items()}
    if len(set(map(str, values.values()))) == 1:
        return text(next(iter(values.values())))
    return ", ".join(f"{name} {text(v)}" for name, v in values.items())


def add_vehicle_option(p: argparse.ArgumentParser) -> None:
    """``--vehicle auto|NAME``: the vehicle profile (default: detected from the heartbeat)."""
    from assistant.vehicles import PROFILES

    p.add_argument("--vehicle", default="auto", choices=("auto", *PROFILES),
                   help="vehicle profile: auto (from the heartbeat; default) or " + ", ".join(PROFILES))


def design_settings(args: Any) -> Any:
    """``--settling``, ``--delta``, ``--T``, ``--method``, ``--robust`` (an argparse namespace or a mapping), checked."""
    from assistant.pipeline import DesignSettings

    def get(key: str) -> Any:
        return args[key] if isinstance(args, dict) else getattr(args, key)

    try:
        T = parse_T(str(get("T")))
        method = get("method") or ("paper" if T != "auto" else "ude-opt")
        if method == "ude-opt" and T != "auto":
            raise CliError("--T fixes the paper's design: add --method paper (or leave T automatic)")
        return DesignSettings(settling=positive("--settling", float(get("settling"))), delta=positive("--delta", float(get("delta"))),
                              T=T, method=method, robust=bool(get("robust")) and method == "ude-opt")
    except ValueError as exc:
        raise CliError(str(exc)) from None


def make_link(args: argparse.Namespace, url: str) -> Any:
    from assistant.link import Link
    from contract import read_signing_key

    key = None
    if getattr(args, "signing_key", None):
        try:
            key = read_signing_key(args.signing_key)
        except FileNotFoundError:
            raise CliError(f"--signing-key: {args.signing_key} does not exist") from None
        except (OSError, ValueError) as exc:
            raise CliError(f"--signing-key: {exc}") from None
    if getattr(args, "connect_timeout", None) is not None:
        positive("--connect-timeout", args.connect_timeout)
    # 5 missed heartbeats (not 3): a loaded 2-core machine can starve the simulator for seconds
    return Link(url, signing_key=key, lost_after=5.0)
