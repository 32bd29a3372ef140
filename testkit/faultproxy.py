"""A fault-injecting UDP proxy for loopback tests and benchmarks.

The proxy sits between a *client* (the assistant, pymavlink, a ground station)
and a *vehicle* (the SITL), both on 127.0.0.1, and forwards datagrams in both
directions through a seeded fault model: loss, delay and jitter, duplication,
reordering, bit-flip corruption, and cutting the link for a while or for good.
The faults can be changed from the test while traffic flows::

    with FaultProxy(vehicle=("127.0.0.1", sitl_port), seed=1, loss=0.2, delay=0.2) as proxy:
        url = f"udpout:127.0.0.1:{proxy.client_port}"   # what the assistant connects to
        ...
        proxy.cut()            # drop everything, both ways
        proxy.restore()
        proxy.set(loss=0.0, direction="up")
        print(proxy.counters())

Directions: ``"up"`` is client -> vehicle, ``"down"`` is vehicle -> client.

The vehicle side is either a known address (a SITL started with
``--link udpin:127.0.0.1:0``: pass ``vehicle=(host, port)``) or learned from
the first datagram that reaches :attr:`vehicle_port` (a SITL started with
``--link udpout:127.0.0.1:<vehicle_port>``: pass ``vehicle=None``). The client
side is always learned: replies go to whoever sent the last datagram to
:attr:`client_port`.

The forwarding thread has a bounded lifetime (``lifetime`` seconds, monotonic
clock) and stops at :meth:`close`, at the end of a ``with`` block, or when the
lifetime runs out, whichever comes first.
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, replace

__all__ = ["FaultConfig", "FaultProxy", "free_udp_port", "mavlink_msgid", "mavlink_msgids"]

LOOPBACK = "127.0.0.1"
_DIRECTIONS = ("up", "down")
# Datagrams read per socket per loop turn: bounds the work done between two
# scheduling decisions so that delivery deadlines stay accurate.
_READ_BURST = 256
_MAX_DATAGRAM = 65535


def free_udp_port() -> int:
    """Return a UDP port on 127.0.0.1 that was free a moment ago (bind port 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class FaultConfig:
    """The fault model of one direction.

    Parameters
    ----------
    loss : float, default 0.0
        Probability that a datagram is dropped (0 .. 1).
    delay : float, default 0.0
        Fixed one-way delay added to every datagram, s.
    jitter : float, default 0.0
        Half-width of a uniform random delay added on top of ``delay``, s
        (the total delay is clipped at 0).
    duplicate : float, default 0.0
        Probability that a datagram is delivered twice (0 .. 1).
    reorder : float, default 0.0
        Probability that a datagram is held back by ``reorder_delay`` so that
        later ones overtake it (0 .. 1).
    reorder_delay : float, default 0.05
        Extra delay of a held-back datagram, s.
    corrupt : float, default 0.0
        Probability that a datagram has ``corrupt_bits`` random bits flipped (0 .. 1).
    corrupt_bits : int, default 1
        Number of distinct bits flipped in a corrupted datagram (>= 1).
    late_msgid : int or None, default None
        MAVLink message id whose datagrams arrive late: every datagram carrying a frame
        of this id gets ``late_delay`` on top (e.g. 22, PARAM_VALUE: echoes that come
        after the client's per-parameter timeout).
    late_delay : float, default 0.0
        Extra delay of those datagrams, s.
    """

    loss: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay: float = 0.05
    corrupt: float = 0.0
    corrupt_bits: int = 1
    late_msgid: int | None = None
    late_delay: float = 0.0

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        if self.late_msgid is not None and not (isinstance(self.late_msgid, int) and 0 <= self.late_msgid < 1 << 24):
            raise ValueError(f"late_msgid must be a MAVLink message id (0 .. 2^24 - 1) or None, got {self.late_msgid!r}")
        for name in ("delay", "jitter", "reorder_delay", "late_delay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v < 3600.0):
                raise ValueError(f"{name} must be a duration in s in [0, 3600), got {v!r}")
        if not (isinstance(self.corrupt_bits, int) and self.corrupt_bits >= 1):
            raise ValueError(f"corrupt_bits must be an integer >= 1, got {self.corrupt_bits!r}")


_COUNTER_NAMES = (
    "received",  # datagrams read from the sending side
    "forwarded",  # datagrams written to the receiving side (copies included)
    "dropped_loss",
    "dropped_cut",
    "dropped_no_peer",  # nobody to send to yet (e.g. no client has spoken)
    "duplicated",
    "reordered",
    "corrupted",
    "late",  # datagrams held by late_delay (late_msgid)
    "send_errors",  # sendto() refused by the OS (counted, not hidden)
)


class FaultProxy:
    """A seeded, fault-injecting UDP proxy between a client and a vehicle on loopback.

    Parameters
    ----------
    vehicle : tuple (host, port) or None, default None
        Address of the vehicle (a UDP server). ``None``: learn it from the
        first datagram received on :attr:`vehicle_port`.
    seed : int, default 0
        Seed of the fault model. Each direction has its own generator (seeded
        from ``seed``) and draws the same number of random numbers per
        datagram whatever the outcome, so a given sequence of datagrams meets
        the same faults on every run.
    lifetime : float, default 300.0
        The forwarding thread stops after this many seconds, monotonic clock.
    start : bool, default True
        Start the forwarding thread at once.
    **faults
        Initial :class:`FaultConfig` fields, applied to both directions.

    Attributes
    ----------
    client_port : int
        The port on 127.0.0.1 the client sends to.
    vehicle_port : int
        The local port the proxy uses towards the vehicle (the vehicle sends here).
    """

    def __init__(self, vehicle=None, *, seed: int = 0, lifetime: float = 300.0, start: bool = True, **faults):
        if vehicle is not None:
            host, port = vehicle
            if host != LOOPBACK:
                raise ValueError(f"vehicle must be on {LOOPBACK}, got {host!r}")
            if not (isinstance(port, int) and 0 < port < 65536):
                raise ValueError(f"vehicle port must be in 1..65535, got {port!r}")
        if not (isinstance(lifetime, (int, float)) and 0 < lifetime <= 3600):
            raise ValueError(f"lifetime must be in (0, 3600] s, got {lifetime!r}")
        config = FaultConfig(**faults)
        self._lock = threading.Lock()
        self._config = {d: config for d in _DIRECTIONS}
        self._rng = {d: random.Random(f"{seed}:{d}") for d in _DIRECTIONS}
        self._counters = {d: dict.fromkeys(_COUNTER_NAMES, 0) for d in _DIRECTIONS}
        self._cut_until: float | None = None  # monotonic time; inf = for good
        self._cut_count = 0
        self._trigger: dict | None = None  # see cut_when
        self._queue: list = []  # heap of (due, order, direction, payload)
        self._order = 0
        self._client_sock = self._bound_socket()
        self._vehicle_sock = self._bound_socket()
        self._client_addr = None
        self._vehicle_addr = tuple(vehicle) if vehicle is not None else None
        self._lifetime = float(lifetime)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="FaultProxy", daemon=True)
        self._error: BaseException | None = None
        if start:
            self.start()

    @staticmethod
    def _bound_socket() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind((LOOPBACK, 0))
        s.setblocking(False)
        return s

    # -- public API -------------------------------------------------------

    @property
    def client_port(self) -> int:
        return self._client_sock.getsockname()[1]

    @property
    def vehicle_port(self) -> int:
        return self._vehicle_sock.getsockname()[1]

    @property
    def client_url(self) -> str:
        """The pymavlink URL a client uses to reach the vehicle through the proxy."""
        return f"udpout:{LOOPBACK}:{self.client_port}"

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def start(self) -> None:
        """Start the forwarding thread (once)."""
        self._deadline = time.monotonic() + self._lifetime
        self._thread.start()

    def set(self, direction: str = "both", **faults) -> None:
        """Change fault-model fields at run time, e.g. ``set(loss=0.2)``, ``set(delay=0.1, direction="down")``.

        Fields not named keep their value. Datagrams already scheduled keep their delivery time.
        """
        with self._lock:
            for d in self._directions(direction):
                self._config[d] = replace(self._config[d], **faults)

    def config(self, direction: str) -> FaultConfig:
        """The fault model in force for ``direction`` (``"up"`` or ``"down"``)."""
        (d,) = self._directions(direction)
        with self._lock:
            return self._config[d]

    def cut(self, duration: float | None = None) -> None:
        """Drop every datagram, both ways, for ``duration`` s (``None``: until :meth:`restore`).

        Datagrams already in flight (delayed) are dropped too: a cut link carries nothing.
        """
        if duration is not None and not (isinstance(duration, (int, float)) and 0 < duration < 3600):
            raise ValueError(f"duration must be in (0, 3600) s or None, got {duration!r}")
        with self._lock:
            now = time.monotonic()
            self._cut_until = float("inf") if duration is None else now + duration
            self._cut_count += 1

    def cut_when(self, predicate, *, after: int = 1, duration: float | None = None, direction: str = "up") -> threading.Event:
        """Arm a cut that starts at the ``after``-th datagram of ``direction`` for which ``predicate(payload)`` is true.

        That datagram is the first one dropped, so a test can cut a link in the
        middle of a parameter push (see :func:`mavlink_msgid`). Returns an event
        set when the cut starts. One trigger at a time; a new call replaces it.
        """
        if not (isinstance(after, int) and after >= 1):
            raise ValueError(f"after must be an integer >= 1, got {after!r}")
        if duration is not None and not (isinstance(duration, (int, float)) and 0 < duration < 3600):
            raise ValueError(f"duration must be in (0, 3600) s or None, got {duration!r}")
        (d,) = self._directions(direction)
        event = threading.Event()
        with self._lock:
            self._trigger = {"predicate": predicate, "left": after, "duration": duration, "direction": d, "event": event}
        return event

    def restore(self) -> None:
        """End a cut at once."""
        with self._lock:
            self._cut_until = None

    @property
    def is_cut(self) -> bool:
        with self._lock:
            return self._is_cut(time.monotonic())

    def counters(self) -> dict:
        """What the proxy did so far: ``{"up": {...}, "down": {...}, "cuts": n}`` (a copy)."""
        with self._lock:
            out = {d: dict(c) for d, c in self._counters.items()}
            out["cuts"] = self._cut_count
            return out

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread (joined within ``timeout`` s) and close both sockets. Idempotent.

        Raises
        ------
        RuntimeError
            If the forwarding thread died of an unexpected error (re-raised here
            so that a test cannot pass over a broken proxy).
        """
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        for s in (self._client_sock, self._vehicle_sock):
            s.close()
        if self._thread.is_alive():
            raise RuntimeError(f"FaultProxy thread did not stop within {timeout} s")
        if self._error is not None:
            raise RuntimeError(f"FaultProxy thread failed: {self._error!r}") from self._error

    def __enter__(self) -> "FaultProxy":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals --------------------------------------------------------

    @staticmethod
    def _directions(direction: str):
        if direction == "both":
            return _DIRECTIONS
        if direction in _DIRECTIONS:
            return (direction,)
        raise ValueError(f"direction must be 'up', 'down' or 'both', got {direction!r}")

    def _is_cut(self, now: float) -> bool:
        if self._cut_until is None:
            return False
        if now >= self._cut_until:
            self._cut_until = None
            return False
        return True

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - kept and re-raised by close()
            self._error = exc

    def _loop(self) -> None:
        socks = [self._client_sock, self._vehicle_sock]
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= self._deadline:
                return
            timeout = min(0.02, self._deadline - now)
            if self._queue:
                timeout = max(0.0, min(timeout, self._queue[0][0] - now))
            readable, _, _ = select.select(socks, [], [], timeout)
            for sock in readable:
                self._read(sock)
            self._deliver_due(time.monotonic())

    def _read(self, sock: socket.socket) -> None:
        direction = "up" if sock is self._client_sock else "down"
        for _ in range(_READ_BURST):
            try:
                payload, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                # ICMP port-unreachable from an earlier send: the peer is not there (yet).
                with self._lock:
                    self._counters["up" if direction == "down" else "down"]["send_errors"] += 1
                continue
            if direction == "up":
                self._client_addr = addr
            elif self._vehicle_addr is None:
                self._vehicle_addr = addr
            self._admit(direction, payload, time.monotonic())

    def _admit(self, direction: str, payload: bytes, now: float) -> None:
        with self._lock:
            cfg = self._config[direction]
            counters = self._counters[direction]
            rng = self._rng[direction]
            counters["received"] += 1
            # Fixed number of draws per datagram: the fault pattern depends only on the seed and the datagram count.
            u_loss, u_dup, u_reorder, u_corrupt = rng.random(), rng.random(), rng.random(), rng.random()
            jitters = (rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0))
            bit_seed = rng.getrandbits(64)
            trigger = self._trigger
            if trigger is not None and trigger["direction"] == direction and trigger["predicate"](payload):
                trigger["left"] -= 1
                if trigger["left"] == 0:
                    self._trigger = None
                    self._cut_until = float("inf") if trigger["duration"] is None else now + trigger["duration"]
                    self._cut_count += 1
                    trigger["event"].set()
            if self._is_cut(now):
                counters["dropped_cut"] += 1
                return
            if u_loss < cfg.loss:
                counters["dropped_loss"] += 1
                return
            if u_corrupt < cfg.corrupt and payload:
                payload = _flip_bits(payload, cfg.corrupt_bits, random.Random(bit_seed))
                counters["corrupted"] += 1
            extra = 0.0
            if u_reorder < cfg.reorder:
                extra = cfg.reorder_delay
                counters["reordered"] += 1
            if cfg.late_msgid is not None and cfg.late_delay > 0 and cfg.late_msgid in mavlink_msgids(payload):
                extra += cfg.late_delay
                counters["late"] += 1
            copies = 2 if u_dup < cfg.duplicate else 1
            if copies == 2:
                counters["duplicated"] += 1
            for k in range(copies):
                due = now + max(0.0, cfg.delay + cfg.jitter * jitters[k]) + extra
                self._order += 1
                heapq.heappush(self._queue, (due, self._order, direction, payload))

    def _deliver_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, payload = heapq.heappop(self._queue)
            with self._lock:
                counters = self._counters[direction]
                if self._is_cut(now):
                    counters["dropped_cut"] += 1
                    continue
            if direction == "up":
                sock, addr = self._vehicle_sock, self._vehicle_addr
            else:
                sock, addr = self._client_sock, self._client_addr
            if addr is None:
                with self._lock:
                    counters["dropped_no_peer"] += 1
                continue
            try:
                sock.sendto(payload, addr)
            except OSError:
                # Full buffer or peer gone: counted, the datagram is lost like on a real link.
                with self._lock:
                    counters["send_errors"] += 1
                continue
            with self._lock:
                counters["forwarded"] += 1


def mavlink_msgid(payload: bytes) -> int | None:
    """Message id of the first MAVLink frame of a datagram (v2 or v1), or None if it does not start with one."""
    if len(payload) >= 10 and payload[0] == 0xFD:
        return payload[7] | (payload[8] << 8) | (payload[9] << 16)
    if len(payload) >= 6 and payload[0] == 0xFE:
        return payload[5]
    return None


def mavlink_msgids(payload: bytes) -> list[int]:
    """Message ids of every MAVLink frame packed in a datagram (v2 and v1), in order; stops at junk."""
    ids, i = [], 0
    while i < len(payload):
        if payload[i] == 0xFD and i + 10 <= len(payload):
            signed = payload[i + 2] & 0x01
            ids.append(payload[i + 7] | (payload[i + 8] << 8) | (payload[i + 9] << 16))
            i += 12 + payload[i + 1] + (13 if signed else 0)
        elif payload[i] == 0xFE and i + 6 <= len(payload):
            ids.append(payload[i + 5])
            i += 8 + payload[i + 1]
        else:
            break
    return ids


def _flip_bits(payload: bytes, nbits: int, rng: random.Random) -> bytes:
    """Return ``payload`` with ``min(nbits, 8*len)`` distinct bits flipped."""
    data = bytearray(payload)
    for bit in rng.sample(range(8 * len(data)), min(nbits, 8 * len(data))):
        data[bit >> 3] ^= 1 << (bit & 7)
    return bytes(data)
