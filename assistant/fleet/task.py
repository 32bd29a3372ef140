"""One fleet task: a log (a path or an fsspec URL) read where the worker runs, analysed as ``mavtune analyze`` does.

The task returns plain JSON (so it crosses any Dask transport and is cached as it is): the log's
identity (vehicle, date), its status and, for a readable log, the ``analyze`` JSON with the flight
summary. Every outcome is a record: an unreadable file carries ``status = "unreadable"`` and the
reader's one-line reason; an unexpected failure ``status = "failed"`` and its type and message.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

__all__ = ["CACHE_VERSION", "fingerprint", "analyze_url", "warm", "vehicle_and_date", "is_url", "VEHICLE_PATTERN", "plain",
           "settings_key"]

# Bump when the record's content changes: cached results of older code are then recomputed
# (2: the identification of higher-order records and of unexcited axes; 3: armed tests only, a stream too
# slow for its loop refused, a known vehicle's log proposed in its own parameters, the delay's parts).
CACHE_VERSION = 3
_CHUNK = 1 << 20

#: Default file-name pattern: the vehicle is the name before a date ``YYYYMMDD[-HHMMSS]`` or ``YYYY-MM-DD``.
VEHICLE_PATTERN = r"^(?P<vehicle>.+?)[_-](?P<date>\d{8}(?:[T_-]?\d{6})?|\d{4}-\d{2}-\d{2}(?:[T_ -]\d{2}-?\d{2}-?\d{2})?)"


def is_url(path: str) -> bool:
    """``True`` for an fsspec URL other than a local file (``s3://``, ``http://``, ``memory://``...)."""
    return "://" in path and not path.startswith("file://")


def _local(path: str) -> str:
    return path[len("file://"):] if path.startswith("file://") else path


def fingerprint(path: str) -> dict[str, Any]:
    """SHA-256 and size of the file at ``path`` (read where this runs), or ``error`` when it cannot be read."""
    import fsspec

    h = hashlib.sha256()
    size = 0
    try:
        with fsspec.open(path, "rb") as fh:
            while chunk := fh.read(_CHUNK):
                h.update(chunk)
                size += len(chunk)
    except (OSError, ValueError) as exc:
        return {"path": path, "sha256": None, "bytes": None, "error": f"{path}: cannot read ({exc})"}
    return {"path": path, "sha256": h.hexdigest(), "bytes": size}


def _parse_date(text: str) -> str | None:
    digits = re.sub(r"\D", "", text)
    for fmt, n in (("%Y%m%d%H%M%S", 14), ("%Y%m%d", 8)):
        if len(digits) == n:
            try:
                return datetime.strptime(digits, fmt).replace(tzinfo=timezone.utc).isoformat()
            except ValueError:
                return None
    return None


def vehicle_and_date(path: str, pattern: str = VEHICLE_PATTERN) -> dict[str, Any]:
    """Vehicle and date from the file name (``pattern``'s groups ``vehicle`` and ``date``).

    Without a match the vehicle is the parent folder's name (a folder per vehicle), and the date the
    file's modification time (local files) or ``None``.
    """
    name = Path(_local(path)).name
    stem = name.rsplit(".", 1)[0]
    m = re.search(pattern, stem)
    vehicle = m.group("vehicle") if m and m.groupdict().get("vehicle") else None
    date = _parse_date(m.group("date")) if m and m.groupdict().get("date") else None
    source = "file name"
    if vehicle is None:
        vehicle, source = Path(_local(path)).parent.name or stem, "folder name"
    date_source = "file name"
    if date is None and not is_url(path):
        try:
            date = datetime.fromtimestamp(os.stat(_local(path)).st_mtime, timezone.utc).isoformat()
            date_source = "file time"
        except OSError:
            date_source = "unknown"
    return {"vehicle": vehicle, "vehicle_source": source, "date": date, "date_source": date_source}


def _identity_from_params(kind: str, path: str) -> dict[str, Any]:
    """System id (and a serial where the log has one) from the log's own parameters/info."""
    out: dict[str, Any] = {"sysid": None, "serial": None}
    try:
        if kind == "bin":
            from assistant.loghealth import _dataflash_params

            out["sysid"] = _dataflash_params(Path(path)).get("SYSID_THISMAV")
        elif kind == "ulog":
            from assistant.loghealth import _ulog_header

            params, info = _ulog_header(Path(path))
            out["sysid"] = params.get("MAV_SYS_ID")
            out["serial"] = info.get("sys_uuid")
    except Exception as exc:  # noqa: BLE001 - identity is best effort; the reason is kept in the record
        out["identity_error"] = f"{type(exc).__name__}: {exc}"
    if out["sysid"] is not None:
        out["sysid"] = int(out["sysid"])
    return out


class _NoProposal:
    """The analysis pipeline without its design step: identification, margins of the gains in force, no proposal."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def design(self, *args: Any, **kwargs: Any) -> Any:
        raise ValueError("no proposal: the fleet ran with --no-propose")


def _identify_only(data: dict[str, Any], settings: Any) -> dict[str, Any]:
    """``analyze_log`` without the designs (and so without DataFlash's ``ATC_*`` proposal)."""
    from assistant.analysis import analyze_axis
    from assistant.pipeline import DefaultPipeline

    pipeline = _NoProposal(DefaultPipeline(settings))
    return {"axes": {axis: analyze_axis(axis, steps, settings, pipeline, lambda text: None).to_dict() for axis, steps in data.items()}}


def analyze_url(path: str, settings: Any, *, pattern: str = VEHICLE_PATTERN, sha256: str | None = None,
                propose: bool = True) -> dict[str, Any]:
    """Analyse one log as ``mavtune analyze --no-report --json`` does; returns the fleet record (JSON-ready).

    Parameters
    ----------
    path : str
        Local path or fsspec URL; read on the machine this runs on (a remote URL is copied to a
        temporary local file first, ``simplecache``).
    settings : DesignSettings
        Identification and design settings (``cli.options.design_settings``).
    pattern : str, optional
        File-name regular expression with groups ``vehicle`` and ``date``. Default :data:`VEHICLE_PATTERN`.
    sha256 : str or None, optional
        The file's hash, stored in the record. Default ``None``.
    propose : bool, optional
        Design and propose gains, as ``analyze`` does; ``False`` identifies and scores only (a
        drift check: the b0/L outlier rules use nothing else), ~10x cheaper. Default True.
    """
    import tempfile

    from threadpoolctl import threadpool_limits

    from identification import IdentificationError, read_log
    from identification.readers import sniff_format

    t0, c0 = time.perf_counter(), time.process_time()
    record: dict[str, Any] = {"file": path, "name": Path(_local(path)).name, "sha256": sha256, "cache_version": CACHE_VERSION, "propose": propose,
                              **vehicle_and_date(path, pattern), "worker_pid": os.getpid()}
    tmp = None
    try:
        local = _local(path)
        if is_url(path):
            import fsspec

            tmp = tempfile.TemporaryDirectory(prefix="mavtune-fleet-")
            local = fsspec.open_local(f"simplecache::{path}", simplecache={"cache_storage": tmp.name})
        with threadpool_limits(1):  # one core per task: the cluster's workers are the parallelism
            try:
                kind = sniff_format(Path(local))
                record["kind"] = kind
                data = read_log(local)
            except (IdentificationError, ValueError, OSError) as exc:
                record.update(status="unreadable", reason=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
                return record
            from assistant.analysis import analyze_log
            from assistant.loghealth import flight_summary

            out = analyze_log(data, settings)[0] if propose else _identify_only(data, settings)
            out["flight"] = flight_summary(data, out, local)
            record.update(_identity_from_params(kind, local))
            identified = out["flight"]["identified"]
            record["status"] = "identified" if identified else "not identified"
            record["reason"] = None if identified else "; ".join(f"{a}: {e['error']}" for a, e in out["axes"].items())
            record["analysis"] = plain(out)
    except Exception as exc:  # noqa: BLE001 - a fleet run never fails on one log: the row carries the reason
        record.update(status="failed", reason=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    finally:
        if tmp is not None:
            tmp.cleanup()
        record["seconds"] = time.perf_counter() - t0
        record["cpu_seconds"] = time.process_time() - c0
    return record


def warm() -> float:
    """Import what :func:`analyze_url` imports (identification, analysis, design, readers); returns the seconds it took.

    A new worker pays this on its first task; ``client.run(warm)`` pays it on every worker at once, before a timed run.
    """
    t0 = time.perf_counter()
    import cvxpy  # noqa: F401 - the designs' solver
    import fsspec  # noqa: F401
    from threadpoolctl import threadpool_limits  # noqa: F401

    import assistant.analysis  # noqa: F401
    import assistant.loghealth  # noqa: F401
    import assistant.pipeline  # noqa: F401
    import identification  # noqa: F401
    import identification.readers  # noqa: F401

    return time.perf_counter() - t0


def plain(obj: Any) -> Any:
    """``obj`` as strict JSON types: numpy scalars and arrays to Python, non-finite floats to ``None``."""
    import math

    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if hasattr(obj, "tolist") and callable(obj.tolist):
        return plain(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    return str(obj)


def settings_key(settings: Any, propose: bool = True) -> str:
    """A short hash of the settings and :data:`CACHE_VERSION`: the cache holds one result per (file, settings)."""
    text = repr(sorted(asdict(settings).items())) + f"v{CACHE_VERSION}" + ("" if propose else "-identify-only")
    return hashlib.sha256(text.encode()).hexdigest()[:12]
