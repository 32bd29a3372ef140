"""The on-board log over MAVLink: the ``LOG_REQUEST_*`` protocol, as ArduPilot and PX4 serve theirs.

* ``LOG_REQUEST_LIST`` -> one ``LOG_ENTRY`` per log in ``[start, end]`` (here the one
  log of this run, id 1); with no log, one ``LOG_ENTRY`` with ``num_logs = 0`` (as
  ArduPilot answers before its first log). The log is being written: a list request
  first closes the chunk in progress (``McapLog.sync``), so ``size`` covers every
  control step before the request and every byte below it is a complete record.
* ``LOG_REQUEST_DATA(id, ofs, count)`` -> ``LOG_DATA`` messages of 90 bytes from ``ofs``
  (``count = 0xFFFFFFFF``: to the end), at most ``DATA_PER_STEP`` a control step, in
  vehicle time. Requests queue (up to ``MAX_REQUESTS``, served in order), so a client
  on a lossy link asks for all its holes at once (a range still queued is not queued
  again, so an impatient client does not get it twice); a request at or past the end is
  answered by one ``LOG_DATA`` with ``count = 0``. Unknown ids: the same empty reply.
* ``LOG_REQUEST_END`` drops the queue; ``LOG_ERASE`` is ignored (the log of a
  running simulator is not erasable).
"""

from __future__ import annotations

from collections import deque
from typing import BinaryIO

from pymavlink.dialects.v20 import ardupilotmega as mavlink

LOG_ID = 1
DATA_LEN = 90  # LOG_DATA.data
DATA_PER_STEP = 20  # LOG_DATA a control step: 180 kB of log a vehicle second, 2 datagrams
MAX_REQUESTS = 64
READ_ONLY_MSG_IDS = frozenset(
    (mavlink.MAVLINK_MSG_ID_LOG_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_LOG_REQUEST_DATA,
     mavlink.MAVLINK_MSG_ID_LOG_REQUEST_END)
)


class LogService:
    """Serves ``log`` (an open :class:`sitl.mcaplog.McapLog`, or ``None``) through ``server``.

    Parameters
    ----------
    server : MavlinkServer
        Sends the replies (``send``, ``send_fast``) and counts them.
    log : McapLog or None
        The on-board log; ``None`` (``--no-log``) lists no log.
    data_per_step : int
        ``LOG_DATA`` messages sent per control step. Default ``DATA_PER_STEP``.
    """

    def __init__(self, server, log=None, data_per_step: int = DATA_PER_STEP):
        if int(data_per_step) != data_per_step or data_per_step < 1:
            raise ValueError(f"data_per_step must be an integer >= 1, got {data_per_step!r}")
        self.server = server
        self.log = log
        self.data_per_step = int(data_per_step)
        self._queue: deque = deque()  # [ofs, end, eof] ranges still to send
        self._reader: BinaryIO | None = None
        server.counters.setdefault("log_entries", 0)
        server.counters.setdefault("log_data", 0)
        server.counters.setdefault("log_requests_dropped", 0)

    def handlers(self) -> dict:
        """Message type -> handler, for the server's dispatch table."""
        return {
            "LOG_REQUEST_LIST": self.on_request_list,
            "LOG_REQUEST_DATA": self.on_request_data,
            "LOG_REQUEST_END": self.on_request_end,
        }

    def _size(self) -> int:
        return self.log.size if self.log is not None else 0

    def on_request_list(self, msg) -> None:
        out = self.server.out
        if self.log is None:
            self.server.send(out.log_entry_encode(0, 0, 0, 0, 0))
            return
        size = self.log.sync()
        if msg.start <= LOG_ID <= max(msg.start, msg.end):
            self.server.counters["log_entries"] += 1
            self.server.send(out.log_entry_encode(LOG_ID, 1, LOG_ID, self.log.time_utc, size))

    def on_request_data(self, msg) -> None:
        size = self._size()
        if msg.id != LOG_ID or msg.ofs >= size or msg.count == 0:
            self._send_data(msg.ofs, b"", msg.id)
            return
        if len(self._queue) >= MAX_REQUESTS:
            self.server.counters["log_requests_dropped"] += 1
            return  # the client asks again for what it did not get
        end = msg.ofs + msg.count
        if any(a <= msg.ofs and min(size, end) <= b for a, b, _ in self._queue):
            self.server.counters["log_requests_dropped"] += 1
            return  # still to be sent: a client that re-asks before it arrives must not get it twice
        # A range past the end: after its last full block, an empty LOG_DATA says the log ends (MAVProxy waits for it).
        eof = end > size and size % DATA_LEN == 0
        self._queue.append([msg.ofs, min(size, end), eof])

    def on_request_end(self, msg) -> None:
        self._queue.clear()
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def pump(self) -> None:
        """Send the ``LOG_DATA`` due at this control step (called once a step)."""
        budget = self.data_per_step
        while self._queue and budget > 0:
            span = self._queue[0]
            ofs, end, eof = span
            n = min(DATA_LEN, end - ofs)
            self._send_data(ofs, self._read(ofs, n), LOG_ID)
            span[0] = ofs + n
            if span[0] >= end:
                self._queue.popleft()
                if eof:
                    self._send_data(end, b"", LOG_ID)
            budget -= 1

    def _read(self, ofs: int, n: int) -> bytes:
        if self._reader is None:
            self._reader = open(self.log.path, "rb")
        self._reader.seek(ofs)
        return self._reader.read(n)

    def _send_data(self, ofs: int, data: bytes, log_id: int) -> None:
        self.server.counters["log_data"] += 1
        self.server.send_fast(mavlink.MAVLink_log_data_message, ofs & 0xFFFFFFFF, log_id & 0xFFFF, len(data),
                              list(data.ljust(DATA_LEN, b"\0")))

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
