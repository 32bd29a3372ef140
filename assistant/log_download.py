"""Download a vehicle's on-board log over MAVLink: ``LOG_REQUEST_LIST`` / ``LOG_ENTRY`` /
``LOG_REQUEST_DATA`` / ``LOG_DATA`` / ``LOG_REQUEST_END``.

The protocol ArduPilot (DataFlash ``.bin``), PX4 (``.ulg``) and the bundled SITL (MCAP)
all answer, with no file paths to know. A transfer survives loss, duplicates and
reordering: every ``LOG_DATA`` carries its offset, so the client keeps what arrived,
and asks again for the holes only, several requests at once (``depth``; a vehicle that
serves one request at a time, as ArduPilot does, answers the last of them, which only
makes a round shorter).

:class:`McapWindows` builds on it for a vehicle whose log is an MCAP file being
written (the SITL): it remembers the log size before a test and after it and fetches
only the bytes between, plus the file's first chunk (schemas, channels), and writes
them with a footer as a valid MCAP file of that window.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from assistant.link import Link, LinkTimeoutError

__all__ = ["LogEntry", "TransferStats", "LogDownloadError", "LogClient", "McapWindows", "MCAP_MAGIC"]

DATA_LEN = 90  # LOG_DATA.data
ALL_LOGS = 0xFFFF
MCAP_MAGIC = b"\x89MCAP0\r\n"
_MCAP_CHUNK = 0x06
_MCAP_HEADER = 0x01


class LogDownloadError(TimeoutError):
    """The vehicle did not deliver the requested log bytes in time."""


@dataclass(frozen=True)
class LogEntry:
    """One ``LOG_ENTRY``: ``id``, ``num_logs``, ``last_log_num``, ``time_utc`` (s since 1970, 0 unknown), ``size`` (bytes)."""

    id: int
    num_logs: int
    last_log_num: int
    time_utc: int
    size: int


@dataclass
class TransferStats:
    """What one transfer cost: ``bytes`` wanted, ``received`` LOG_DATA, ``duplicates``, ``requests``, ``rounds``, ``wall_s``."""

    bytes: int = 0
    received: int = 0
    duplicates: int = 0
    requests: int = 0
    rounds: int = 0
    wall_s: float = 0.0

    def add(self, other: "TransferStats") -> None:
        for name in ("bytes", "received", "duplicates", "requests", "rounds"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.wall_s += other.wall_s


class LogClient:
    """Lists and reads a vehicle's logs through a :class:`Link` (heard vehicle).

    Parameters
    ----------
    link : Link
        Open link with the vehicle heard (``wait_vehicle``).
    reply_timeout : float, optional
        Wall seconds to wait for the first reply to a request, s; an idle transfer
        (no new ``LOG_DATA``) ends its round after ``max(reply_timeout / 2, 3 x`` the
        measured round trip``)``. Default 1.
    retries : int, optional
        ``LOG_REQUEST_LIST`` sends before giving up. Default 5.
    depth : int, optional
        Hole requests sent at once per round. Default 16.
    window : int or None, optional
        Most bytes one request asks for (a hole is asked for in pieces of this size); a round ends
        as soon as its pieces have come. ``None``: a hole in one request. Default None. PX4 serves
        one request at a time and, asked for a whole log at once, sends faster than it can keep
        up: its holes cost re-request rounds (measured in Hold: 2.6 MB in 3.5 s in one request,
        in 1.4-2.2 s in pieces of 360 kB, one at a time).
    """

    def __init__(self, link: Link, *, reply_timeout: float = 1.0, retries: int = 5, depth: int = 16,
                 window: int | None = None) -> None:
        if not reply_timeout > 0:
            raise ValueError(f"reply_timeout must be > 0 s, got {reply_timeout!r}")
        if int(retries) != retries or retries < 1:
            raise ValueError(f"retries must be an integer >= 1, got {retries!r}")
        if int(depth) != depth or depth < 1:
            raise ValueError(f"depth must be an integer >= 1, got {depth!r}")
        self.link = link
        self.reply_timeout = float(reply_timeout)
        self.retries = int(retries)
        if window is not None and (int(window) != window or window < DATA_LEN):
            raise ValueError(f"window must be an integer >= {DATA_LEN} bytes or None, got {window!r}")
        self.depth = int(depth)
        self.window = None if window is None else int(window) // DATA_LEN * DATA_LEN
        self.rtt_s: float | None = None  # request -> first LOG_DATA, smoothed

    # --- listing ---------------------------------------------------------------
    def list_logs(self, retries: int | None = None) -> list[LogEntry]:
        """Every log the vehicle lists (``[]`` when it has none); ``retries`` overrides the client's.

        Raises
        ------
        LinkTimeoutError
            No ``LOG_ENTRY`` after ``retries`` requests (the vehicle does not serve logs).
        """
        enc = self.link.encoder
        entries: dict[int, LogEntry] = {}
        wait = self.reply_timeout
        with self.link.subscribe("LOG_ENTRY", kind="reply") as sub:
            for _ in range(self.retries if retries is None else max(1, int(retries))):
                self.link.send(enc.log_request_list_encode(self.link.target_system, self.link.target_component,
                                                           0, ALL_LOGS))
                deadline = time.monotonic() + wait
                total: int | None = None
                while (remaining := deadline - time.monotonic()) > 0:
                    try:
                        msg = sub.get(remaining)
                    except LinkTimeoutError:
                        break
                    total = msg.num_logs
                    if msg.num_logs == 0:
                        return []
                    entries[msg.id] = LogEntry(msg.id, msg.num_logs, msg.last_log_num, msg.time_utc, msg.size)
                    if len(entries) >= total:
                        return sorted(entries.values(), key=lambda e: e.id)
                if total is not None and entries:
                    break  # some entries of a list were lost: ask again for all (sizes may have grown)
                wait = min(wait * 1.5, 4 * self.reply_timeout)
        if entries:
            return sorted(entries.values(), key=lambda e: e.id)
        raise LinkTimeoutError("no LOG_ENTRY after the LOG_REQUEST_LIST retries: the vehicle serves no logs")

    def entry(self, log_id: int) -> LogEntry:
        """The current ``LOG_ENTRY`` of ``log_id`` (its size grows while the vehicle writes it)."""
        for _ in range(self.retries):
            for e in self.list_logs():
                if e.id == log_id:
                    return e
        raise LinkTimeoutError(f"log {log_id} is not listed by the vehicle")

    # --- reading ---------------------------------------------------------------
    def read(self, log_id: int, ofs: int, count: int, *, timeout: float = 60.0) -> tuple[bytes, TransferStats]:
        """Bytes ``[ofs, ofs + count)`` of log ``log_id`` (shorter if the log ends first).

        Parameters
        ----------
        log_id : int
            Log id from :meth:`list_logs`.
        ofs, count : int
            Byte range; ``count`` > 0.
        timeout : float, optional
            Wall seconds for the whole transfer. Default 60.

        Raises
        ------
        LogDownloadError
            Holes remain at the deadline.
        """
        if ofs < 0 or count <= 0:
            raise ValueError(f"ofs must be >= 0 and count > 0, got ofs={ofs}, count={count}")
        t0 = time.monotonic()
        deadline = t0 + timeout
        stats = TransferStats(bytes=count)
        end = ofs + count
        blocks: dict[int, bytes] = {}
        enc = self.link.encoder
        with self.link.subscribe("LOG_DATA", lambda m: m.id == log_id, kind="reply") as sub:
            while True:
                holes = _holes(blocks, ofs, end)
                if not holes:
                    break
                if time.monotonic() >= deadline:
                    missing = sum(b - a for a, b in holes)
                    raise LogDownloadError(f"log {log_id}: {missing} of {count} bytes from {ofs} still missing "
                                           f"after {timeout:g} s ({stats.rounds} rounds)")
                stats.rounds += 1
                sent = time.monotonic()
                pieces = _pieces(holes, self.window)[: self.depth]
                for a, b in pieces:
                    self.link.send(enc.log_request_data_encode(self.link.target_system, self.link.target_component,
                                                               log_id, a, b - a))
                    stats.requests += 1
                end = self._receive(sub, blocks, ofs, end, sent, deadline, stats, pieces)
        data = b"".join(blocks[k] for k in sorted(blocks) if ofs <= k < end)
        stats.wall_s = time.monotonic() - t0
        return data[: end - ofs], stats

    def _receive(self, sub: Any, blocks: dict[int, bytes], ofs: int, end: int, sent: float, deadline: float,
                 stats: TransferStats, pieces: list[tuple[int, int]]) -> int:
        """Collect LOG_DATA until the requested ``pieces`` are whole or the transfer goes idle; returns the
        (maybe shortened) end of the range."""
        first = True
        idle = self.reply_timeout if self.rtt_s is None else max(self.reply_timeout / 2, 3 * self.rtt_s)
        last = time.monotonic()
        # blocks of the pieces still missing, counted (recomputing the holes for every LOG_DATA is quadratic)
        wanted = {k for a, b in pieces for k in range(a, b, DATA_LEN) if k not in blocks}
        missing = len(wanted)
        while missing > 0:
            wait = min(deadline, last + (self.reply_timeout * 2 if first else idle)) - time.monotonic()
            if wait <= 0:
                break
            try:
                msg = sub.get(wait)
            except LinkTimeoutError:
                break
            now = time.monotonic()
            if first:
                first = False
                rtt = now - sent
                self.rtt_s = rtt if self.rtt_s is None else 0.7 * self.rtt_s + 0.3 * rtt
                idle = max(self.reply_timeout / 2, 3 * self.rtt_s)
            last = now
            stats.received += 1
            if msg.count == 0 or msg.count < DATA_LEN and msg.ofs + msg.count < end:
                new_end = min(end, msg.ofs + msg.count)  # the log ends here
                gone = {k for k in wanted if k >= _ceil_block(new_end, ofs)}
                wanted -= gone
                missing -= len(gone)
                end = new_end
                if msg.count == 0:
                    continue
            if msg.ofs in blocks:
                stats.duplicates += 1
                continue
            blocks[msg.ofs] = bytes(msg.data[: msg.count])
            if msg.ofs in wanted:
                wanted.discard(msg.ofs)
                missing -= 1
        return end

    def end_transfer(self) -> None:
        """``LOG_REQUEST_END``: the vehicle stops sending (ArduPilot resumes logging after it)."""
        self.link.send(self.link.encoder.log_request_end_encode(self.link.target_system, self.link.target_component))

    def download(self, entry: LogEntry, path: str | Path, *, timeout: float = 600.0) -> TransferStats:
        """Write the whole log ``entry`` to ``path``; returns the transfer's figures."""
        data, stats = self.read(entry.id, 0, entry.size, timeout=timeout)
        self.end_transfer()
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
        return stats


def _ceil_block(x: int, ofs: int) -> int:
    """The first block start at or after ``x`` on the grid ``ofs + k * DATA_LEN``."""
    return ofs + -(-(x - ofs) // DATA_LEN) * DATA_LEN


def _pieces(holes: list[tuple[int, int]], window: int | None) -> list[tuple[int, int]]:
    """``holes`` cut into requests of at most ``window`` bytes (``None``: as they are)."""
    if window is None:
        return list(holes)
    return [(a, min(b, a + window)) for a0, b in holes for a in range(a0, b, window)]


def _holes(blocks: dict[int, bytes], ofs: int, end: int) -> list[tuple[int, int]]:
    """The ranges of ``[ofs, end)`` no block covers (blocks start at ``ofs + k * DATA_LEN``)."""
    holes = []
    start = None
    for k in range(ofs, end, DATA_LEN):
        if k in blocks:
            if start is not None:
                holes.append((start, k))
                start = None
        elif start is None:
            start = k
    if start is not None:
        holes.append((start, end))
    return holes


def _mcap_first_chunk_end(data: bytes) -> int | None:
    """Offset just past the first Chunk record of an MCAP file's first bytes, or ``None`` if not in ``data``."""
    if not data.startswith(MCAP_MAGIC):
        raise ValueError("not an MCAP file (bad magic)")
    pos = len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        nxt = pos + 9 + length
        if op == _MCAP_CHUNK:
            return nxt
        pos = nxt
    return None


def mcap_footer() -> bytes:
    """DataEnd + Footer (no summary section) + magic: what closes a stitched MCAP data section."""
    data_end = bytes([0x0F]) + struct.pack("<QI", 4, 0)  # data_section_crc 0: not computed
    footer = bytes([0x02]) + struct.pack("<QQQI", 20, 0, 0, 0)  # summary_start 0: no summary section
    return data_end + footer + MCAP_MAGIC


class McapWindows:
    """Test windows of a vehicle whose on-board log is an MCAP file being written.

    Parameters
    ----------
    client : LogClient
        The transport of the bytes.
    directory : str or Path
        Where the window files go (``<prefix>-<n>.mcap``).
    prefix : str, optional
        File name prefix. Default ``"vehicle-log"``.
    """

    def __init__(self, client: LogClient, directory: str | Path, prefix: str = "vehicle-log") -> None:
        self.client = client
        self.directory = Path(directory)
        self.prefix = prefix
        self.log_id: int | None = None
        self._head: bytes | None = None
        self.count = 0
        self.stats = TransferStats()
        self.downloads: list[dict[str, Any]] = []

    def probe(self) -> bool:
        """Whether the vehicle serves an MCAP log being written (fetches its first chunk once)."""
        try:
            # 6 tries: at 20 % loss each way 3 missed the list in ~1 session of 20 (0.36^3) and the test
            # fell back to telemetry; a vehicle without the protocol costs ~16 s once (ours and
            # ArduPilot answer an empty list at once)
            entries = self.client.list_logs(retries=6)
        except LinkTimeoutError:
            return False
        if not entries:
            return False
        entry = entries[-1]
        data, stats = self.client.read(entry.id, 0, min(entry.size, 4 * DATA_LEN))
        self.stats.add(stats)
        if not data.startswith(MCAP_MAGIC):
            return False
        head_end = _mcap_first_chunk_end(data)
        if head_end is None:
            more, stats = self.client.read(entry.id, len(data), 64 * 1024)
            self.stats.add(stats)
            data += more
            head_end = _mcap_first_chunk_end(data)
            if head_end is None:
                return False
        if head_end > len(data):
            more, stats = self.client.read(entry.id, len(data), head_end - len(data))
            self.stats.add(stats)
            data += more
        self.client.end_transfer()
        self._head = data[:head_end]
        self.log_id = entry.id
        return True

    def mark(self) -> int:
        """The log's size now (the vehicle closes its chunk in progress first): a window's start or end."""
        if self.log_id is None:
            raise RuntimeError("probe() first")
        return self.client.entry(self.log_id).size

    def fetch(self, start: int, end: int | None = None, *, timeout: float = 120.0) -> Path:
        """Download ``[start, end)`` (``end`` None: the size now) and write it as an MCAP file; returns its path."""
        if self.log_id is None or self._head is None:
            raise RuntimeError("probe() first")
        end = self.mark() if end is None else end
        t0 = time.monotonic()
        body = b""
        stats = TransferStats()
        if end > start:
            body, stats = self.client.read(self.log_id, start, end - start, timeout=timeout)
            self.client.end_transfer()
        self.stats.add(stats)
        self.count += 1
        path = self.directory / f"{self.prefix}-{self.count}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self._head + body + mcap_footer())
        self.downloads.append({"path": str(path), "bytes": len(body), "wall_s": time.monotonic() - t0,
                               "rounds": stats.rounds, "requests": stats.requests})
        return path
