"""The MAVLink side of the vehicle: decodes what ground stations send, answers, streams telemetry.

Everything sent goes to every peer of every link (MAVLink is a broadcast
protocol; replies carry their target ids). Telemetry intervals count control
steps, so rates are in vehicle time.
"""

from __future__ import annotations

import hashlib
import math
import struct
import sys
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from contract import MAV_CMD_DISTURBANCE, euler_from_quaternion, quaternion_from_euler, signing_timestamp
from sitl.log_service import READ_ONLY_MSG_IDS as LOG_READ_ONLY_MSG_IDS
from sitl.log_service import LogService
from sitl.param_table import MAX_NAME_LEN
from sitl.vehicle import Vehicle

DEFAULT_INTERVAL_US = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000, mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000}
STREAMED = (
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    mavlink.MAVLINK_MSG_ID_PID_TUNING,
)
# Messages that never change the vehicle's state: accepted unsigned when signing is on.
READ_ONLY_MSG_IDS = frozenset(
    (
        mavlink.MAVLINK_MSG_ID_HEARTBEAT,
        mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
        mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
        mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
        mavlink.MAVLINK_MSG_ID_TIMESYNC,
    )
) | LOG_READ_ONLY_MSG_IDS
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
FTP_OPCODE_NAK = 129
FTP_ERR_FAIL = 1
FTP_ERR_UNKNOWN_COMMAND = 8
FTP_ERR_FILE_NOT_FOUND = 10
SITL_VERSION = (0, 1, 0)
_V2_HEADER = struct.Struct("<BBBBBBBHB")


class _VerifyFirstParser(mavlink.MAVLink):
    """A parser whose signature check verifies the signature before it trusts the timestamp.

    pymavlink's ``check_signature`` records a frame's timestamp before checking
    its signature, so one forged frame with a future timestamp would block the
    real ground station; and each parser's table is its own, so a frame captured
    on one UDP address could be replayed from another as a "new stream". Here the
    table is shared by all peers (``stream_timestamps`` is one dict) and only
    frames with a valid signature update it.
    """

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        signing = self.signing
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return False
        stream_key = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream_key)
        if last is not None and timestamp <= last:
            return False  # replay or reordering
        if last is None and timestamp + 6_000_000 < signing.timestamp:
            return False  # a new stream more than a minute old (the MAVLink 2 signing rule)
        signing.stream_timestamps[stream_key] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


# Frames are batched into datagrams up to this size: below a 1500-byte Ethernet
# MTU, so the batching is also safe off loopback.
MAX_DATAGRAM = 1400
_STALE_WINDOW_MS = 1000  # ms: how much older than the set-point in force a stamped set-point is taken as reordered


class _Capture:
    """File-like sink for the encoder: keeps the last frame written."""

    def __init__(self):
        self.frame = b""

    def write(self, data):
        self.frame = bytes(data)


class MavlinkServer:
    """Speaks the hover profile for ``vehicle`` over ``links``.

    Parameters
    ----------
    vehicle : Vehicle
        The simulated vehicle.
    sysid : int
        MAVLink system id, 1..255. Default 1.
    signing_key : bytes or None
        32-byte MAVLink 2 signing key; when given, outgoing frames are signed and
        unsigned or badly/stale-signed state-changing messages are refused.
    log : McapLog or None
        The on-board log (``param``, ``disturbance``, ``event``; served by
        :class:`sitl.log_service.LogService` with ``sync``, ``size``, ``path``).
    """

    def __init__(self, vehicle: Vehicle, sysid: int = 1, signing_key: bytes | None = None, log=None):
        if not (isinstance(sysid, int) and 1 <= sysid <= 255):
            raise ValueError(f"sysid must be an integer 1..255, got {sysid!r}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(signing_key)}")
        self.vehicle = vehicle
        self.sysid = sysid
        self.signing_key = signing_key
        self._stream_timestamps: dict[tuple[int, int, int], int] = {}
        self.log = log
        self._setpoint_stamp = 0  # ms: the sender's stamp of the set-point in force (0: none or unstamped)
        self.links: list[Any] = []  # duck-typed transports (write/recv)
        self._sink = _Capture()
        self.out = mavlink.MAVLink(self._sink, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        if signing_key is not None:
            self.out.signing.secret_key = signing_key
            self.out.signing.sign_outgoing = True
            self.out.signing.link_id = 0
            self.out.signing.timestamp = signing_timestamp()
        self.parsers: list[Any] = []  # pymavlink parsers (untyped)
        self._pending: list[bytes] = []  # frames waiting for flush()
        self._with_next_step: list[bytes] = []  # frames that go out with the next control step's telemetry
        self._pending_len = 0
        self.counters = {"bytes": 0, "received": 0, "bad_frames": 0, "refused_unsigned": 0, "parser_errors": 0, "handler_errors": 0, "ftp_naks": 0}
        self.intervals: dict[int, int] = {}  # message id -> period in control steps (0 = off)
        for msg_id in STREAMED:
            self._set_interval(msg_id, DEFAULT_INTERVAL_US.get(msg_id, -1))
        self._handlers = {
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }
        self.log_service = LogService(self, log)
        self._handlers.update(self.log_service.handlers())
        self._commands = {
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            MAV_CMD_DISTURBANCE: self._cmd_disturbance,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_home,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
        }
        self._requestable = {  # MAV_CMD_REQUEST_MESSAGE: message id -> sender
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self.send_home,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self.send_sys_status,
        }

    # --- links and framing -------------------------------------------------

    def make_parser(self):
        """A fresh parser for one remote peer (robust: bad frames become bad_data, not exceptions)."""
        parser = _VerifyFirstParser(None, srcSystem=self.sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        parser.robust_parsing = True
        if self.signing_key is not None:
            parser.signing.secret_key = self.signing_key
            parser.signing.timestamp = max(signing_timestamp(), self.out.signing.timestamp)
            parser.signing.stream_timestamps = self._stream_timestamps
            parser.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in READ_ONLY_MSG_IDS
        self.parsers.append(parser)
        return parser

    def add_link(self, link) -> None:
        self.links.append(link)

    def send(self, msg) -> None:
        """Encode ``msg`` once and queue the frame for every link (see :meth:`flush`)."""
        self._queue(self._frame(msg))

    def _frame(self, msg) -> bytes:
        """The wire bytes of ``msg`` (sequence number and signature from ``self.out``)."""
        self.out.send(msg)
        return self._sink.frame

    def _queue(self, frame: bytes) -> None:
        if self._pending_len + len(frame) > MAX_DATAGRAM:
            self.flush()
        self._pending.append(frame)
        self._pending_len += len(frame)

    def flush(self) -> None:
        """Send the queued frames, several per datagram (one syscall per link instead of one per frame)."""
        if not self._pending:
            return
        data = b"".join(self._pending)
        self._pending.clear()
        self._pending_len = 0
        for link in self.links:
            link.send(data)

    def send_fast(self, cls, *ordered) -> None:
        """Frame and send a ``cls`` message from its fields in wire order, without pymavlink's objects.

        The same bytes ``send`` would produce for an unsigned MAVLink 2 frame
        (tested); the 100 Hz streams use it because message objects cost about
        25 us a frame. Signed links go through ``send``.
        """
        if self.signing_key is not None:
            self.send(cls(*(ordered[cls.ordered_fieldnames.index(n)] for n in cls.fieldnames)))
            return
        flat: list[Any] = []
        for value in ordered:  # array fields (e.g. a quaternion) are consecutive struct items
            if isinstance(value, (list, tuple)):
                flat.extend(value)
            else:
                flat.append(value)
        payload = cls.unpacker.pack(*flat).rstrip(b"\0") or b"\0"  # MAVLink 2 drops trailing zeros
        out = self.out
        frame = _V2_HEADER.pack(0xFD, len(payload), 0, 0, out.seq, out.srcSystem, out.srcComponent, cls.id & 0xFFFF, cls.id >> 16) + payload
        crc = mavlink.x25crc(frame[1:])
        crc.accumulate(bytes((cls.crc_extra,)))
        frame += struct.pack("<H", crc.crc)
        out.seq = (out.seq + 1) % 256
        self._queue(frame)

    def feed(self, peer, data: bytes) -> None:
        """Bytes from one peer: parse and handle every complete message; never raises on bad input."""
        parser = peer.parser
        self.counters["bytes"] += len(data)
        before = parser.signing.reject_count
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - any decoder failure on hostile bytes: count, reset the parser
            self.counters["parser_errors"] += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink.HEADER_LEN_V1 + 2
            if self.counters["parser_errors"] <= 5:  # say it, but do not flood stderr under a fuzz
                sys.stderr.write(f"sitl: parser reset after {type(exc).__name__}: {exc}\n")
            msgs = []
        self.counters["refused_unsigned"] += parser.signing.reject_count - before
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.counters["bad_frames"] += 1
                continue
            self.counters["received"] += 1
            try:
                self.handle(msg)
            except Exception as exc:  # noqa: BLE001 - last resort: a hostile message must not stop the vehicle
                self.counters["handler_errors"] += 1
                if self.counters["handler_errors"] <= 5:
                    sys.stderr.write(f"sitl: error handling {msg.get_type()}: {type(exc).__name__}: {exc}\n")

    def handle(self, msg) -> None:
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return
        if getattr(msg, "target_system", 0) not in (0, self.sysid):
            return
        if getattr(msg, "target_component", 0) not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            return  # addressed to another component of this system
        handler(msg)

    # --- parameters ---------------------------------------------------------

    def _param_value(self, index: int) -> None:
        table = self.vehicle.params
        spec = table.specs[index]
        self.send(self.out.param_value_encode(spec.name.encode(), table.values[index], mavlink.MAV_PARAM_TYPE_REAL32, len(table), index))

    def _on_param_request_list(self, msg) -> None:
        for i in range(len(self.vehicle.params)):
            self._param_value(i)

    @staticmethod
    def _param_name(raw) -> str | None:
        name = raw.decode("utf-8", "replace") if isinstance(raw, (bytes, bytearray)) else str(raw)
        name = name.split("\x00", 1)[0]
        return name if 0 < len(name) <= MAX_NAME_LEN else None

    def _on_param_request_read(self, msg) -> None:
        table = self.vehicle.params
        if msg.param_index >= 0:
            if msg.param_index < len(table):
                self._param_value(msg.param_index)
            return
        name = self._param_name(msg.param_id)
        index = table.index_of(name) if name else None
        if index is not None:
            self._param_value(index)

    def _on_param_set(self, msg) -> None:
        name = self._param_name(msg.param_id)
        index = self.vehicle.params.index_of(name) if name else None
        if index is None:
            return  # unknown name: no reply (docs/interfaces.md section 3)
        assert name is not None  # index_of found it
        previous = self.vehicle.params.values[index]
        value = float(msg.param_value)
        accepted, stored = self.vehicle.set_param(name, value)
        if self.log is not None:
            self.log.param(self.vehicle.time, name, value if math.isfinite(value) else str(value), previous, accepted)
        self._param_value(index)

    # --- commands -------------------------------------------------------------

    def _ack(self, msg, command: int, result: int, result_param2: int = 0, *, with_next_step: bool = False) -> None:
        ack = self.out.command_ack_encode(command, result, 0, result_param2, msg.get_srcSystem(), msg.get_srcComponent())
        if with_next_step:
            self._with_next_step.append(self._frame(ack))
        else:
            self.send(ack)

    def _on_command(self, msg) -> None:
        command = msg.command
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_LONG":
            params += [msg.param5, msg.param6, msg.param7]
        else:
            params += [msg.x, msg.y, msg.z]
        handler = self._commands.get(command)
        if handler is None:
            self._ack(msg, command, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        result, follow_up = handler(params)
        # The disturbance ACK names its axis in result_param2, so that ACKs of
        # commands to several axes in flight can be told apart.
        axis_tag = int(params[0]) if command == MAV_CMD_DISTURBANCE and params[0] in (1.0, 2.0, 3.0) else 0
        # An accepted disturbance is acknowledged in the datagram of the first control step
        # that carries it: a client stamps its start by the ATTITUDE after the ACK, and a
        # link that reorders datagrams must not move that stamp.
        self._ack(msg, command, result, axis_tag,
                  with_next_step=command == MAV_CMD_DISTURBANCE and result == mavlink.MAV_RESULT_ACCEPTED)
        if follow_up is not None:
            follow_up()

    def _set_interval(self, msg_id: int, interval_us: float) -> None:
        if interval_us == 0:
            interval_us = DEFAULT_INTERVAL_US.get(msg_id, -1)
        if interval_us < 0:
            self.intervals[msg_id] = 0
        else:
            self.intervals[msg_id] = max(1, round(interval_us * 1e-6 / self.vehicle.dt))

    def _cmd_set_message_interval(self, p):
        msg_id, interval_us = p[0], p[1]
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return mavlink.MAV_RESULT_DENIED, None
        msg_id = int(msg_id)
        if msg_id not in STREAMED:
            return mavlink.MAV_RESULT_UNSUPPORTED, None
        self._set_interval(msg_id, interval_us)
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_request_message(self, p):
        if not math.isfinite(p[0]):
            return mavlink.MAV_RESULT_DENIED, None
        sender = self._requestable.get(int(p[0]))
        if sender is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, None
        return mavlink.MAV_RESULT_ACCEPTED, sender

    def _cmd_capabilities(self, p):
        return mavlink.MAV_RESULT_ACCEPTED, self.send_autopilot_version

    def _cmd_home(self, p):
        return mavlink.MAV_RESULT_ACCEPTED, self.send_home

    def _cmd_arm(self, p):
        if p[0] not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED, None
        self.vehicle.arm(p[0] == 1.0)
        if self.log is not None:
            self.log.event(self.vehicle.time, "sitl", "armed" if p[0] == 1.0 else "disarmed")
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_disturbance(self, p):
        axis, volts, duration = p[0], p[1], p[2]
        if axis not in (1.0, 2.0, 3.0):
            return mavlink.MAV_RESULT_DENIED, None
        try:
            self.vehicle.set_disturbance(int(axis) - 1, volts, duration)
        except ValueError:
            return mavlink.MAV_RESULT_DENIED, None
        if self.log is not None:
            self.log.disturbance(self.vehicle.time, int(axis), float(volts))
        return mavlink.MAV_RESULT_ACCEPTED, None

    # --- other messages ------------------------------------------------------

    def _on_set_attitude_target(self, msg) -> None:
        if msg.type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            return
        # A datagram overtaken by a newer set-point (its sender's stamp up to _STALE_WINDOW_MS older than the one
        # in force) is dropped; a larger step back is a restarted sender, and a 0 stamp is never compared.
        if msg.time_boot_ms and 0 < self._setpoint_stamp - msg.time_boot_ms <= _STALE_WINDOW_MS:
            if self.log is not None:
                self.log.event(self.vehicle.time, "sitl", f"stale set-point dropped (stamp {msg.time_boot_ms} ms "
                                                          f"< {self._setpoint_stamp} ms)")
            return
        try:
            roll, pitch, yaw = euler_from_quaternion(msg.q)
            previous = list(self.vehicle.setpoint)
            self.vehicle.set_setpoint(roll, pitch, yaw)
        except ValueError:
            return  # a degenerate or non-finite quaternion is refused; the old set-point holds
        if msg.time_boot_ms:
            self._setpoint_stamp = int(msg.time_boot_ms)
        if self.log is not None and self.vehicle.setpoint != previous:  # a streamed, unchanged set-point is not news
            self.log.event(self.vehicle.time, "sitl", f"setpoint roll={roll:.4f} pitch={pitch:.4f} yaw={yaw:.4f}")

    def _on_request_data_stream(self, msg) -> None:
        # Legacy streams: EXTRA1 (ATTITUDE) and EXTENDED_STATUS (SYS_STATUS); ALL sets both.
        rate = msg.req_message_rate
        interval_us = 1e6 / rate if (msg.start_stop and rate > 0) else -1
        stream = msg.req_stream_id
        if stream in (mavlink.MAV_DATA_STREAM_ALL, mavlink.MAV_DATA_STREAM_EXTRA1):
            self._set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, interval_us)
        if stream in (mavlink.MAV_DATA_STREAM_ALL, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS) and interval_us > 0:
            self._set_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, interval_us)

    def _on_ftp(self, msg) -> None:
        # No MAVFTP here: NAK every request so ground stations fall back to the parameter protocol.
        payload = bytes(msg.payload)
        if len(payload) < 12:
            return
        seq, session, opcode = struct.unpack_from("<HBB", payload, 0)
        if opcode == FTP_OPCODE_NAK or opcode == 128:
            return  # never answer an answer
        error = FTP_ERR_FILE_NOT_FOUND if opcode in (3, 4, 6, 8) else (FTP_ERR_FAIL if opcode in (1, 2) else FTP_ERR_UNKNOWN_COMMAND)
        reply = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_OPCODE_NAK, 1, opcode, 0, 0, 0) + bytes([error])
        reply = reply.ljust(251, b"\x00")
        self.counters["ftp_naks"] += 1
        self.send(self.out.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(), list(reply)))

    # --- outgoing ------------------------------------------------------------

    def send_heartbeat(self) -> None:
        v = self.vehicle
        mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if v.armed:
            mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if v.armed else mavlink.MAV_STATE_STANDBY
        self.send(self.out.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, mode, 0, state))

    def send_sys_status(self) -> None:
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
        self.send(self.out.sys_status_encode(sensors, sensors, sensors, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0))

    def send_autopilot_version(self) -> None:
        major, minor, patch = SITL_VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # FIRMWARE_VERSION_TYPE_OFFICIAL
        self.send(self.out.autopilot_version_encode(CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid))

    def send_home(self) -> None:
        self.send(self.out.home_position_encode(0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))

    def stream(self, sample) -> None:
        """Send the telemetry due at this control step: ATTITUDE first, then the PID_TUNINGs."""
        k = sample.step
        iv = self.intervals
        if self._with_next_step:
            self.flush()  # an empty datagram ahead, so the held frames and this ATTITUDE share one
            for frame in self._with_next_step:
                self._queue(frame)
            self._with_next_step.clear()
        ms = int(round(sample.t * 1000)) & 0xFFFFFFFF
        n = iv[mavlink.MAVLINK_MSG_ID_HEARTBEAT]
        if n and k % n == 0:
            self.send_heartbeat()
        n = iv[mavlink.MAVLINK_MSG_ID_SYS_STATUS]
        if n and k % n == 0:
            self.send_sys_status()
        n = iv[mavlink.MAVLINK_MSG_ID_ATTITUDE]
        if n and k % n == 0:
            self.send_fast(mavlink.MAVLink_attitude_message, ms, sample.roll, sample.pitch, sample.yaw, sample.rollspeed, sample.pitchspeed, sample.yawspeed)
        n = iv[mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET]
        if n and k % n == 0:
            sp = self.vehicle.setpoint
            mask = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
            self.send_fast(mavlink.MAVLink_attitude_target_message, ms, quaternion_from_euler(*sp), 0.0, 0.0, 0.0, 0.0, mask)
        n = iv[mavlink.MAVLINK_MSG_ID_PID_TUNING]
        if n and k % n == 0:
            for axis_id, a in enumerate(sample.axes, start=1):
                self.send_fast(mavlink.MAVLink_pid_tuning_message, a.desired, a.achieved, a.FF, a.P, a.I, a.D, axis_id, 0.0, 0.0)
        self.log_service.pump()
