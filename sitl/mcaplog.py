"""The on-board MCAP log: topics and schemas of contract.mcap_schemas (docs/interfaces.md §4).

JSON messages with ``jsonschema`` schemas Foxglove can plot; ``log_time`` =
``publish_time`` = vehicle time in integer ns, and every message carries ``t``
(vehicle time, s). Use as a context manager so the file is always finalised.
"""

from __future__ import annotations

import json
from pathlib import Path

from mcap.writer import CompressionType, IndexType, Writer

from contract import axis_from_number, register_topics


_PID_TOPICS = ("/pid/roll", "/pid/pitch", "/pid/yaw")
SETPOINT_EVERY = 10  # control steps between /setpoint records when it does not change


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
        self._file = None
        self._writer = None
        self._channels = {}
        self._seq = 0
        self._last_setpoint = None

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        # Chunk indexes only: per-message indexes cost a third of the time and 6x the size.
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, index_types=IndexType.CHUNK)
        self._writer.start(profile="", library="mavtune-sitl")
        self._channels = register_topics(self._writer)
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._writer = None
        if self._file is not None:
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

        ``/attitude``, ``/pid/*`` and ``/truth`` every step; ``/setpoint`` when it
        changes and every ``SETPOINT_EVERY`` steps (``/pid/*.desired`` has it at 100 Hz).

        The 100 Hz records are formatted directly (``repr`` of a finite float is
        JSON): ``json.dumps`` would be half of the logging cost.
        """
        if sample.step % self.decimate:
            return
        t = sample.t
        ns = _ns(t)
        w = self._write_raw
        w("/attitude", ns, f'{{"t": {t!r}, "roll": {sample.roll!r}, "pitch": {sample.pitch!r}, "yaw": {sample.yaw!r}, '
          f'"rollspeed": {sample.rollspeed!r}, "pitchspeed": {sample.pitchspeed!r}, "yawspeed": {sample.yawspeed!r}}}')
        if setpoint != self._last_setpoint or sample.step % SETPOINT_EVERY == 0:  # on change, else 10 Hz
            self._last_setpoint = list(setpoint)
            w("/setpoint", ns, f'{{"t": {t!r}, "roll": {setpoint[0]!r}, "pitch": {setpoint[1]!r}, "yaw": {setpoint[2]!r}}}')
        for topic, a in zip(_PID_TOPICS, sample.axes):
            w(topic, ns, f'{{"t": {t!r}, "desired": {a.desired!r}, "achieved": {a.achieved!r}, "u": {a.u!r}, "P": {a.P!r}, '
              f'"I": {a.I!r}, "D": {a.D!r}, "FF": {a.FF!r}, "d": {a.d!r}}}')
        if truth is not None:
            w("/truth", ns, f'{{"t": {t!r}, "roll": {truth[0]!r}, "pitch": {truth[1]!r}, "yaw": {truth[2]!r}}}')

    def param(self, t: float, name: str, value, previous: float, accepted: bool) -> None:
        """Log a parameter set attempt (``value`` may be the text of a non-finite number)."""
        self._write("/params", t, dict(t=t, name=name, value=value, previous=previous, accepted=bool(accepted)))

    def disturbance(self, t: float, axis: int, volts: float) -> None:
        """Log an injected disturbance step (axis number 1 roll, 2 pitch, 3 yaw; V); the log names the axis."""
        self._write("/disturbance", t, dict(t=t, axis=axis_from_number(axis), volts=float(volts)))

    def event(self, t: float, source: str, text: str) -> None:
        """Log a free-text event."""
        self._write("/events", t, dict(t=t, source=source, text=text))

