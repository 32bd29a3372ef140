"""Readers: the only I/O of the package. Each returns ``{axis: StepData}``.

Formats, recognised by content (the extension only breaks ties):
CSV (header row; ``t,u,y`` by default, optional ``r`` and ``d``), MCAP as
written by our SITL and assistant (``/pid/<axis>``, schema
``mavtune.AxisControl``), MAVLink telemetry logs (``.tlog``) and ArduPilot
DataFlash logs (``.bin``) through pymavlink. Unit conversion is the only
arithmetic done here.
"""

from __future__ import annotations

import csv
import json
import math
from array import array
from pathlib import Path
from typing import Iterable

import numpy as np

from identification.data import AXES, StepData, from_arrays, wanted_axes
from identification.exceptions import LogReadError

__all__ = ["read_log", "read_csv", "read_mcap", "sniff_format"]

_MCAP_MAGIC = b"\x89MCAP"
_DATAFLASH_MAGIC = b"\xa3\x95"
_ULOG_MAGIC = b"ULog\x01\x12\x35"


def sniff_format(path: Path) -> str:
    """``csv``, ``mcap``, ``tlog``, ``bin`` or ``ulog`` from the first bytes of the file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise LogReadError(f"{path}: cannot open ({exc.strerror or exc})") from None
    if not head:
        raise LogReadError(f"{path}: empty file")
    if head.startswith(_MCAP_MAGIC):
        return "mcap"
    if head.startswith(_DATAFLASH_MAGIC):
        return "bin"
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    if len(head) > 9 and head[8] in (0xFE, 0xFD):  # 8-byte µs time stamp, then a MAVLink 1/2 frame
        return "tlog"
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff")  # a byte-order mark is not part of the header
    first_line = text.splitlines()[0] if text.strip() else ""
    if "," in first_line and first_line.isprintable():  # a header row of names (U+FFFD marks binary)
        if "\ufffd" not in first_line:
            return "csv"
    suffix = path.suffix.lower()
    raise LogReadError(
        f"{path}: not a recognised log format (expected CSV with a header row, MCAP, MAVLink .tlog, DataFlash .bin or PX4 .ulg"
        + (f"; the '{suffix}' extension does not match the content)" if suffix else ")")
    )


def read_log(
    path: str | Path,
    axis: str | None = None,
    *,
    time: str = "t",
    input: str = "u",  # noqa: A002 - the CLI's --input
    output: str = "y",
    setpoint: str = "r",
    disturbance: str = "d",
    loop: str = "auto",
) -> dict[str, StepData]:
    """Read the step data of one or all axes from a log file.

    Parameters
    ----------
    path : str or Path
        A CSV, MCAP, MAVLink ``.tlog`` or DataFlash ``.bin`` file (format by content).
    axis : {"roll", "pitch", "yaw", "all"} or None, optional
        Axis to read. Default ``None``: every axis the log has. A CSV holds
        one axis, returned under ``axis`` (``roll`` when ``None``/``all``).
    time, input, output, setpoint, disturbance : str, optional
        CSV column names. Defaults ``t``, ``u``, ``y``, ``r``, ``d`` (the last
        two optional).
    loop : {"auto", "rate", "angle"}, optional
        Which loop of an on-board log to read: ``rate`` (rate-controller
        output -> body rate, rad/s) or ``angle`` (-> attitude, rad).
        Default ``"auto"``: the rate loop where the log has it (DataFlash
        ``RATE``/``PIDx``, PX4 ULog), else the angle (CSV, MCAP, tlog).

    Returns
    -------
    dict of str to StepData

    Raises
    ------
    LogReadError
        Missing, empty, truncated or unrecognised file; missing columns,
        topics or messages; non-numeric values.
    """
    path = Path(path)
    if path.is_dir():
        raise LogReadError(f"{path}: is a directory, not a log file")
    if not path.is_file():
        raise LogReadError(f"{path}: no such file")
    if loop not in ("auto", "rate", "angle"):
        raise LogReadError(f"loop must be auto, rate or angle; got {loop!r}")
    kind = sniff_format(path)
    if kind in ("csv", "mcap", "tlog") and loop == "rate":
        raise LogReadError(f"{path}: a {kind} log holds the angle loop only (loop='rate' needs a DataFlash .bin or a PX4 .ulg)")
    if kind == "csv":
        label = axis if axis in AXES else "roll"
        return {label: read_csv(path, time=time, input=input, output=output, setpoint=setpoint, disturbance=disturbance, axis=label)}
    if kind == "mcap":
        return read_mcap(path, axis)
    if kind == "ulog":
        from identification.readers_ulog import read_ulog  # pyulog: only for ULog files

        return read_ulog(path, axis, loop=loop)
    from identification.readers_mavlink import read_dataflash, read_tlog  # pymavlink is heavy: only for MAVLink logs

    if kind == "tlog":
        return read_tlog(path, axis)
    return read_dataflash(path, axis, loop=loop)


_MAX_LINE = 65536  # characters; a longer CSV line is not step data


def _bounded_lines(fh, path: Path):
    """Lines of a text file, refusing any longer than ``_MAX_LINE`` without reading it whole."""
    for number in range(1, 1 << 62):  # bounded by the file: stops at its end
        line = fh.readline(_MAX_LINE)
        if not line:
            return
        if len(line) == _MAX_LINE and not line.endswith("\n"):
            raise LogReadError(f"{path}: line {number} is longer than {_MAX_LINE} characters: not a CSV of samples")
        yield line


def read_csv(
    path: str | Path,
    *,
    time: str = "t",
    input: str = "u",  # noqa: A002
    output: str = "y",
    setpoint: str = "r",
    disturbance: str = "d",
    axis: str = "roll",
) -> StepData:
    """One axis from a CSV file: header row, time in s, input in V, output in rad (docs/architecture.md)."""
    path = Path(path)
    named = {"time": time, "input": input, "output": output}
    if len(set(named.values())) < 3:
        raise LogReadError(f"{path}: the time, input and output columns must differ, got {named}")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = csv.reader(_bounded_lines(fh, path))
            header = next((row for row in rows if any(cell.strip() for cell in row)), None)
            if header is None:
                raise LogReadError(f"{path}: empty CSV file")
            header = [h.strip() for h in header]
            missing = [c for c in (time, input, output) if c not in header]
            if missing:
                raise LogReadError(
                    f"{path}: missing column(s) {', '.join(missing)}; the header has {', '.join(header)} "
                    "(choose with --time/--input/--output)"
                )
            names = [time, input, output] + [c for c in (setpoint, disturbance) if c in header]
            index = {c: header.index(c) for c in names}
            cols = {c: array("d") for c in names}  # 8 bytes a value: memory bounded by the data, not the text
            for row in rows:
                if not any(cell.strip() for cell in row):
                    continue
                line = rows.line_num
                for c in names:
                    try:
                        value = float(row[index[c]])
                    except IndexError:
                        raise LogReadError(f"{path}: line {line} has no '{c}' value") from None
                    except ValueError:
                        raise LogReadError(f"{path}: line {line}, column '{c}': {row[index[c]][:40]!r} is not a number") from None
                    if not math.isfinite(value):
                        raise LogReadError(f"{path}: line {line}, column '{c}': {row[index[c]]!r} is not finite")
                    cols[c].append(value)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise LogReadError(f"{path}: not a readable CSV file ({exc})") from None
    if len(cols[time]) < 2:
        raise LogReadError(f"{path}: fewer than 2 data rows")
    t = np.frombuffer(cols[time], dtype=float)
    if np.any(np.diff(t) <= 0):
        raise LogReadError(f"{path}: column '{time}' is not strictly increasing")
    units = f"u = column '{input}' (V); y = column '{output}' (rad)" + (f"; r = column '{setpoint}' (rad)" if setpoint in cols else "")
    return from_arrays(
        t, cols[input], cols[output], cols.get(setpoint), cols.get(disturbance), axis=axis, source=str(path), units=units
    )


def _mcap_messages(path: Path, topics: Iterable[str]):
    from mcap.reader import make_reader  # noqa: PLC0415 - keep the import local to the reader

    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(topics=list(topics)):
                yield (schema.name if schema else ""), channel.topic, message.log_time, message.data
    except LogReadError:
        raise
    except Exception as exc:  # noqa: BLE001 - mcap raises many types for a damaged file; all mean "cannot read"
        raise LogReadError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None


def read_mcap(path: str | Path, axis: str | None = None) -> dict[str, StepData]:
    """Axes from an MCAP log: ``/pid/<axis>`` messages (``mavtune.AxisControl``, JSON).

    ``t`` (s) is the message's ``t`` field (``log_time`` in ns when absent),
    ``y = achieved`` (rad), ``u`` (V), ``r = desired`` (rad), ``d`` (V).
    """
    path = Path(path)
    wanted = wanted_axes(axis)
    topics = {f"/pid/{a}": a for a in wanted}
    fields: dict[str, dict[str, list[float]]] = {a: {k: [] for k in ("t", "y", "u", "r", "d")} for a in wanted}
    for schema, topic, log_time, raw in _mcap_messages(path, topics):
        try:
            msg = json.loads(raw)
            if not isinstance(msg, dict):
                raise TypeError(f"a JSON {type(msg).__name__}, not an object")
            row = fields[topics[topic]]
            row["t"].append(float(msg.get("t", log_time * 1e-9)))
            row["y"].append(float(msg["achieved"]))
            row["u"].append(float(msg["u"]))
            row["r"].append(float(msg.get("desired", math.nan)))
            row["d"].append(float(msg.get("d", 0.0)))
        except (ValueError, KeyError, TypeError) as exc:
            raise LogReadError(f"{path}: bad {topic} message ({schema or 'no schema'}): {type(exc).__name__} {exc}") from None
    out = {}
    for a in wanted:
        row = fields[a]
        if len(row["t"]) < 2:
            continue
        r = np.asarray(row["r"])
        d = np.asarray(row["d"])
        out[a] = from_arrays(row["t"], row["u"], row["y"], None if np.isnan(r).any() else r, d if np.any(d) else None, a, str(path),
                             units=f"u = /pid/{a}.u + d (V); y = /pid/{a}.achieved (rad); r = /pid/{a}.desired (rad)")
    if not out:
        raise LogReadError(f"{path}: no /pid/{'|'.join(wanted)} messages (schema mavtune.AxisControl) in this MCAP file")
    return out
