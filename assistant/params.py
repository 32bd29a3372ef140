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
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

from assistant.link import Link, LinkLostError, LinkTimeoutError
from assistant.vehicles.base import VehicleProfile

__all__ = [
    "ParamError",
    "ParamMismatchError",
    "ParamTimeoutError",
    "ParamUnknownError",
    "RestoreError",
    "NoSafeOrderError",
    "ParamClient",
    "PrefixCheck",
    "WriteStep",
    "WritePlan",
    "plan_writes",
    "RestoreReport",
    "GainSets",
    "write_backup",
    "read_backup",
    "decode_value",
    "encode_value",
]

_REAL32 = 9  # MAV_PARAM_TYPE_REAL32
_MAV_AUTOPILOT_PX4 = 12
#: PARAM_REQUEST_READs in flight at once (ArduPilot queues requests it has not answered yet; a short burst fits)
_BURST = 8
_CAP_BYTEWISE = 16  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
_MAV_CMD_REQUEST_MESSAGE = 512
_AUTOPILOT_VERSION = 148
# Integer MAV_PARAM_TYPEs: (struct code, bytes). Bytewise encoding puts the integer's bytes
# (little-endian) at the start of PARAM_VALUE.param_value's four bytes.
_INT_TYPES = {1: ("<B", 1), 2: ("<b", 1), 3: ("<H", 2), 4: ("<h", 2), 5: ("<I", 4), 6: ("<i", 4)}


class ParamError(ValueError):
    """A parameter request is invalid or the vehicle did not store the value."""


class ParamMismatchError(ParamError):
    """The vehicle echoed another value than the one set (refused or clipped)."""


class ParamTimeoutError(TimeoutError):
    """The vehicle did not answer a parameter request in time."""


class ParamUnknownError(ParamError):
    """The vehicle's parameter list has no parameter of that name."""


class RestoreError(RuntimeError):
    """Some parameters could not be put back; ``names`` lists those not (known to be) at the original.

    ``report`` (a :class:`RestoreReport`, or None) holds the vehicle's read-back state per parameter.
    """

    def __init__(self, message: str, names: list[str], report: "RestoreReport | None" = None) -> None:
        super().__init__(message)
        self.names = names
        self.report = report


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


def _value_bytes(msg: Any) -> bytes:
    """The four bytes of ``PARAM_VALUE.param_value`` as received (a float's NaN payload does not survive Python)."""
    buf = bytes(msg.get_msgbuf())
    head = 10 if buf[:1] == b"\xfd" else 6
    raw = buf[head:head + 4]
    return raw if len(raw) == 4 else struct.pack("<f", msg.param_value)


def decode_value(msg: Any, bytewise: bool) -> float:
    """The value a ``PARAM_VALUE`` carries: integers of a bytewise vehicle from the bit pattern, else the float."""
    kind = _INT_TYPES.get(int(msg.param_type))
    if not bytewise or kind is None:
        return float(msg.param_value)
    fmt, size = kind
    return float(struct.unpack(fmt, _value_bytes(msg)[:size])[0])


def encode_value(name: str, value: float, param_type: int, bytewise: bool) -> float:
    """The ``param_value`` float of a ``PARAM_SET`` of ``value``: an integer's bytes for a bytewise vehicle.

    Raises
    ------
    ParamError
        ``value`` is not an integer of the parameter's type, or its bit pattern is a
        signalling NaN (Python cannot carry that float unchanged).
    """
    kind = _INT_TYPES.get(int(param_type))
    if not bytewise or kind is None:
        return _f32(value)
    fmt, size = kind
    if value != int(value):
        raise ParamError(f"parameter {name}: {value!r} is not an integer (its type is integer)")
    try:
        raw = struct.pack(fmt, int(value)).ljust(4, b"\0")
    except struct.error:
        raise ParamError(f"parameter {name}: {int(value)} is out of the range of its integer type") from None
    out = struct.unpack("<f", raw)[0]
    if struct.pack("<f", out) != raw:
        raise ParamError(f"parameter {name}: {int(value)} cannot be sent bytewise (its bit pattern is a signalling NaN)")
    return out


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
        Attempts per get/set before giving up. Default 10: at 20 % loss each way a round trip
        is lost 36 % of the time, and 6 tries left a 24-parameter backup unread in about one
        session in 8 (bench/reliability.py); 10 make that about 1 in 1000.
    bytewise : bool or None, optional
        Whether the vehicle encodes integer parameters bytewise (PX4: the int32 bit pattern in
        the float field) rather than by C cast (ArduPilot: the value as a float). Default
        ``None``: bytewise when the HEARTBEAT says ``MAV_AUTOPILOT_PX4``; :meth:`detect_encoding`
        asks the vehicle's ``AUTOPILOT_VERSION`` capabilities instead.

    Attributes
    ----------
    touched : set of str
        Every parameter a ``PARAM_SET`` was sent for (its value may have changed).
    types : dict of str to int
        The ``MAV_PARAM_TYPE`` of every parameter heard (an integer is sent with its type).
    """

    def __init__(self, link: Link, *, timeout: float = 1.0, retries: int = 10, bytewise: bool | None = None) -> None:
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        if retries < 1:
            raise ValueError(f"retries must be >= 1, got {retries}")
        if bytewise is not None and not isinstance(bytewise, bool):
            raise ValueError(f"bytewise must be True, False or None, got {bytewise!r}")
        self.link = link
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.history: list[dict[str, Any]] = []  # every verified set: name, value
        self.touched: set[str] = set()
        self.types: dict[str, int] = {}
        self._bytewise = bytewise

    @property
    def bytewise(self) -> bool:
        """Whether integers travel bytewise (see the ``bytewise`` parameter)."""
        if self._bytewise is None:
            hb = self.link.vehicle_heartbeat
            return hb is not None and int(hb.autopilot) == _MAV_AUTOPILOT_PX4
        return self._bytewise

    def detect_encoding(self, timeout: float = 3.0) -> bool:
        """Ask ``AUTOPILOT_VERSION`` (MAV_CMD_REQUEST_MESSAGE) whether the vehicle says PARAM_ENCODE_BYTEWISE; returns it.

        Raises
        ------
        ParamTimeoutError
            No AUTOPILOT_VERSION within ``timeout`` s.
        """
        with self.link.subscribe("AUTOPILOT_VERSION") as sub:
            deadline = time.monotonic() + timeout
            while (left := deadline - time.monotonic()) > 0:
                self.link.command_long(_MAV_CMD_REQUEST_MESSAGE, [_AUTOPILOT_VERSION], timeout=min(left, self.timeout),
                                       retries=1, accept_unsupported=True)
                try:
                    msg = sub.get(min(left, self.timeout))
                except LinkTimeoutError:
                    continue
                self._bytewise = bool(int(msg.capabilities) & _CAP_BYTEWISE)
                return self._bytewise
        raise ParamTimeoutError(f"no AUTOPILOT_VERSION within {timeout:g} s")

    def decode(self, msg: Any) -> float:
        """The value of a ``PARAM_VALUE`` (and remember its type)."""
        self.types[msg.param_id] = int(msg.param_type)
        return decode_value(msg, self.bytewise)

    def encode(self, name: str, value: float) -> tuple[float, int]:
        """``(param_value, param_type)`` of a ``PARAM_SET`` of ``value``.

        A bytewise vehicle gets the type as last heard (REAL32 if unknown); any other vehicle the float
        value typed REAL32, as before (it converts by C cast).
        """
        if not self.bytewise:
            return _f32(value), _REAL32
        kind = self.types.get(name, _REAL32)
        return encode_value(name, value, kind, True), kind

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
            for k in range(self.retries):
                self.link.send(enc.param_request_read_encode(self.link.target_system, self.link.target_component, raw, -1))
                try:  # growing waits: a late answer to an earlier request still counts
                    return self.decode(sub.get(self.timeout * min(3.0, 1.5 ** k)))
                except LinkTimeoutError:
                    continue
        raise ParamTimeoutError(f"parameter {name}: no PARAM_VALUE after {self.retries} requests (unknown name?)")

    def get_many(self, names: Iterable[str]) -> dict[str, float]:
        """Read several parameters by name, ``_BURST`` requests in flight at a time.

        One request after the other cost a round trip each: the verify of a two-axis ArduCopter push
        (24 parameters) took 2.4 s of hover. The requests still unanswered are sent again with the
        growing waits of :meth:`get`.

        Raises
        ------
        ParamTimeoutError
            Naming every parameter still unanswered after ``retries`` rounds.
        """
        names = list(dict.fromkeys(names))
        raws = {name: self._name_bytes(name) for name in names}
        wanted = set(names)
        out: dict[str, float] = {}
        enc = self.link.encoder
        with self.link.subscribe("PARAM_VALUE", lambda m: m.param_id in wanted) as sub:
            for k in range(self.retries):
                missing = [n for n in names if n not in out]
                for i in range(0, len(missing), _BURST):
                    chunk = [n for n in missing[i:i + _BURST] if n not in out]
                    for name in chunk:
                        self.link.send(enc.param_request_read_encode(self.link.target_system,
                                                                     self.link.target_component, raws[name], -1))
                    deadline = time.monotonic() + self.timeout * min(3.0, 1.5 ** k)
                    while any(n not in out for n in chunk) and (left := deadline - time.monotonic()) > 0:
                        try:  # a late answer to an earlier request still counts
                            msg = sub.get(left)
                        except LinkTimeoutError:
                            break
                        out.setdefault(msg.param_id, self.decode(msg))
                if len(out) == len(names):
                    break
        missing = [n for n in names if n not in out]
        if missing:
            raise ParamTimeoutError(f"parameters {', '.join(missing)}: no PARAM_VALUE after {self.retries} requests "
                                    "(unknown name?)")
        return {n: out[n] for n in names}

    def get_known(self, names: Iterable[str], *, list_timeout: float = 30.0) -> dict[str, float]:
        """Read parameters by name and tell an unknown name at once (a vehicle does not answer one).

        Each name is asked once, with one wait of ``timeout``; if any stays unanswered the
        vehicle's whole list is read (:meth:`list`, ``list_timeout`` s) and the missing values are
        taken from it.

        Raises
        ------
        ParamUnknownError
            A name is not in the vehicle's list; the message names it, with the closest names.
        """
        import difflib

        names = list(names)
        for name in names:
            self._name_bytes(name)
        saved, self.retries = self.retries, 1
        out: dict[str, float] = {}
        try:
            for name in names:
                try:
                    out[name] = self.get(name)
                except ParamTimeoutError:
                    pass
        finally:
            self.retries = saved
        missing = [n for n in names if n not in out]
        if missing:
            listed = self.list(timeout=list_timeout)
            unknown = [n for n in missing if n not in listed]
            if unknown:
                hints = []
                for n in unknown:
                    close = difflib.get_close_matches(n, listed, n=3, cutoff=0.6)
                    hints.append(f"{n}" + (f" (did you mean {', '.join(close)}?)" if close else ""))
                raise ParamUnknownError(f"no such parameter on the vehicle: {', '.join(hints)} "
                                        f"(its list has {len(listed)} parameters)")
            out.update({n: listed[n] for n in missing})
        return {n: out[n] for n in names}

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
        if self.bytewise and name not in self.types:
            self.get(name)  # an integer must be sent with its type: learn it first
        field_value, kind = self.encode(name, value)
        want = _f32(value)
        enc = self.link.encoder
        last_echo: float | None = None
        with self.link.subscribe("PARAM_VALUE", lambda m: m.param_id == name) as sub:
            for k in range(self.retries):
                self.touched.add(name)
                self.link.send(enc.param_set_encode(self.link.target_system, self.link.target_component, raw, field_value, kind))
                try:  # growing waits, one subscription: an echo later than one wait still counts
                    echo = self.decode(sub.get(self.timeout * min(3.0, 1.5 ** k)))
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
                    by_index[int(msg.param_index)] = (msg.param_id, self.decode(msg))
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


# --- the order of the writes -----------------------------------------------------------------
#
# Gains reach the vehicle one parameter at a time, so every prefix of a write sequence is a
# gain set the vehicle really flies for a moment. ``plan_writes`` chooses an order in which
# every such set passes ``safe`` (the session's check: stable with margins on the identified
# model, by the gate's margin code), going through intermediate sets when no direct order
# exists, and says so when none can be found.


class NoSafeOrderError(ParamError):
    """No order of the writes (even through intermediate sets) keeps every prefix safe."""


@dataclass(frozen=True)
class PrefixCheck:
    """The verdict of ``safe`` on one gain set: ``ok`` and what it was judged on (JSON-ready)."""

    ok: bool
    detail: dict[str, Any] = field(default_factory=dict)


SafeCheck = Callable[[str, Mapping[str, float]], PrefixCheck]


@dataclass(frozen=True)
class WriteStep:
    """Write gain ``key`` of ``axis`` to ``value``; ``check`` judged the gain set after this write."""

    axis: str
    key: str
    value: float
    check: PrefixCheck | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"axis": self.axis, "key": self.key, "value": self.value,
                "check": None if self.check is None else {"ok": self.check.ok, **self.check.detail}}


@dataclass
class WritePlan:
    """An ordered write sequence from ``start`` to ``goal`` gains (per axis).

    Attributes
    ----------
    steps : list of WriteStep
        In order; each carries the check of the gain set it leaves on the vehicle.
    via : list of dict
        Intermediate gain sets passed through (``{"axis", "gains"}``), empty for a direct order.
    safe : bool
        Every prefix passed the check (False only for a best-effort restore order).
    """

    start: dict[str, dict[str, float]]
    goal: dict[str, dict[str, float]]
    steps: list[WriteStep] = field(default_factory=list)
    via: list[dict[str, Any]] = field(default_factory=list)
    safe: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {"steps": [s.to_dict() for s in self.steps], "via": self.via, "safe": self.safe}


def _same(a: float, b: float) -> bool:
    return _f32(a) == _f32(b)


def _midpoint(a: Mapping[str, float], b: Mapping[str, float]) -> dict[str, float]:
    """Halfway from ``a`` to ``b``: geometric for positive pairs (gains scale), arithmetic otherwise."""
    out = {}
    for k, va in a.items():
        vb = b.get(k, va)
        out[k] = math.sqrt(va * vb) if va > 0 and vb > 0 else 0.5 * (va + vb)
    return out


def _order_axis(axis: str, start: Mapping[str, float], goal: Mapping[str, float], safe: SafeCheck,
                budget: list[int]) -> list[WriteStep] | None:
    """A write order of one axis whose every prefix passes ``safe`` (depth-first, best margin first)."""
    keys = [k for k in goal if k in start and not _same(start[k], goal[k])] + [k for k in goal if k not in start]
    memo: dict[frozenset[str], PrefixCheck] = {}
    dead: set[frozenset[str]] = set()

    def check(done: frozenset[str]) -> PrefixCheck:
        if done not in memo:
            budget[0] -= 1
            memo[done] = safe(axis, {**start, **{k: goal[k] for k in done}})
        return memo[done]

    def score(c: PrefixCheck) -> float:
        return float(c.detail.get("score", 0.0))

    def dfs(done: frozenset[str]) -> list[WriteStep] | None:
        if len(done) == len(keys):
            return []
        if done in dead or budget[0] <= 0:
            return None
        options = []
        for k in keys:
            if k not in done:
                c = check(done | {k})
                if c.ok:
                    options.append((score(c), k, c))
        for _, k, c in sorted(options, key=lambda o: -o[0]):
            rest = dfs(done | {k})
            if rest is not None:
                return [WriteStep(axis, k, float(goal[k]), c), *rest]
        dead.add(done)
        return None

    return dfs(frozenset())


def plan_writes(start: Mapping[str, Mapping[str, float]], goal: Mapping[str, Mapping[str, float]],
                safe: SafeCheck | None, *, best_effort: bool = False, max_depth: int = 2,
                max_checks: int = 600) -> WritePlan:
    """Order the writes from ``start`` to ``goal`` gains so that every prefix passes ``safe``.

    Axes are written one after the other (the others hold their start or goal set, both
    checked). Within an axis, the order is searched depth first over the sets of gains
    already written, the prefix with the best margin score first; when no order exists,
    the axis goes through the midpoint set (geometric for positive gains), recursively
    up to ``max_depth`` levels.

    Parameters
    ----------
    start, goal : mapping axis -> {gain: value}
        The gains the vehicle holds and the gains wanted.
    safe : callable or None
        ``safe(axis, gains) -> PrefixCheck``; ``None`` (no model to check on) writes in
        the goal's key order, unchecked.
    best_effort : bool, optional
        When no safe order exists, return the goal's key order marked ``safe=False``
        instead of raising (a restore must still put the originals back). Default False.
    max_depth : int, optional
        Levels of intermediate sets tried. Default 2.
    max_checks : int, optional
        Calls of ``safe`` allowed per axis (each is one margin computation). Default 600.

    Raises
    ------
    NoSafeOrderError
        ``best_effort`` is False and an axis has no safe order.
    """
    plan = WritePlan(start={a: dict(g) for a, g in start.items()}, goal={a: dict(g) for a, g in goal.items()})
    for axis, target in goal.items():
        begin = dict(start.get(axis, {}))
        if safe is None:
            plan.steps += [WriteStep(axis, k, float(v)) for k, v in target.items()
                           if k not in begin or not _same(begin[k], v)]
            continue
        budget = [max_checks]
        steps = _plan_axis(axis, begin, dict(target), safe, max_depth, budget, plan.via)
        if steps is None:
            if not best_effort:
                raise NoSafeOrderError(f"{axis}: no order of the writes keeps every intermediate gain set stable "
                                       f"with margins on the identified model (intermediate sets tried too)")
            plan.safe = False
            steps = [WriteStep(axis, k, float(v), safe(axis, {**begin, **{kk: target[kk] for kk in
                                                                      list(target)[:i + 1]}}))
                     for i, (k, v) in enumerate(target.items())]
            steps = [s for s in steps if s.key not in begin or not _same(begin[s.key], s.value)]
        plan.steps += steps
    return plan


def _plan_axis(axis: str, start: dict[str, float], goal: dict[str, float], safe: SafeCheck, depth: int,
               budget: list[int], via: list[dict[str, Any]]) -> list[WriteStep] | None:
    direct = _order_axis(axis, start, goal, safe, budget)
    if direct is not None or depth <= 0 or budget[0] <= 0:
        return direct
    mid = _midpoint(start, goal)
    budget[0] -= 1
    if not safe(axis, mid).ok:
        return None
    first = _plan_axis(axis, start, mid, safe, depth - 1, budget, via)
    if first is None:
        return None
    second = _plan_axis(axis, mid, goal, safe, depth - 1, budget, via)
    if second is None:
        return None
    via.append({"axis": axis, "gains": mid})
    return first + second


# --- named gain sets, the push and the restore ------------------------------------------------


@dataclass
class RestoreReport:
    """What a restore found on the vehicle, read back per parameter (``None``: no answer).

    Attributes
    ----------
    original : dict
        The backed-up value of every parameter.
    actual : dict
        The value the vehicle answered last, per parameter, after the restore.
    plans : list of WritePlan
        The write orders used (each re-planned from a fresh read-back).
    """

    original: dict[str, float]
    actual: dict[str, float | None]
    plans: list[WritePlan] = field(default_factory=list)

    @property
    def differs(self) -> list[str]:
        """Parameters not (known to be) at their original value."""
        return sorted(n for n, v in self.original.items()
                      if (got := self.actual.get(n)) is None or not _same(got, v))

    @property
    def complete(self) -> bool:
        return not self.differs

    def to_dict(self) -> dict[str, Any]:
        return {"complete": self.complete, "differs": self.differs, "actual": self.actual,
                "plans": [p.to_dict() for p in self.plans]}


class GainSets:
    """Named gain sets (``original``, ``tuned``...) per axis, written in a safe order, restored until true.

    ``snapshot`` reads every parameter the profile may change on the axes and
    writes the JSON backup *before* any change; ``push`` writes a :class:`WritePlan`
    step by step, each verified; ``restore`` reads the vehicle back, writes the
    originals in a safe order and reads back again until they all hold or its own
    budget runs out.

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
                 profile: VehicleProfile, extra: Iterable[str] = ()) -> None:
        self.client = client
        self.profile = profile
        self.axes = tuple(profile.check_axis(a) for a in axes)
        self.backup_path = Path(backup_path)
        self.extra = tuple(extra)
        self.sets: dict[str, dict[str, dict[str, float]]] = {}
        self.known: dict[str, float] = {}  # last value the vehicle confirmed, per parameter
        self.extra_original: dict[str, float] = {}
        self.extra_changed: set[str] = set()

    def snapshot(self) -> dict[str, float]:
        """Read and back up every parameter mavtune may touch; stores the ``original`` set.

        The ``extra`` parameters (those a test sets, not gains: ``GCS_PID_MASK``...) are backed up
        too and put back by :meth:`restore_extra`.
        """
        names = list(dict.fromkeys(self.profile.all_param_names(self.axes) + list(self.extra)))
        params = self.client.get_many(names)
        write_backup(self.backup_path, params, source=self.client.link.url)
        self.sets["original"] = {a: self.profile.params_to_gains(a, params) for a in self.axes}
        self.extra_original = {n: params[n] for n in self.extra}
        self.known.update(params)
        return params

    def set_extra(self, values: Mapping[str, float]) -> dict[str, float]:
        """Set backed-up ``extra`` parameters (a test's own), each verified by its echo."""
        stored = {}
        for name, value in values.items():
            if name not in self.extra_original:
                raise ParamError(f"{name} is not a backed-up test parameter of this session")
            self.extra_changed.add(name)
            self.known.pop(name, None)
            stored[name] = self.known[name] = self.client.set(name, value)
        return stored

    def restore_extra(self) -> dict[str, float]:
        """Put every ``extra`` parameter back to its original, verified; returns those written.

        The vehicle is read back first: a test's flight code may set an extra parameter directly
        (``SIM_ENGINE_MUL`` of a torque step), not through :meth:`set_extra`, and whatever set it,
        the backup's value is what must be left. Those it reads at their original are not written;
        the others are written in the order of ``extra`` (a switch before the value it enables:
        ``SIM_ENGINE_FAIL`` before ``SIM_ENGINE_MUL``).
        """
        names = [n for n in self.extra if n in self.extra_original]
        if not names:
            return {}
        now = self.client.get_many(names)
        back = {n: self.extra_original[n] for n in names
                if n in self.extra_changed or not _same(now[n], self.extra_original[n])}
        stored = {}
        for name, value in back.items():
            self.known.pop(name, None)
            stored[name] = self.known[name] = self.client.set(name, value)
            self.extra_changed.discard(name)
        for name in names:
            self.known.setdefault(name, now[name])
        return stored

    def store(self, name: str, axis: str, gains: Mapping[str, float]) -> None:
        """Remember ``gains`` (the profile's gain fields) as set ``name`` for ``axis``."""
        self.sets.setdefault(name, {})[self.profile.check_axis(axis)] = {k: float(v) for k, v in gains.items()}

    def get(self, name: str, axis: str) -> dict[str, float]:
        try:
            return dict(self.sets[name][axis])
        except KeyError:
            raise ParamError(f"no gain set {name!r} for axis {axis}") from None

    def known_gains(self, axis: str) -> dict[str, float] | None:
        """The gains of ``axis`` the vehicle last confirmed (``None`` if a parameter's value is unknown)."""
        names = self.profile.param_names(axis)
        if any(n not in self.known for n in names):
            return None
        return self.profile.params_to_gains(axis, self.known)

    def push(self, plan: WritePlan) -> dict[str, float]:
        """Write ``plan`` in its order, each value verified by its echo; stops at the first failure."""
        if "original" not in self.sets:
            raise ParamError("no backup yet: call snapshot() before changing any gain")
        for axis, gains in plan.goal.items():
            problems = self.profile.check_gains(axis, gains)
            if problems:
                raise ParamError(f"{axis}: " + "; ".join(problems))
        stored: dict[str, float] = {}
        for step in plan.steps:
            for name, value in self.profile.gains_to_params(step.axis, {step.key: step.value}).items():
                self.known.pop(name, None)  # unknown until the echo says
                stored[name] = self.known[name] = self.client.set(name, value)
        return stored

    def restore(self, safe: SafeCheck | None = None, deadline_s: float = 30.0) -> RestoreReport:
        """Put every parameter of the axes back to its ``original`` value, until the vehicle says so.

        Reads every parameter back, writes those that differ in an order ``safe``
        accepts (:func:`plan_writes`, best effort when none), each confirmed by its
        echo (late echoes count: one subscription spans the whole restore), reads
        everything back again and repeats until all hold or ``deadline_s`` (wall s,
        monotonic; the restore's own budget, apart from the session's) has passed.

        Raises
        ------
        RestoreError
            Naming every parameter whose read-back value is not the original, with
            the vehicle's actual state (``RestoreError.report``).
        """
        if "original" not in self.sets:
            raise ParamError("no backup yet: nothing to restore")
        original: dict[str, float] = {}
        for axis in self.axes:
            original.update(self.profile.gains_to_params(axis, self.get("original", axis)))
        report = RestoreReport(original=original, actual={n: None for n in original})
        end = time.monotonic() + deadline_s
        last_error = ""
        with self.client.link.subscribe("PARAM_VALUE", lambda m: m.param_id in original) as sub:
            while True:
                try:
                    report.actual.update(self._read_back(sub, list(original), end))
                except LinkLostError as exc:
                    last_error = str(exc)
                    if not self._ride_out(end):
                        break
                    continue
                self.known.update({n: v for n, v in report.actual.items() if v is not None})
                if report.complete or time.monotonic() >= end:
                    break
                for axis in self.axes:
                    names = self.profile.param_names(axis)
                    if not any(n in report.differs for n in names):
                        continue
                    now = {n: got for n in names if (got := report.actual[n]) is not None}
                    start = {**self.get("original", axis), **self.profile.params_to_gains(axis, now)}
                    plan = plan_writes({axis: start}, {axis: self.get("original", axis)}, safe, best_effort=True)
                    report.plans.append(plan)
                    try:
                        for step in plan.steps:
                            for name, value in self.profile.gains_to_params(axis, {step.key: step.value}).items():
                                self._write_confirmed(sub, name, value, end)
                    except (ParamTimeoutError, ParamMismatchError) as exc:
                        last_error = str(exc)  # state unknown past this write: read back and plan again
                        break
                    except LinkLostError as exc:
                        last_error = str(exc)
                        self._ride_out(end)
                        break
        if not report.complete:
            differs = report.differs
            unknown = [n for n in differs if report.actual[n] is None]
            wrong = [f"{n}={report.actual[n]:.6g} (original {original[n]:.6g})" for n in differs if n not in unknown]
            state = "; ".join(([f"the vehicle holds {', '.join(wrong)}"] if wrong else [])
                              + ([f"no answer (state unknown) for {', '.join(unknown)}"] if unknown else []))
            raise RestoreError(f"could not restore {', '.join(differs)} within the {deadline_s:g} s restore budget: {state}"
                               + (f" (last error: {last_error})" if last_error else ""), differs, report)
        return report

    # --- restore helpers: one subscription, late answers accepted ----------------------------
    def _ride_out(self, end: float) -> bool:
        """Wait for a cut link to come back (until ``end``); True when it did."""
        try:
            self.client.link.wait_alive(max(0.0, end - time.monotonic()))
            return True
        except LinkLostError:
            return False

    def _waits(self, end: float) -> Iterable[float]:
        """Growing waits (1x, 2x, 4x the client's timeout) until ``end``: a slow link gets its time."""
        wait = self.client.timeout
        while (left := end - time.monotonic()) > 0:
            yield min(wait, left)
            wait = min(2.0 * wait, 4.0 * self.client.timeout)

    def _read_back(self, sub: Any, names: list[str], end: float) -> dict[str, float]:
        """Every parameter of ``names`` as the vehicle answers now (requests repeated for the missing)."""
        enc, link = self.client.link.encoder, self.client.link
        got: dict[str, float] = {}
        for wait in self._waits(end):
            missing = [n for n in names if n not in got]
            if not missing:
                break
            for n in missing:
                link.send(enc.param_request_read_encode(link.target_system, link.target_component,
                                                         self.client._name_bytes(n), -1))
            deadline = time.monotonic() + wait
            while len(got) < len(names) and (left := deadline - time.monotonic()) > 0:
                try:
                    msg = sub.get(left)
                except LinkTimeoutError:
                    break
                got[msg.param_id] = self.client.decode(msg)  # the latest answer is the state
        return got

    def _write_confirmed(self, sub: Any, name: str, value: float, end: float, tries: int = 6) -> float:
        """Set ``name`` and wait (growing waits, late echoes accepted) for an echo of exactly ``value``."""
        enc, link = self.client.link.encoder, self.client.link
        want = _f32(value)
        field_value, kind = self.client.encode(name, value)
        last: float | None = None
        self.known.pop(name, None)
        for k, wait in enumerate(self._waits(end)):
            if k >= tries:
                break
            self.client.touched.add(name)
            link.send(enc.param_set_encode(link.target_system, link.target_component, self.client._name_bytes(name),
                                           field_value, kind))
            deadline = time.monotonic() + wait
            while (left := deadline - time.monotonic()) > 0:
                try:
                    msg = sub.get(left)
                except LinkTimeoutError:
                    break
                if msg.param_id != name:
                    continue
                last = self.client.decode(msg)
                if _f32(last) == want:
                    self.known[name] = last
                    return last
        if last is None:
            raise ParamTimeoutError(f"parameter {name}: no PARAM_VALUE echo of {value:.6g}")
        raise ParamMismatchError(f"parameter {name}: vehicle echoes {last:.6g}, not {value:.6g}")


