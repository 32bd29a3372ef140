"""The on-board MCAP log: topics and schemas of contract.mcap_schemas (docs/interfaces.md §4).

JSON messages with ``jsonschema`` schemas Foxglove can plot; ``log_time`` =
``publish_time`` = vehicle time in integer ns, and every message carries ``t``
(vehicle time, s). Use as a context manager so the file is always finalised.

The file can be read while it is written (the vehicle serves it over MAVLink,
``sitl.log_service``): the first chunk holds only the schemas, channels and one
event, and :meth:`McapLog.sync` closes the chunk in progress and flushes it, so
that every byte before the size it returns is a complete MCAP record. A reader
stitches ``[0, first chunk end)`` + whole chunks + a footer into a valid file.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType, IndexType, Writer

from contract import axis_from_number, register_topics


_PID_TOPICS = ("/pid/roll", "/pid/pitch", "/pid/yaw")
SLOW_EVERY = 10  # control steps between /attitude, /truth and unchanged /setpoint records (10 Hz)


def _ns(t: float) -> int:
    return int(round(t * 1e9))


class McapLog:
    """Context-managed MCAP writer of the SITL's state.

    Parameters
    ----------
    path : str or Path
        File to create (parent directories are made).
    decimate : int
        Log every ``decimate``-th control step of the 100 Hz streams. Default 1.
    """

    def __init__(self, path, decimate: int = 1):
        if int(decimate) != decimate or decimate < 1:
            raise ValueError(f"decimate must be an integer >= 1, got {decimate!r}")
        self.path = Path(path)
        self.decimate = int(decimate)
        self._file: BinaryIO | None = None
        self._writer: Any = None  # mcap.writer.Writer (untyped) while open
        self._channels: dict[str, int] = {}
        self._seq = 0
        self._last_setpoint: list[float] | None = None
        self.time_utc = 0  # wall clock at the start, s since 1970 (LOG_ENTRY.time_utc)
        self.size = 0  # bytes readable as complete records (updated by sync)

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        # Chunk indexes only: per-message indexes cost a third of the time and 6x the size.
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, index_types=IndexType.CHUNK)
        self._writer.start(profile="", library="mavtune-sitl")
        self._channels = register_topics(self._writer)
        self.time_utc = int(time.time())
        self.event(0.0, "sitl", "log start")
        self.sync()  # the first chunk: schemas and channels, so a reader of any later chunk range needs only this
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def sync(self) -> int:
        """Close the chunk in progress, flush the file; returns the bytes readable as whole records.

        mcap's ``Writer`` has no public call for this: its chunk finalisation is name-mangled
        (``_Writer__finalize_chunk``, mcap 1.x), checked when the log opens.
        """
        if self._writer is None:
            return self.size
        self._finalize_chunk()
        assert self._file is not None  # open while the writer is
        self._file.flush()
        self.size = self._file.tell()
        return self.size

    def _finalize_chunk(self) -> None:
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is None:
            raise RuntimeError("this mcap version has no Writer chunk finalisation: the log cannot be served while written")
        finalize()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._writer = None
        if self._file is not None:
            self.size = self._file.tell()
            self._file.close()
            self._file = None

    def _write(self, topic: str, t: float, record: dict) -> None:
        ns = _ns(t)
        self._seq += 1
        self._writer.add_message(self._channels[topic], log_time=ns, data=json.dumps(record).encode(), publish_time=ns, sequence=self._seq)

    def _write_raw(self, topic: str, ns: int, data: str) -> None:
        self._seq += 1
        self._writer.add_message(self._channels[topic], log_time=ns, data=data.encode(), publish_time=ns, sequence=self._seq)

    def step(self, sample, setpoint, truth=None) -> None:
        """Log one control step (a ``StepSample``), the set-point in force and optionally the true angles.

        ``/pid/*`` every step (what identification reads); ``/attitude`` and ``/truth``
        every ``SLOW_EVERY`` steps (the angles are in ``/pid/*.achieved`` at the full
        rate); ``/setpoint`` when it changes and every ``SLOW_EVERY`` steps.

        Numbers are written with 7 significant digits, the precision of the float32
        an autopilot's log stores (the vehicle serves this log over a telemetry
        radio: it is a third of the bytes of ``repr``). They are formatted directly
        (a finite float's ``format`` is JSON): ``json.dumps`` would be half of the
        logging cost.
        """
        k = sample.step
        if k % self.decimate:
            return
        t = sample.t
        ns = _ns(t)
        w = self._write_raw
        ts = repr(round(t, 6))
        slow = k % SLOW_EVERY == 0
        if slow:
            w("/attitude", ns, f'{{"t": {ts}, "roll": {sample.roll:.7g}, "pitch": {sample.pitch:.7g}, "yaw": {sample.yaw:.7g}, '
              f'"rollspeed": {sample.rollspeed:.7g}, "pitchspeed": {sample.pitchspeed:.7g}, "yawspeed": {sample.yawspeed:.7g}}}')
        if setpoint != self._last_setpoint or slow:
            self._last_setpoint = list(setpoint)
            w("/setpoint", ns, f'{{"t": {ts}, "roll": {setpoint[0]:.7g}, "pitch": {setpoint[1]:.7g}, "yaw": {setpoint[2]:.7g}}}')
        for topic, a in zip(_PID_TOPICS, sample.axes):
            w(topic, ns, f'{{"t": {ts}, "desired": {a.desired:.7g}, "achieved": {a.achieved:.7g}, "u": {a.u:.7g}, "P": {a.P:.7g}, '
              f'"I": {a.I:.7g}, "D": {a.D:.7g}, "FF": {a.FF:.7g}, "d": {a.d:.7g}}}')
        if truth is not None and slow:
            w("/truth", ns, f'{{"t": {ts}, "roll": {truth[0]:.7g}, "pitch": {truth[1]:.7g}, "yaw": {truth[2]:.7g}}}')

    def param(self, t: float, name: str, value, previous: float, accepted: bool) -> None:
        """Log a parameter set attempt (``value`` may be the text of a non-finite number)."""
        self._write("/params", t, dict(t=t, name=name, value=value, previous=previous, accepted=bool(accepted)))

    def disturbance(self, t: float, axis: int, volts: float) -> None:
        """Log an injected disturbance step (axis number 1 roll, 2 pitch, 3 yaw; V); the log names the axis."""
        self._write("/disturbance", t, dict(t=t, axis=axis_from_number(axis), volts=float(volts)))

    def event(self, t: float, source: str, text: str) -> None:
        """Log a free-text event."""
        self._write("/events", t, dict(t=t, source=source, text=text))

