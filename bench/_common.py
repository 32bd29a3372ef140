"""Shared helpers of the benchmarks: true test processes, Skogestad's half rule, timing, tables, JSON.

The bench scripts run as modules from the repository root (``python -m bench.quality``), so
``bench._common``, ``testkit`` and the packages all import from there.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"

__all__ = ["ROOT", "RESULTS", "TrueProcess", "half_rule", "median_time", "print_table", "write_json", "fmt"]


@dataclass(frozen=True)
class TrueProcess:
    """A test process in factored form ``K e^{-Ls} prod(1 - z s) / (s^m prod(tau s + 1) prod(tu s - 1))``.

    The attributes ``num``, ``den`` (python-control order, highest power first) and ``L`` are
    what :func:`tuning.loop_margins` and :func:`tuning.simulate_closed_loop` read of a plant,
    so the true higher-order process goes through the same margins (exact delay) and the same
    delay-buffer simulation as the reduced models do.

    Parameters
    ----------
    name, family : str
        Label and class (``lag-dominant``, ``balanced``, ``delay-dominant``, ``integrating``,
        ``higher-order``, ``non-minimum-phase``, ``unstable``, ``paper``).
    K : float
        Gain (static gain for stable processes; velocity gain for integrating ones).
    lags : tuple of float
        Stable time constants ``tau`` of ``(tau s + 1)`` factors, s.
    L : float
        True delay, s. Default 0.
    integrators : int
        Poles at the origin. Default 0.
    unstable : tuple of float
        Time constants ``tu`` of unstable ``(tu s - 1)`` factors, s.
    rhp_zeros : tuple of float
        Inverse-response times ``z`` of ``(1 - z s)`` numerator factors, s.
    note : str
        Where the process comes from (e.g. ``paper Example 1``).
    """

    name: str
    family: str
    K: float
    lags: tuple = ()
    L: float = 0.0
    integrators: int = 0
    unstable: tuple = ()
    rhp_zeros: tuple = ()
    note: str = ""

    @property
    def num(self) -> list[float]:
        p = np.array([self.K], dtype=float)
        for z in self.rhp_zeros:
            p = np.polymul(p, [-z, 1.0])
        return [float(v) for v in p]

    @property
    def den(self) -> list[float]:
        p = np.array([1.0])
        for _ in range(self.integrators):
            p = np.polymul(p, [1.0, 0.0])
        for tau in self.lags:
            p = np.polymul(p, [tau, 1.0])
        for tu in self.unstable:
            p = np.polymul(p, [tu, -1.0])
        return [float(v) for v in p]

    @property
    def order(self) -> int:
        return len(self.den) - 1

    def describe(self) -> str:
        parts = [f"{self.K:g}"]
        parts += [f"(1-{z:g}s)" for z in self.rhp_zeros]
        den = ["s"] * self.integrators + [f"({t:g}s+1)" for t in self.lags] + [f"({t:g}s-1)" for t in self.unstable]
        txt = "".join(parts) + ("/" + "".join(den) if den else "")
        return txt + (f" e^-{self.L:g}s" if self.L > 0 else "")


def half_rule(proc: TrueProcess, order: int = 2):
    """Skogestad's half rule: the FOPTD (``order=1``) or SOPTD (``order=2``) model of ``proc``.

    The largest stable lags are kept (the last kept one gets half of the first neglected), the
    other half and all smaller lags go into the delay, and each inverse-response time ``z`` of a
    ``(1 - z s)`` zero is added to the delay (Skogestad 2003, sec. 3). Integrators and unstable
    poles are kept exactly; each one takes one of the ``order`` slots.

    Returns
    -------
    identification.PlantModel
    """
    from identification import PlantModel

    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    lags = sorted(proc.lags, reverse=True)
    exact = proc.integrators + len(proc.unstable)
    if exact > order:
        raise ValueError(f"{proc.name}: {exact} integrators/unstable poles do not fit an order-{order} model")
    slots = order - exact
    theta = proc.L + sum(proc.rhp_zeros)
    kept = list(lags[:slots])
    rest = lags[slots:]
    if rest:
        if kept:
            kept[-1] += rest[0] / 2.0
            theta += rest[0] / 2.0
        else:
            theta += rest[0]
        theta += sum(rest[1:])
    den = np.array([1.0])
    for _ in range(proc.integrators):
        den = np.polymul(den, [1.0, 0.0])
    for tau in kept:
        den = np.polymul(den, [tau, 1.0])
    for tu in proc.unstable:
        den = np.polymul(den, [tu, -1.0])
    if len(den) - 1 < order:  # fewer dynamics than slots: a lower-order model
        order = len(den) - 1
    return PlantModel.from_tf([proc.K], list(den), delay=float(theta))


def median_time(fn, repeats: int, *, warmup: int = 1) -> dict:
    """Median, min and max wall time of ``fn()`` over ``repeats`` runs after ``warmup`` runs (s)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": repeats}


def fmt(x, spec: str = ".3g") -> str:
    """A number for a table: ``-`` for None, ``nan``/``inf`` spelled out."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)):
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return format(x, spec)
    return str(x)


def print_table(rows: list[dict], columns: list[tuple[str, str, str]], *, file=None) -> None:
    """Print ``rows`` as an aligned table; ``columns`` are ``(key, header, format)``."""
    file = file or sys.stdout
    cells = [[h for _, h, _ in columns]] + [[fmt(r.get(k), f) for k, _, f in columns] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    for i, line in enumerate(cells):
        print("  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(line, widths))), file=file)
        if i == 0:
            print("  ".join("-" * w for w in widths), file=file)


def _clean(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return _clean(obj.item())
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(name: str, data: dict, out: Path | None = None) -> Path:
    """Write ``data`` (non-finite floats as strings) to ``bench/results/<name>.json`` or ``out``."""
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(data), indent=2) + "\n")
    return path


def mavlink_frames(data: bytes) -> list[int]:
    """Message ids of the MAVLink 1/2 frames packed in one datagram (walks the length fields, no CRC check)."""
    ids, i, n = [], 0, len(data)
    while i + 8 <= n:
        magic, length = data[i], data[i + 1]
        if magic == 0xFD and i + 12 <= n:
            ids.append(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
            i += 12 + length + (13 if data[i + 2] & 0x01 else 0)
        elif magic == 0xFE:
            ids.append(data[i + 5])
            i += 8 + length
        else:
            break  # not a frame start: count what was parsed
    return ids


class CountingRelay:
    """A UDP relay on loopback that counts the MAVLink messages each way (``up`` client->vehicle, ``down`` back).

    The client sends to ``client_port`` (``udpout:127.0.0.1:<client_port>``); the relay forwards to the
    vehicle at ``vehicle`` (a SITL with ``--link udpin:127.0.0.1:0``) and back to the last client address.
    The forwarding thread stops at :meth:`close` or after ``lifetime`` s (monotonic), whichever comes first.
    """

    def __init__(self, vehicle: tuple[str, int], *, lifetime: float = 600.0):
        import socket
        import threading

        self.vehicle = vehicle
        self._client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._client.bind(("127.0.0.1", 0))
        self._up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._up.bind(("127.0.0.1", 0))
        self.client_port = self._client.getsockname()[1]
        self.counts = {"up": {"datagrams": 0, "messages": 0, "bytes": 0}, "down": {"datagrams": 0, "messages": 0, "bytes": 0}}
        self.by_id = {"up": {}, "down": {}}
        self._deadline = time.monotonic() + lifetime
        self._stop = threading.Event()
        self._client_addr = None
        self._thread = threading.Thread(target=self._run, name="counting-relay", daemon=True)
        self._thread.start()

    def _count(self, direction: str, data: bytes) -> None:
        ids = mavlink_frames(data)
        c = self.counts[direction]
        c["datagrams"] += 1
        c["messages"] += len(ids)
        c["bytes"] += len(data)
        table = self.by_id[direction]
        for i in ids:
            table[i] = table.get(i, 0) + 1

    def _run(self) -> None:
        import select

        socks = [self._client, self._up]
        while not self._stop.is_set() and time.monotonic() < self._deadline:
            ready, _, _ = select.select(socks, [], [], 0.05)
            for s in ready:
                for _ in range(256):  # bounded burst per socket per turn
                    try:
                        data, addr = s.recvfrom(65535, 0x40)  # MSG_DONTWAIT
                    except BlockingIOError:
                        break
                    if s is self._client:
                        self._client_addr = addr
                        self._count("up", data)
                        self._up.sendto(data, self.vehicle)
                    elif self._client_addr is not None:
                        self._count("down", data)
                        self._client.sendto(data, self._client_addr)

    def close(self) -> dict:
        """Stop the thread, close the sockets, return the counts."""
        self._stop.set()
        self._thread.join(5.0)
        self._client.close()
        self._up.close()
        return self.counts

    def __enter__(self) -> "CountingRelay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
