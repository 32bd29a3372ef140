"""MCAP recording with the topics and schemas of contract.mcap_schemas (docs/interfaces.md §4).

JSON message encoding with ``jsonschema`` schemas; ``log_time = publish_time``
is vehicle time in integer ns, and every message also carries ``t`` (s).
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Any

from contract import SCHEMA_OF_TOPIC, register_topics

__all__ = ["McapRecorder", "record_axis_test"]

class McapRecorder:
    """Context manager writing one MCAP file; thread-safe ``write``.

    Parameters
    ----------
    path : str or Path
        Output file (parent directories are created).
    profile : str, optional
        MCAP profile string. Default ``""``.

    Examples
    --------
    >>> with McapRecorder("logs/x.mcap") as rec:            # doctest: +SKIP
    ...     rec.write("/events", 0.0, {"source": "assistant", "text": "start"})
    """

    def __init__(self, path: str | Path, *, profile: str = "") -> None:
        self.path = Path(path)
        self._profile = profile
        self._lock = threading.Lock()
        self._writer: Any = None
        self._file: Any = None
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self.count = 0
        self.last_t = 0.0

    def __enter__(self) -> "McapRecorder":
        from mcap.writer import Writer

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile=self._profile, library="mavtune")
        self._channels = register_topics(self._writer)
        return self

    def write(self, topic: str, t: float, fields: dict[str, Any]) -> None:
        """Write one message on ``topic`` at vehicle time ``t`` (s); ``t`` is added to the fields."""
        if topic not in self._channels:
            raise ValueError(f"topic must be one of {', '.join(SCHEMA_OF_TOPIC)}, got {topic!r}")
        if not math.isfinite(t) or t < 0:
            raise ValueError(f"t must be a finite vehicle time >= 0 s, got {t!r}")
        # A vehicle may send NaN/inf (JSON has no such numbers): record them as null
        # rather than fail in the link's reader thread and lose the session.
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in fields.items()}
        data = json.dumps({"t": t, **clean}, allow_nan=False).encode("utf-8")
        stamp = int(round(t * 1e9))
        with self._lock:
            if self._writer is None:
                raise ValueError(f"recorder {self.path} is closed")
            self._sequence += 1
            self._writer.add_message(self._channels[topic], log_time=stamp, data=data, publish_time=stamp,
                                     sequence=self._sequence)
            self.count += 1
            self.last_t = max(self.last_t, t)

    def event(self, t: float, text: str, source: str = "assistant") -> None:
        """An ``/events`` line."""
        self.write("/events", t, {"source": source, "text": text})

    def close(self) -> None:
        """Finish the file (idempotent)."""
        with self._lock:
            if self._writer is not None:
                self._writer.finish()
                self._writer = None
            if self._file is not None:
                self._file.close()
                self._file = None

    def __exit__(self, *exc: Any) -> None:
        self.close()


def record_axis_test(recorder: McapRecorder, record: Any) -> None:
    """Write one axis test of a cascade vehicle (a record with ``t, r, y, u, rate, rate_target``) to the log.

    ``/pid/<axis>``: ``desired`` = the rate target (rad/s), ``achieved`` = the body rate, ``u`` = the rate
    controller's output (the firmware's normalized units); ``/setpoint`` and ``/attitude``: the axis's
    commanded and measured angle (rad), the other axes null.
    """
    axis = record.axis
    for k in range(len(record.t)):
        t = float(record.t[k])
        if not math.isfinite(t) or t < 0:
            continue
        recorder.write(f"/pid/{axis}", t, {"desired": float(record.rate_target[k]), "achieved": float(record.rate[k]),
                                         "u": float(record.u[k])})
        recorder.write("/setpoint", t, {axis: float(record.r[k])})
        recorder.write("/attitude", t, {axis: float(record.y[k])})
