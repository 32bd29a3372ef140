"""One MAVLink connection to one vehicle: a reader thread, waiters, heartbeat supervision.

pymavlink's ``mavutil`` provides the transport only (UDP, TCP, serial, chosen by
the connection string); parsing and packing use a MAVLink 2 ``ardupilotmega``
object per direction, so nothing depends on pymavlink's process-wide dialect.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from contract import read_signing_key, signing_timestamp

__all__ = [
    "LinkError",
    "LinkLostError",
    "LinkTimeoutError",
    "CommandRejectedError",
    "Subscription",
    "Link",
    "read_signing_key",
    "GCS_COMPONENT",
]

GCS_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER: what ground stations use
_READ_CHUNK = 65536
_POLL_S = 0.02
_RCVBUF_BYTES = 4 << 20
# Each COMMAND_LONG retry waits 1.5x longer (up to 4x the first wait): a fixed wait barely
# above a slow link's round trip fails again and again (0.5 s against 0.44 s at 200 ms each way).
COMMAND_BACKOFF = 1.5
COMMAND_WAIT_CAP = 4.0

# Replies are never dropped: a subscription of these types only has an unbounded queue
# (what fills it is bounded by what was asked). Everything else is telemetry: bounded,
# the oldest dropped first.
REPLY_TYPES = frozenset({
    "COMMAND_ACK", "PARAM_VALUE", "LOG_ENTRY", "LOG_DATA", "FILE_TRANSFER_PROTOCOL", "AUTOPILOT_VERSION",
    "HOME_POSITION", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST_INT", "STATUSTEXT",
})
TELEMETRY_MAXLEN = 10_000
# A reader that finds more than this many bytes queued at once is behind: it sheds the
# oldest telemetry frames of the backlog before parsing (replies and heartbeats are kept,
# in order), so that a telemetry flood cannot delay a COMMAND_ACK by the time it takes
# to decode seconds of stale ATTITUDE. 64 kB is ~60 datagrams, 0.45 s of the full 100 Hz stream
# at --speed 10 (measured: at 128 kB a reader costing 0.5 ms a PID_TUNING lost PARAM_VALUEs).
BACKLOG_BYTES = 65_536
BACKLOG_KEEP = 32  # newest telemetry frames kept of a shed backlog (vehicle clock, envelope)
_MAX_BATCH = 512  # datagrams read per wake-up
TELEMETRY_MSG_NAMES = (
    "ATTITUDE", "ATTITUDE_TARGET", "ATTITUDE_QUATERNION", "PID_TUNING", "SYS_STATUS", "SYSTEM_TIME",
    "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2",
    "SCALED_IMU3", "HIGHRES_IMU", "SCALED_PRESSURE", "SCALED_PRESSURE2", "RC_CHANNELS", "RC_CHANNELS_RAW",
    "SERVO_OUTPUT_RAW", "VFR_HUD", "NAV_CONTROLLER_OUTPUT", "POSITION_TARGET_LOCAL_NED",
    "POSITION_TARGET_GLOBAL_INT", "BATTERY_STATUS", "VIBRATION", "ESC_TELEMETRY_1_TO_4", "EKF_STATUS_REPORT",
    "AHRS", "AHRS2", "MEMINFO", "POWER_STATUS", "TERRAIN_REPORT", "WIND", "SIMSTATE", "RANGEFINDER",
)


def split_frames(data: bytes) -> list[tuple[int, bytes]] | None:
    """The MAVLink 1/2 frames of one datagram as ``(msgid, frame)``; ``None`` if it is not whole frames."""
    out = []
    pos, n = 0, len(data)
    while pos < n:
        magic = data[pos]
        if magic == 0xFD and pos + 10 <= n:
            length = data[pos + 1] + 12 + (13 if data[pos + 2] & 0x01 else 0)
            msgid = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
        elif magic == 0xFE and pos + 6 <= n:
            length = data[pos + 1] + 8
            msgid = data[pos + 5]
        else:
            return None
        if pos + length > n:
            return None
        out.append((msgid, data[pos:pos + length]))
        pos += length
    return out


class LinkError(ConnectionError):
    """The connection could not be opened or failed."""


class LinkLostError(LinkError):
    """The vehicle stopped sending heartbeats (or the link was closed)."""


class LinkTimeoutError(TimeoutError):
    """An expected message did not arrive before its deadline."""


class CommandRejectedError(LinkError):
    """A COMMAND_LONG was answered by a COMMAND_ACK other than ACCEPTED."""


class _TransportWriter:
    """File-like adapter so that ``MAVLink.send`` writes through the mavutil transport."""

    def __init__(self, transport: Any) -> None:
        self._transport = transport

    def write(self, buf: bytes) -> None:
        self._transport.write(buf)


class Subscription:
    """A bounded queue of messages of given types from the vehicle.

    Created by :meth:`Link.subscribe`; use as a context manager so that it is
    removed from the link when done. ``get`` raises :class:`LinkLostError`
    when the link is lost while waiting.
    """

    def __init__(self, link: "Link", types: frozenset[str], predicate: Callable[[Any], bool] | None,
                 maxlen: int | None):
        self._link = link
        self.types = types
        self._predicate = predicate
        self._queue: deque = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.dropped = 0

    def _offer(self, msg: Any) -> None:
        if self._predicate is not None and not self._predicate(msg):
            return
        with self._cond:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1  # the deque drops the oldest
                self._link.stats["telemetry_dropped"] += 1
            self._queue.append(msg)
            self._cond.notify_all()

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def get(self, timeout: float) -> Any:
        """Next message, waiting at most ``timeout`` s (monotonic).

        Raises
        ------
        LinkTimeoutError
            Nothing arrived in time.
        LinkLostError
            The link was lost or closed while waiting.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._queue:
                self._link.check()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeoutError(f"no {'/'.join(sorted(self.types))} within {timeout:g} s")
                self._cond.wait(min(remaining, 0.1))
            return self._queue.popleft()

    def drain(self) -> list:
        """All queued messages, without waiting."""
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def close(self) -> None:
        self._link._unsubscribe(self)

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass(frozen=True)
class _Target:
    system: int
    component: int


class Link:
    """A MAVLink 2 connection to one vehicle.

    Parameters
    ----------
    url : str
        Connection string as pymavlink knows them: ``udpin:HOST:PORT`` (listen),
        ``udpout:HOST:PORT`` / ``udp:HOST:PORT`` (send first), ``tcp:HOST:PORT``,
        or a serial device (``/dev/ttyACM0``, optionally ``/dev/ttyACM0,57600``).
    baud : int, optional
        Serial baud rate. Default 115200.
    source_system, source_component : int, optional
        Our ids. Defaults 255 and 190 (a ground station).
    target_system : int or None, optional
        The vehicle's system id; ``None`` takes the first autopilot heard. Default ``None``.
    target_component : int, optional
        The vehicle's component id. Default 1 (``MAV_COMP_ID_AUTOPILOT1``).
    signing_key : bytes or None, optional
        32-byte MAVLink 2 signing key; outgoing messages are signed and
        unsigned incoming ones rejected. Default ``None`` (no signing).
    heartbeat_period : float, optional
        Our GCS heartbeat period and the vehicle's expected one, in s (wall). Default 1.
    lost_after : float, optional
        Heartbeat periods without a vehicle heartbeat before the link counts
        as lost. Default 3.
    """

    def __init__(
        self,
        url: str,
        *,
        baud: int = 115200,
        source_system: int = 255,
        source_component: int = GCS_COMPONENT,
        target_system: int | None = None,
        target_component: int = 1,
        signing_key: bytes | None = None,
        heartbeat_period: float = 1.0,
        lost_after: float = 3.0,
    ) -> None:
        if not isinstance(url, str) or not url.strip():
            raise ValueError("url must be a connection string such as udpout:127.0.0.1:14550")
        if not 1 <= int(source_system) <= 255:
            raise ValueError(f"source_system must be 1..255, got {source_system}")
        if heartbeat_period <= 0:
            raise ValueError(f"heartbeat_period must be > 0 s, got {heartbeat_period}")
        if lost_after < 1:
            raise ValueError(f"lost_after must be >= 1 heartbeat period, got {lost_after}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        self.url = url.strip()
        self.baud = int(baud)
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self._want_system = target_system
        self._want_component = int(target_component)
        self._signing_key = signing_key
        self.vehicle_heartbeat: Any = None
        self.heartbeat_period = float(heartbeat_period)
        self.lost_after = float(lost_after)

        self._transport: Any = None
        self._tx: Any = None
        self._rx: Any = None
        self.mavlink: Any = None  # the dialect module, for enums and message classes
        self._send_lock = threading.Lock()
        self._subs_lock = threading.Lock()
        self._subs: list[Subscription] = []
        self._listeners: list[Callable[[Any], None]] = []
        self._state_lock = threading.Lock()
        self._target: _Target | None = None
        self._target_event = threading.Event()
        self._last_heartbeat = 0.0
        self._lost_reason: str | None = None
        self._silent = False  # lost only because heartbeats stopped: a heartbeat brings the link back
        self.recoveries = 0
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._reader_error: BaseException | None = None
        self.stats = {"received": 0, "from_vehicle": 0, "bad_signature": 0, "sent": 0,
                      "telemetry_shed": 0, "telemetry_dropped": 0, "backlogs": 0}
        self.shed_backlog = True  # False: parse every frame however far behind (for measuring)
        self._telemetry_ids: frozenset[int] = frozenset()
        self._datagrams = False  # a UDP transport: each read is whole frames

    # --- lifecycle --------------------------------------------------------
    def open(self) -> "Link":
        """Open the transport and start the reader thread (idempotent)."""
        if self._thread is not None:
            return self
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        self.mavlink = mavlink2
        device, baud = self.url, self.baud
        if not device.startswith(("udp", "tcp")) and "," in device:
            device, baud_text = device.split(",", 1)
            baud = int(baud_text)
        try:
            self._transport = mavutil.mavlink_connection(
                device, baud=baud, source_system=self.source_system, source_component=self.source_component,
                autoreconnect=False, retries=0,
            )
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open {self.url}: {exc}") from exc
        sock = getattr(self._transport, "port", None)
        if isinstance(sock, socket.socket):
            # bursts from a simulator catching up after a stall must not overflow the kernel buffer
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        self._tx = mavlink2.MAVLink(_TransportWriter(self._transport), srcSystem=self.source_system,
                                    srcComponent=self.source_component)
        self._rx = mavlink2.MAVLink(None, srcSystem=self.source_system, srcComponent=self.source_component)
        self._rx.robust_parsing = True
        self._telemetry_ids = frozenset(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in TELEMETRY_MSG_NAMES
                                        if hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"))
        self._datagrams = isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM
        if self._signing_key is not None:
            self._setup_signing()
        self._last_heartbeat = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"mavtune-link {self.url}", daemon=True)
        self._thread.start()
        return self

    def _setup_signing(self) -> None:
        stamp = signing_timestamp()
        for mav in (self._tx, self._rx):
            mav.signing.secret_key = self._signing_key
            mav.signing.sign_outgoing = mav is self._tx
            mav.signing.link_id = 1
            mav.signing.timestamp = stamp
            mav.signing.allow_unsigned_callback = None

    def close(self) -> None:
        """Stop the reader thread and close the transport (idempotent)."""
        self._closing.set()
        with self._state_lock:
            if self._lost_reason is None:
                self._lost_reason = "link closed"
        self._wake_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def __enter__(self) -> "Link":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- state ------------------------------------------------------------
    def _heard_target(self) -> _Target:
        if self._target is None:
            raise LinkError("no vehicle heard yet (call wait_vehicle first)")
        return self._target

    @property
    def target_system(self) -> int:
        """The vehicle's system id (after :meth:`wait_vehicle`)."""
        return self._heard_target().system

    @property
    def target_component(self) -> int:
        """The vehicle's component id (after :meth:`wait_vehicle`)."""
        return self._heard_target().component

    @property
    def lost(self) -> bool:
        """Whether the link is lost (no heartbeat for ``lost_after`` periods) or closed."""
        return self._lost_reason is not None

    def check(self) -> None:
        """Raise :class:`LinkLostError` if the link is lost or closed; the one place waiters look."""
        reason = self._lost_reason
        if reason is not None:
            raise LinkLostError(f"{self.url}: {reason}")
        if self._reader_error is not None:
            raise LinkLostError(f"{self.url}: reader failed: {self._reader_error}")

    def wait_alive(self, timeout: float) -> None:
        """Wait until the link is not lost (heartbeats resumed after a cut); raises LinkLostError if not in time.

        A closed link or a failed transport never comes back: those raise at once.
        """
        deadline = time.monotonic() + timeout
        while self._lost_reason is not None:
            if not self._silent or self._closing.is_set():
                self.check()
            if time.monotonic() >= deadline:
                self.check()
            time.sleep(0.05)

    def wait_vehicle(self, timeout: float = 10.0) -> tuple[int, int]:
        """Wait for the vehicle's first heartbeat; returns (system id, component id)."""
        deadline = time.monotonic() + timeout
        while not self._target_event.is_set():
            self.check()  # also ends the wait when the link is closed
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkTimeoutError(f"no heartbeat from a vehicle on {self.url} within {timeout:g} s")
            self._target_event.wait(min(remaining, 0.1))
        return self.target_system, self.target_component

    # --- receiving --------------------------------------------------------
    def subscribe(self, types: str | Iterable[str], predicate: Callable[[Any], bool] | None = None,
                  maxlen: int = TELEMETRY_MAXLEN, kind: str | None = None) -> Subscription:
        """Queue the vehicle's messages of ``types`` (names such as ``"PARAM_VALUE"``) from now on.

        Parameters
        ----------
        maxlen : int, optional
            Bound of a telemetry queue; when full the oldest message goes. Default ``TELEMETRY_MAXLEN``.
        kind : {"reply", "telemetry"} or None, optional
            ``"reply"`` queues are never bounded nor dropped from; ``None`` (default) makes a
            subscription of ``REPLY_TYPES`` only a reply queue, anything else telemetry.
        """
        names = frozenset([types] if isinstance(types, str) else types)
        if kind is None:
            kind = "reply" if names <= REPLY_TYPES else "telemetry"
        if kind not in ("reply", "telemetry"):
            raise ValueError(f"kind must be 'reply' or 'telemetry', got {kind!r}")
        sub = Subscription(self, names, predicate, None if kind == "reply" else maxlen)
        with self._subs_lock:
            self._subs.append(sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def wait(self, msg_type: str, predicate: Callable[[Any], bool] | None = None, timeout: float = 1.0) -> Any:
        """Wait for the next message of ``msg_type`` (from now) matching ``predicate``."""
        with self.subscribe(msg_type, predicate) as sub:
            return sub.get(timeout)

    def add_listener(self, callback: Callable[[Any], None]) -> None:
        """Call ``callback(msg)`` in the reader thread for every vehicle message (keep it fast)."""
        with self._subs_lock:
            self._listeners.append(callback)

    def remove_listener(self, callback: Callable[[Any], None]) -> None:
        with self._subs_lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    def _wake_all(self) -> None:
        with self._subs_lock:
            subs = list(self._subs)
        for sub in subs:
            sub._wake()

    def _run(self) -> None:
        next_heartbeat = 0.0
        try:
            while not self._closing.is_set():
                now = time.monotonic()
                if now >= next_heartbeat:
                    self._send_gcs_heartbeat()
                    next_heartbeat = now + self.heartbeat_period
                data = self._read()
                if data:
                    for chunk in self._batch(data):
                        msgs = self._rx.parse_buffer(bytearray(chunk))
                        for msg in msgs or ():
                            self._dispatch(msg)
                self._supervise()
        except (OSError, ValueError) as exc:
            if not self._closing.is_set():
                self._reader_error = exc
                with self._state_lock:
                    self._lost_reason = self._lost_reason or f"transport error: {exc}"
                self._wake_all()

    def _read(self) -> bytes:
        transport = self._transport
        fd = getattr(transport, "fd", None)
        if fd is not None:
            ready, _, _ = select.select([fd], [], [], _POLL_S)
            if not ready:
                return b""
        data = transport.recv(_READ_CHUNK)
        if not data and fd is None:
            time.sleep(_POLL_S)  # transports without a file descriptor: poll
        return data if isinstance(data, (bytes, bytearray)) else (data or "").encode("latin-1")  # type: ignore[return-value]  # a bytearray is consumed as bytes

    def _batch(self, first: bytes) -> list[bytes]:
        """``first`` and every datagram already queued; a backlog loses its oldest telemetry frames."""
        if not self._datagrams:
            return [first]
        batch, total = [first], len(first)
        transport = self._transport
        while len(batch) < _MAX_BATCH:
            more = transport.recv(_READ_CHUNK)
            if not more:
                break
            more = more if isinstance(more, (bytes, bytearray)) else more.encode("latin-1")
            batch.append(more)  # type: ignore[arg-type]  # a bytearray is consumed as bytes
            total += len(more)
        if total <= BACKLOG_BYTES or not self.shed_backlog:
            return batch
        self.stats["backlogs"] += 1
        frames: list[tuple[bool, bytes]] = []
        for datagram in batch:
            split = split_frames(datagram)
            if split is None:
                frames.append((False, datagram))  # not whole frames: parsed as it is
                continue
            frames.extend((msgid in self._telemetry_ids, frame) for msgid, frame in split)
        telemetry = sum(1 for is_tel, _ in frames if is_tel)
        shed = max(0, telemetry - BACKLOG_KEEP)
        kept = []
        for is_tel, frame in frames:
            if is_tel and shed > 0:
                shed -= 1
                self.stats["telemetry_shed"] += 1
                continue
            kept.append(frame)
        return [b"".join(kept)]

    def _dispatch(self, msg: Any) -> None:
        self.stats["received"] += 1
        msg_type = msg.get_type()
        if msg_type == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.stats["bad_signature"] += 1
            return
        if self._signing_key is not None and not getattr(msg, "_signed", False):
            self.stats["bad_signature"] += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._target is None:
            if msg_type != "HEARTBEAT" or src[1] != self._want_component or src[0] == 0:
                return
            if self._want_system is not None and src[0] != self._want_system:
                return
            self._target = _Target(*src)
            self.vehicle_heartbeat = msg  # what the vehicle says it is (autopilot, type): picks its profile
            self._target_event.set()
        if src != (self._target.system, self._target.component):
            return
        self.stats["from_vehicle"] += 1
        # Any message from the vehicle shows the link alive: a reader starved by a loaded host works
        # through a backlog of LOG_DATA behind which the heartbeats wait (seen: 3.1 s behind at load 20).
        self._last_heartbeat = time.monotonic()
        if msg_type == "HEARTBEAT":
            if self._silent:
                with self._state_lock:
                    if self._silent:  # the vehicle is back (a link cut that healed): usable again, e.g. to restore
                        self._silent = False
                        self._lost_reason = None
                        self.recoveries += 1
                self._wake_all()
        with self._subs_lock:
            subs = [s for s in self._subs if msg_type in s.types]
            listeners = list(self._listeners)
        for sub in subs:
            sub._offer(msg)
        for callback in listeners:
            callback(msg)

    def _supervise(self) -> None:
        if self._target is None or self._lost_reason is not None:
            return
        silent = time.monotonic() - self._last_heartbeat
        if silent > self.lost_after * self.heartbeat_period:
            with self._state_lock:
                self._lost_reason = f"no heartbeat (nor any message) from the vehicle for {silent:.1f} s"
                self._silent = True
            self._wake_all()

    # --- sending ----------------------------------------------------------
    def send(self, msg: Any) -> None:
        """Pack (and sign) ``msg`` and write it to the transport."""
        self.check()
        with self._send_lock:
            self._tx.send(msg)
            self.stats["sent"] += 1

    def _send_gcs_heartbeat(self) -> None:
        m = self.mavlink
        with self._send_lock:
            self._tx.send(self._tx.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE))

    def command_long(self, command: int, params: Iterable[float] = (), *, timeout: float = 1.0,
                     retries: int = 8, accept_unsupported: bool = False,
                     answers: Callable[[Any], bool] | None = None) -> int:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK, retrying (confirmation counts up).

        Parameters
        ----------
        timeout : float, default 1.0
            Wait for the first ACK, in s; each retry waits ``COMMAND_BACKOFF`` times
            longer, at most ``COMMAND_WAIT_CAP * timeout``.
        retries : int, default 8
            Number of sends: at 20 % loss each way a try fails 36 % of the time, and
            5 tries still lost about one command in 170 (a tune sends ~20).
        answers : callable, optional
            Extra test an ACK must pass to count as this call's answer (COMMAND_ACK
            names only the command, so a late ACK of an earlier retried call of the
            same command would otherwise be taken for it).

        Returns
        -------
        int
            The ``MAV_RESULT``; ``MAV_RESULT_UNSUPPORTED`` is returned instead of
            raised when ``accept_unsupported``.

        Raises
        ------
        CommandRejectedError
            Any other result than ACCEPTED (or UNSUPPORTED when accepted).
        LinkTimeoutError
            No ACK after ``retries`` attempts.
        """
        p = [float(v) for v in params] + [0.0] * 7
        m = self.mavlink
        waits = [min(timeout * COMMAND_BACKOFF ** k, COMMAND_WAIT_CAP * timeout) for k in range(max(1, retries))]
        with self.subscribe("COMMAND_ACK", lambda a: a.command == command and (answers is None or answers(a))) as sub:
            for confirmation, wait_s in enumerate(waits):
                self.send(self._tx.command_long_encode(self.target_system, self.target_component, command,
                                                       confirmation, *p[:7]))
                try:
                    ack = sub.get(wait_s)
                except LinkTimeoutError:
                    continue
                if ack.result == m.MAV_RESULT_ACCEPTED:
                    return ack.result
                if ack.result == m.MAV_RESULT_UNSUPPORTED and accept_unsupported:
                    return ack.result
                name = m.enums["MAV_RESULT"][ack.result].name if ack.result in m.enums["MAV_RESULT"] else ack.result
                raise CommandRejectedError(f"command {command} refused by the vehicle: {name}")
        raise LinkTimeoutError(f"no COMMAND_ACK for command {command} after {len(waits)} tries "
                               f"({sum(waits):.3g} s, waits growing from {timeout:g} s)")

    @property
    def encoder(self) -> Any:
        """The outgoing MAVLink object, for ``*_encode`` message constructors."""
        return self._tx
