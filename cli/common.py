"""Helpers every ``mavtune`` subcommand shares: one-line errors, JSON output, progress on stderr."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, is_dataclass
from enum import Enum
from typing import Any, NoReturn

__all__ = ["CliError", "OneLineParser", "add_json_flag", "emit_json", "first_line", "jsonable", "status", "to_float_list"]


class CliError(ValueError):
    """Bad command-line input; printed as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit 2), not usage + message."""

    def error(self, message: str) -> NoReturn:  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message (its type name when the message is empty): one-line errors."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """Add ``--json``: print exactly one JSON object on stdout and nothing else there."""
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout (progress stays on stderr)")


def jsonable(obj: Any) -> Any:
    """Convert dataclasses, numpy scalars/arrays, enums and non-finite floats (to null) for ``json.dumps``."""
    if is_dataclass(obj) and not isinstance(obj, type):
        to_dict = getattr(obj, "to_dict", None)
        return jsonable(to_dict() if callable(to_dict) else asdict(obj))
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy arrays and scalars
        return jsonable(obj.tolist())
    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def emit_json(obj: Any) -> None:
    """Print ``obj`` as one JSON object on stdout (strict JSON: NaN/inf become null)."""
    sys.stdout.write(json.dumps(jsonable(obj), allow_nan=False, indent=2) + "\n")
    sys.stdout.flush()


def status(message: str) -> None:
    """A progress line on stderr (never on stdout, which belongs to results)."""
    sys.stderr.write(message + "\n")
    sys.stderr.flush()


def to_float_list(name: str, values: list[str]) -> list[float]:
    """Parse numbers given on the command line, naming the option in the error."""
    out = []
    for v in values:
        try:
            f = float(v)
        except ValueError:
            raise CliError(f"{name}: {v!r} is not a number") from None
        if not math.isfinite(f):
            raise CliError(f"{name}: {v!r} is not finite")
        out.append(f)
    return out
