"""Parameters over MAVLink: list, get, verified set, backup/restore, named gain sets.

Every set is retried until the vehicle's echoed ``PARAM_VALUE`` matches the
value asked for (float32 comparison), with bounded retries and monotonic
deadlines; a mismatch is an error naming the parameter (docs/architecture.md, safety rules).
"""

from __future__ import annotations

import json
import math
import struct
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Mapping

from assistant.link import Link, LinkLostError, LinkTimeoutError
from assistant.profiles import VehicleProfile

__all__ = [
    "ParamError",
    "ParamMismatchError",
    "ParamTimeoutError",
    "RestoreError",
    "ParamClient",
    "GainSets",
    "write_backup",
    "read_backup",
]

_REAL32 = 9  # MAV_PARAM_TYPE_REAL32


class ParamError(ValueError):
    """A parameter request is invalid or the vehicle did not store the value."""


class ParamMismatchError(ParamError):
    """The vehicle echoed another value than the one set (refused or clipped)."""


class ParamTimeoutError(TimeoutError):
    """The vehicle did not answer a parameter request in time."""


class RestoreError(RuntimeError):
    """Some parameters could not be put back; ``names`` lists those that may hold new values."""

    def __init__(self, message: str, names: list[str]) -> None:
        super().__init__(message)
        self.names = names


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


class ParamClient:
    """The MAVLink parameter protocol against the link's vehicle.

    Parameters
    ----------
    link : Link
        An open link with a vehicle heard (``wait_vehicle`` done).
    timeout : float, optional
        Wait for each reply, in s (wall, monotonic). Default 1 (a lossy link
        with 200 ms each way still answers in time).
    retries : int, optional
        Attempts per get/set before giving up. Default 6.

    Attributes
    ----------
    touched : set of str
        Every parameter a ``PARAM_SET`` was sent for (its value may have changed).
    """

    def __init__(self, link: Link, *, timeout: float = 1.0, retries: int = 6) -> None:
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        if retries < 1:
            raise ValueError(f"retries must be >= 1, got {retries}")
        self.link = link
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.history: list[dict[str, Any]] = []  # every verified set: name, value
        self.touched: set[str] = set()

    @staticmethod
    def _name_bytes(name: str) -> bytes:
        if not name or len(name) > 16 or not name.isascii():
            raise ParamError(f"parameter name must be 1-16 ASCII characters, got {name!r}")
        return name.encode("ascii")

    def get(self, name: str) -> float:
        """Read one parameter (``PARAM_REQUEST_READ`` by name)."""
        raw = self._name_bytes(name)
        enc = self.link.encoder
        with self.link.subscribe("PARAM_VALUE", lambda m: m.param_id == name) as sub:
            for _ in range(self.retries):
                self.link.send(enc.param_request_read_encode(self.link.target_system, self.link.target_component, raw, -1))
                try:
                    return float(sub.get(self.timeout).param_value)
                except LinkTimeoutError:
                    continue
        raise ParamTimeoutError(f"parameter {name}: no PARAM_VALUE after {self.retries} requests (unknown name?)")

    def get_many(self, names: Iterable[str]) -> dict[str, float]:
        """Read several parameters by name."""
        return {name: self.get(name) for name in names}

    def set(self, name: str, value: float) -> float:
        """Set one parameter and verify the echo; returns the stored value.

        Raises
        ------
        ParamMismatchError
            The vehicle kept echoing another value (out of bounds, refused).
        ParamTimeoutError
            No echo at all.
        """
        raw = self._name_bytes(name)
        value = float(value)
        if not math.isfinite(value):
            raise ParamError(f"parameter {name}: value must be finite, got {value!r}")
        want = _f32(value)
        enc = self.link.encoder
        last_echo: float | None = None
        with self.link.subscribe("PARAM_VALUE", lambda m: m.param_id == name) as sub:
            for _ in range(self.retries):
                self.touched.add(name)
                self.link.send(enc.param_set_encode(self.link.target_system, self.link.target_component, raw, want, _REAL32))
                try:
                    echo = float(sub.get(self.timeout).param_value)
                except LinkTimeoutError:
                    continue
                if _f32(echo) == want:
                    self.history.append({"name": name, "value": echo})
                    return echo
                last_echo = echo  # refused (or a stale echo): try again, bounded
        if last_echo is None:
            raise ParamTimeoutError(f"parameter {name}: no PARAM_VALUE echo after {self.retries} tries")
        raise ParamMismatchError(f"parameter {name}: vehicle stored {last_echo:.6g}, not {value:.6g} "
                                 f"(refused or out of bounds) after {self.retries} tries")

    def set_many(self, values: Mapping[str, float]) -> dict[str, float]:
        """Set several parameters, each verified; stops at the first failure."""
        return {name: self.set(name, v) for name, v in values.items()}

    def list(self, timeout: float = 10.0) -> dict[str, float]:
        """All parameters (``PARAM_REQUEST_LIST``, then missing indices by ``PARAM_REQUEST_READ``).

        Parameters
        ----------
        timeout : float, optional
            Overall deadline in s (monotonic). Default 10.
        """
        deadline = time.monotonic() + timeout
        enc = self.link.encoder
        by_index: dict[int, tuple[str, float]] = {}
        count: int | None = None
        with self.link.subscribe("PARAM_VALUE") as sub:
            self.link.send(enc.param_request_list_encode(self.link.target_system, self.link.target_component))
            rounds = 0
            while count is None or len(by_index) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    got = len(by_index)
                    raise ParamTimeoutError(f"parameter list incomplete: {got} of {count if count is not None else '?'} "
                                            f"after {timeout:g} s")
                try:
                    msg = sub.get(min(remaining, self.timeout))
                except LinkTimeoutError:
                    rounds += 1
                    if count is None:
                        if rounds > self.retries:
                            raise ParamTimeoutError("no answer to PARAM_REQUEST_LIST") from None
                        self.link.send(enc.param_request_list_encode(self.link.target_system, self.link.target_component))
                        continue
                    for index in [i for i in range(count) if i not in by_index][:20]:
                        self.link.send(enc.param_request_read_encode(self.link.target_system, self.link.target_component,
                                                                     b"", index))
                    continue
                count = int(msg.param_count)
                if 0 <= msg.param_index < count:
                    by_index[int(msg.param_index)] = (msg.param_id, float(msg.param_value))
        return dict(sorted(by_index.values()))


def write_backup(path: str | Path, params: Mapping[str, float], *, source: str = "") -> Path:
    """Write a parameter backup as JSON (``{"created", "source", "params"}``); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"created": datetime.now(timezone.utc).isoformat(timespec="seconds"), "source": source,
           "params": {k: float(v) for k, v in params.items()}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)  # atomic: a crash never leaves half a backup
    return path


def read_backup(path: str | Path) -> dict[str, float]:
    """Read a backup written by :func:`write_backup`."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParamError(f"backup file {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ParamError(f"backup file {path} is not JSON: {exc}") from None
    params = doc.get("params") if isinstance(doc, dict) else None
    if not isinstance(params, dict) or not params:
        raise ParamError(f"backup file {path} has no 'params' object")
    out = {}
    for name, value in params.items():
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParamError(f"backup file {path}: {name} is not a finite number")
        out[str(name)] = float(value)
    return out


class GainSets:
    """Named gain sets (``original``, ``test``, ``tuned``...) per axis, pushed with one call.

    ``snapshot`` reads every parameter the profile may change on the axes and
    writes the JSON backup *before* any change; ``apply("original")`` restores it.

    Parameters
    ----------
    client : ParamClient
        Parameter access to the vehicle.
    axes : iterable of str
        Axes mavtune may touch.
    backup_path : str or Path
        Where the backup JSON goes.
    profile : VehicleProfile
        The vehicle's parameter names, bounds and gain mapping.
    """

    def __init__(self, client: ParamClient, axes: Iterable[str], backup_path: str | Path, *,
                 profile: VehicleProfile) -> None:
        self.client = client
        self.profile = profile
        self.axes = tuple(profile.check_axis(a) for a in axes)
        self.backup_path = Path(backup_path)
        self.sets: dict[str, dict[str, dict[str, float]]] = {}

    def snapshot(self) -> dict[str, float]:
        """Read and back up every parameter mavtune may touch; stores the ``original`` set."""
        params = self.client.get_many(self.profile.all_param_names(self.axes))
        write_backup(self.backup_path, params, source=self.client.link.url)
        self.sets["original"] = {a: self.profile.params_to_gains(a, params) for a in self.axes}
        return params

    def store(self, name: str, axis: str, gains: Mapping[str, float]) -> None:
        """Remember ``gains`` (PID2DOF fields) as set ``name`` for ``axis``."""
        self.sets.setdefault(name, {})[self.profile.check_axis(axis)] = {k: float(v) for k, v in gains.items()}

    def get(self, name: str, axis: str) -> dict[str, float]:
        try:
            return dict(self.sets[name][axis])
        except KeyError:
            raise ParamError(f"no gain set {name!r} for axis {axis}") from None

    def apply(self, name: str, axes: Iterable[str] | None = None) -> dict[str, float]:
        """Push set ``name`` for ``axes`` (default: every axis the set has), each value verified."""
        if "original" not in self.sets:
            raise ParamError("no backup yet: call snapshot() before changing any gain")
        chosen = tuple(axes) if axes is not None else tuple(self.sets.get(name, {}))
        values: dict[str, float] = {}
        for axis in chosen:
            values.update(self.profile.gains_to_params(axis, self.get(name, axis)))
        problems = self.profile.check_params(values)
        if problems:
            raise ParamError(f"gain set {name!r}: " + "; ".join(problems))
        return self.client.set_many(values)

    def restore(self, deadline_s: float = 20.0) -> dict[str, float]:
        """Put back the ``original`` value of every parameter this client may have changed.

        Rides out a link cut: a lost link or an unanswered set is retried until
        ``deadline_s`` (wall s, monotonic) has passed.

        Raises
        ------
        RestoreError
            Naming every parameter that may still hold a new value.
        """
        if "original" not in self.sets:
            raise ParamError("no backup yet: nothing to restore")
        originals: dict[str, float] = {}
        for axis in self.axes:
            originals.update(self.profile.gains_to_params(axis, self.get("original", axis)))
        pending = {n: v for n, v in originals.items() if n in self.client.touched}
        done: dict[str, float] = {}
        last_error = ""
        end = time.monotonic() + deadline_s
        while pending and time.monotonic() < end:
            name, value = next(iter(pending.items()))
            try:
                done[name] = self.client.set(name, value)
                del pending[name]
            except LinkLostError as exc:
                last_error = str(exc)
                try:
                    self.client.link.wait_alive(min(1.0, max(0.0, end - time.monotonic())))
                except LinkLostError:
                    continue  # still cut: try again until the deadline
            except ParamTimeoutError as exc:
                last_error = str(exc)
            except ParamMismatchError as exc:
                last_error = str(exc)
                break  # the vehicle refuses its own original value: retrying cannot help
        if pending:
            names = sorted(pending)
            raise RestoreError(f"could not restore {', '.join(names)} (may hold new values; last error: {last_error})",
                               names)
        return done
