"""A raw MAVLink ground station and the seeded fuzz generator (tests and bench/reliability.py)."""

from __future__ import annotations

import json
import random
import socket
import struct
import time
from dataclasses import dataclass, field

from contract import HOVER_GAINS, hover_param_names
from contract import MAV_CMD_DISTURBANCE as MAV_CMD_USER_1
from sitl.process import SitlProcess

LOOPBACK = "127.0.0.1"
HOV_NAMES = hover_param_names()
# The bounds of the contract (contract/hover_params.py), by suffix.
BOUNDS = {g.suffix: (g.lower, g.upper) for g in HOVER_GAINS}


def dialect():
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


class _Capture:
    def __init__(self):
        self.frame = b""

    def write(self, data):
        self.frame = bytes(data)


class RawGcs:
    """A minimal ground station on a UDP socket: packs with pymavlink, optionally signs, parses replies.

    Parameters
    ----------
    port : int
        The SITL's ``udpin`` port on 127.0.0.1.
    key : bytes or None, default None
        32-byte MAVLink 2 signing key: outgoing frames are signed.
    link_id : int, default 1
        Signing link id.
    """

    def __init__(self, port: int, *, key: bytes | None = None, link_id: int = 1, sysid: int = 255, compid: int = 190):
        m = dialect()
        self.m = m
        self.addr = (LOOPBACK, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((LOOPBACK, 0))
        self._sink = _Capture()
        self.enc = m.MAVLink(self._sink, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            self.enc.signing.secret_key = key
            self.enc.signing.sign_outgoing = True
            self.enc.signing.link_id = link_id
            self.enc.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.rx = m.MAVLink(None)
        self.rx.robust_parsing = True

    def frame(self, msg) -> bytes:
        """The wire bytes of ``msg`` (signed if a key was given)."""
        self.enc.send(msg)
        return self._sink.frame

    def send(self, msg) -> bytes:
        data = self.frame(msg)
        self.sock.sendto(data, self.addr)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def drain(self) -> None:
        self.sock.setblocking(False)
        try:
            for _ in range(100_000):
                self.sock.recvfrom(65536)
        except BlockingIOError:
            pass
        finally:
            self.sock.setblocking(True)

    def recv_until(self, predicate, timeout: float):
        """The first message satisfying ``predicate`` within ``timeout`` s (monotonic), else None."""
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            self.sock.settimeout(remaining)
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                return None
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA" and predicate(msg):
                    return msg
        return None

    def read_param(self, name: str, *, timeout: float = 1.0, tries: int = 5):
        """``PARAM_REQUEST_READ`` by name; the value, or None if never answered."""
        for _ in range(tries):
            self.send(self.m.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
            msg = self.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == name, timeout)
            if msg is not None:
                return float(msg.param_value)
        return None

    def set_param(self, name: str, value: float, *, timeout: float = 0.5, tries: int = 1):
        """``PARAM_SET`` (sent up to ``tries`` times); the echoed value, or None if no echo came.

        One try by default: the signing tests count every refused frame exactly."""
        for _ in range(tries):
            self.send(self.m.MAVLink_param_set_message(1, 1, name.encode(), value, self.m.MAV_PARAM_TYPE_REAL32))
            msg = self.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == name, timeout)
            if msg is not None:
                return float(msg.param_value)
        return None

    def heartbeat(self, timeout: float = 3.0):
        return self.recv_until(lambda x: x.get_type() == "HEARTBEAT" and x.get_srcComponent() == 1, timeout)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def raw_frame(msgid: int, payload: bytes, *, seq=0, sysid=255, compid=190, incompat=0, crc_extra=None) -> bytes:
    """A MAVLink 2 frame with the right CRC for ``msgid`` (whatever the payload holds)."""
    from pymavlink.generator.mavcrc import x25crc

    m = dialect()
    if crc_extra is None:
        crc_extra = m.mavlink_map[msgid].crc_extra
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), incompat, 0, seq & 0xFF, sysid, compid,
                         msgid & 0xFFFF, msgid >> 16)
    crc = x25crc(header[1:] + payload)
    crc.accumulate(struct.pack("B", crc_extra))
    return header + payload + struct.pack("<H", crc.crc)


def hostile_messages(rng: random.Random) -> list:
    """Valid messages whose values the vehicle must refuse or ignore (none may change its state)."""
    m = dialect()
    nan, inf = float("nan"), float("inf")
    out = []
    for name in HOV_NAMES:
        lo, hi = BOUNDS[name.rsplit("_", 1)[1]]
        below = lo - max(1e-3, abs(lo) * 0.01)
        for value in (nan, inf, -inf, below, hi * 1.01 + 1e-3, 1e30, -1e30):
            out.append(m.MAVLink_param_set_message(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32))
        # A valid value for another vehicle: not ours to apply.
        out.append(m.MAVLink_param_set_message(7, 1, name.encode(), (lo + hi) / 2, m.MAV_PARAM_TYPE_REAL32))
    for _ in range(20):
        out.append(m.MAVLink_param_set_message(1, 1, rng.randbytes(16), rng.uniform(0, 1), m.MAV_PARAM_TYPE_REAL32))
        out.append(m.MAVLink_param_request_read_message(1, 1, rng.randbytes(16), rng.randrange(-32768, 32768)))
    out.append(m.MAVLink_param_set_message(1, 1, b"HOV_RLL_KPX", 55.0, m.MAV_PARAM_TYPE_REAL32))  # near miss
    out.append(m.MAVLink_param_set_message(1, 1, b"hov_rll_kp", 55.0, m.MAV_PARAM_TYPE_REAL32))  # wrong case
    arm = m.MAV_CMD_COMPONENT_ARM_DISARM
    for p1 in (nan, inf, 2.0, -1.0, 0.5, 1.0000001):
        out.append(m.MAVLink_command_long_message(1, 1, arm, 0, p1, 0, 0, 0, 0, 0, 0))
    for axis, volts, dur in ((nan, 1, 0), (0, 1, 0), (4, 1, 0), (1, nan, 0), (1, inf, 0), (1, 1e6, 0),
                             (1, 1, nan), (1, 1, -1), (1, 1, inf), (2.5, 1, 0)):
        out.append(m.MAVLink_command_long_message(1, 1, MAV_CMD_USER_1, 0, axis, volts, dur, 0, 0, 0, 0))
    for cmd in (m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAV_CMD_REQUEST_MESSAGE):
        for p1, p2 in ((nan, 1e5), (30, nan), (inf, 0), (30, inf)):
            out.append(m.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0))
    for _ in range(20):
        out.append(m.MAVLink_command_long_message(1, 1, rng.choice([0, 1, 65535, 12345, 42424]), rng.randrange(256),
                                                  *(rng.choice([nan, inf, -inf, 1e38, 0.0]) for _ in range(7))))
        out.append(m.MAVLink_command_int_message(1, 1, 0, rng.choice([0, 1, 65535, 12345]), 0, 0,
                                                 nan, inf, -inf, 1e38, rng.randrange(-2**31, 2**31),
                                                 rng.randrange(-2**31, 2**31), nan))
    out.append(m.MAVLink_command_int_message(1, 1, 0, arm, 0, 0, nan, 0, 0, 0, 0, 0, 0))
    for q in ([nan, 0, 0, 0], [0, 0, 0, 0], [inf, 0, 0, 0], [1e-9, 0, 0, 0], [inf, -inf, inf, -inf], [1e30, 1e30, 1e30, 1e30]):
        out.append(m.MAVLink_set_attitude_target_message(0, 1, 1, 0, q, 0, 0, 0, 0))
    for _ in range(10):
        out.append(m.MAVLink_file_transfer_protocol_message(0, 1, 1, list(rng.randbytes(251))))
    out.append(m.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251))
    out.append(m.MAVLink_heartbeat_message(255, 255, 255, 0xFFFFFFFF, 255, 255))
    out.append(m.MAVLink_timesync_message(-1, 2**63 - 1))
    return out


# Messages that legitimately change the vehicle's state when their fields happen to be valid;
# random payloads for them would make "state unchanged" an unfair check.
_STATEFUL_IDS = {82, 66, 11, 76, 75}  # SET_ATTITUDE_TARGET, REQUEST_DATA_STREAM, SET_MODE, COMMAND_LONG, COMMAND_INT


@dataclass
class FuzzStats:
    datagrams: int = 0
    bytes: int = 0
    by_kind: dict = field(default_factory=dict)


class FuzzGenerator:
    """Seeded stream of hostile datagrams (see the module docstring for the mix)."""

    KINDS = ("random", "sync_rich", "bitflip", "truncated", "bad_length", "claims_signature",
             "spliced", "hostile_values", "random_payload", "mavlink1", "oversize")
    WEIGHTS = (10, 10, 20, 8, 8, 6, 8, 12, 14, 3, 1)

    def __init__(self, seed: int = 0):
        m = dialect()
        self.rng = random.Random(seed)
        self.hostile = hostile_messages(self.rng)
        packer = m.MAVLink(_Capture(), srcSystem=255, srcComponent=190)
        self.hostile_frames = []
        for msg in self.hostile:
            self.hostile_frames.append(msg.pack(packer))
        # Well-formed, ordinary messages as mutation bases (state-changing ones only ever sent mutated).
        self.bases = self.hostile_frames + [
            m.MAVLink_param_set_message(1, 1, b"HOV_RLL_KP", 55.0, 9).pack(packer),
            m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(packer),
            m.MAVLink_command_long_message(1, 1, MAV_CMD_USER_1, 0, 1, 5.0, 0, 0, 0, 0, 0).pack(packer),
            m.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0.99, 0.1, 0, 0], 0, 0, 0, 0).pack(packer),
            m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(packer),
        ]
        self.msgids = sorted(set(m.mavlink_map) - _STATEFUL_IDS)
        self.stats = FuzzStats()

    def _flip(self, frame: bytes, nbits: int) -> bytes:
        data = bytearray(frame)
        for bit in self.rng.sample(range(8 * len(data)), min(nbits, 8 * len(data))):
            data[bit >> 3] ^= 1 << (bit & 7)
        return bytes(data)

    def datagram(self) -> bytes:
        rng = self.rng
        kind = rng.choices(self.KINDS, self.WEIGHTS)[0]
        base = rng.choice(self.bases)
        if kind == "random":
            data = rng.randbytes(rng.randrange(1, 600))
        elif kind == "sync_rich":
            data = bytes(rng.choice((0xFD, 0xFE, rng.randrange(256))) for _ in range(rng.randrange(1, 400)))
        elif kind == "bitflip":
            data = b"".join(self._flip(rng.choice(self.bases), rng.randint(1, 3)) for _ in range(rng.randint(1, 8)))
        elif kind == "truncated":
            data = base[: rng.randrange(1, len(base))]
        elif kind == "bad_length":
            data = bytearray(base)
            data[1] = rng.randrange(256)
            data = bytes(data)
        elif kind == "claims_signature":
            data = bytearray(base)
            data[2] |= 0x01  # MAVLINK_IFLAG_SIGNED, with or without 13 junk signature bytes
            data = bytes(data) + (rng.randbytes(13) if rng.random() < 0.5 else b"")
        elif kind == "spliced":
            other = rng.choice(self.bases)
            data = base[: rng.randrange(1, len(base))] + other[rng.randrange(len(other)):]
        elif kind == "hostile_values":
            data = b"".join(rng.choice(self.hostile_frames) for _ in range(rng.randint(1, 10)))
        elif kind == "random_payload":
            m = dialect()
            frames = []
            for _ in range(rng.randint(1, 6)):
                msgid = rng.choice(self.msgids)
                size = m.mavlink_map[msgid].unpacker.size
                payload = rng.randbytes(rng.randint(0, size + 4)) if rng.random() < 0.2 else rng.randbytes(size)
                frames.append(raw_frame(msgid, payload[:255], seq=rng.randrange(256)))
            data = b"".join(frames)
        elif kind == "mavlink1":
            payload = rng.randbytes(rng.randrange(0, 60))
            data = bytes([0xFE, len(payload), rng.randrange(256), 255, 190, rng.randrange(256)]) + payload + rng.randbytes(2)
        else:  # oversize
            data = rng.randbytes(rng.randrange(2000, 9000))
        self.stats.datagrams += 1
        self.stats.bytes += len(data)
        self.stats.by_kind[kind] = self.stats.by_kind.get(kind, 0) + len(data)
        return data


def run_fuzz(port: int, total_bytes: int, *, seed: int = 0, sync_every: int = 40, sync_timeout: float = 5.0) -> dict:
    """Send ``total_bytes`` of fuzz at the SITL's udpin ``port``; pace on a barrier so nothing is lost in buffers.

    Every ``sync_every`` datagrams a second, clean socket reads a parameter and
    waits for the answer: the SITL has then read everything sent before it
    (UDP on loopback keeps order per socket pair, and the SITL serves its
    socket in arrival order).

    Returns
    -------
    dict
        ``bytes``, ``datagrams``, ``by_kind`` (bytes per kind), ``barriers``,
        ``barrier_misses`` (barriers not answered), ``wall_s``.
    """
    gen = FuzzGenerator(seed)
    start = time.monotonic()
    misses = barriers = 0
    with RawGcs(port) as fuzzer, RawGcs(port) as probe:
        while gen.stats.bytes < total_bytes:
            for _ in range(sync_every):
                fuzzer.send_raw(gen.datagram())
            barriers += 1
            probe.drain()
            if probe.read_param("HOV_PIT_KP", timeout=sync_timeout / 4, tries=4) is None:
                misses += 1
            fuzzer.drain()
    return {"bytes": gen.stats.bytes, "datagrams": gen.stats.datagrams, "by_kind": dict(gen.stats.by_kind),
            "barriers": barriers, "barrier_misses": misses, "wall_s": time.monotonic() - start}


def snapshot(gcs: RawGcs) -> dict:
    return {name: gcs.read_param(name) for name in HOV_NAMES}


def stopped_summary(sim: SitlProcess) -> dict:
    """The SITL's final JSON line on stderr (its counters), after ``sim.stop()``."""
    for line in reversed(sim.stderr_text.splitlines()):
        if line.startswith("{") and '"stopped"' in line:
            return json.loads(line)
    raise AssertionError(f"no 'stopped' summary on the SITL's stderr: {sim.stderr_text[-500:]!r}")

