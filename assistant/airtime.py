"""Where a tune's seconds go: phase marks on the vehicle's clock and the wall clock, and the armed spans.

A vehicle marks each phase as it starts (the session's phases, and its own inside them: take-off,
the test data check, landing) with its vehicle time, the wall clock and the CPU time of the
thread that runs the session (``time.thread_time``: what the compute cost, whatever else loads
the machine), and notes when it armed and disarmed. :meth:`AirTime.summary` splits the armed vehicle time and the wall time over the
phases: what the vehicle spent in the air while mavtune computed is the armed time of the
compute phases.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

__all__ = ["AirTime", "COMPUTE_PHASES"]

#: The phases in which mavtune computes while the vehicle waits: the rate fit of the test data
#: (``<test>: data check``, reused by ``identify``), the design with its mapping, the gate.
COMPUTE_PHASES = ("test: data check", "re-test: data check", "identify", "design", "gate")


@dataclass
class AirTime:
    """Phase marks and armed spans of one session (vehicle s and wall s).

    Attributes
    ----------
    marks : list of (str, float or None, float, float)
        ``(phase, vehicle time or None when not known yet, wall time, thread CPU time)`` at each phase start.
    spans : list of [float, float or None]
        ``[armed at, disarmed at]`` in vehicle s (``None``: still armed).
    """

    marks: list[tuple[str, float | None, float, float]] = field(default_factory=list)
    spans: list[list[float | None]] = field(default_factory=list)

    def mark(self, phase: str, vehicle_t: float | None, wall_t: float | None = None, cpu_t: float | None = None) -> None:
        """Phase ``phase`` starts at vehicle time ``vehicle_t`` (s; ``None`` if unknown), wall ``wall_t``
        (``time.monotonic()`` s; default now) and CPU ``cpu_t`` (``time.thread_time()`` s of the session's
        thread; default now: call from that thread)."""
        if not phase:
            raise ValueError("phase must be a non-empty name")
        self.marks.append((phase, vehicle_t, time.monotonic() if wall_t is None else float(wall_t),
                           time.thread_time() if cpu_t is None else float(cpu_t)))

    def armed(self, vehicle_t: float) -> None:
        """The vehicle armed at ``vehicle_t`` (s)."""
        if self.spans and self.spans[-1][1] is None:
            return  # already armed
        self.spans.append([float(vehicle_t), None])

    def disarmed(self, vehicle_t: float) -> None:
        """The vehicle disarmed (landed) at ``vehicle_t`` (s)."""
        if self.spans and self.spans[-1][1] is None:
            self.spans[-1][1] = float(vehicle_t)

    def armed_s(self, now: float | None) -> float:
        """Vehicle s armed, up to ``now`` (s) for a span still open (0 for it when ``now`` is None)."""
        total = 0.0
        for t0, t1 in self.spans:
            end = t1 if t1 is not None else now
            if t0 is not None and end is not None:
                total += max(0.0, end - t0)
        return total

    def _armed_within(self, a: float, b: float, now: float | None) -> float:
        out = 0.0
        for t0, t1 in self.spans:
            end = t1 if t1 is not None else now
            if t0 is not None and end is not None:
                out += max(0.0, min(b, end) - max(a, t0))
        return out

    def summary(self, now: float | None, wall_now: float | None = None, cpu_now: float | None = None) -> dict[str, Any]:
        """The JSON figures (vehicle s and wall s), ``now`` the vehicle time at the end.

        Returns
        -------
        dict
            ``armed_s`` (vehicle s armed in all), ``phases`` (per phase, in order of first start:
            ``armed_s`` vehicle s armed in it, ``wall_s`` wall s in it, airborne or not, ``cpu_s`` CPU s of
            the session's thread in it; a phase entered again adds up), ``compute_wall_s``,
            ``compute_cpu_s`` and ``compute_armed_s`` (the same, summed over :data:`COMPUTE_PHASES`).
            ``cpu_now``: the thread's CPU time at the end (default now, for a call from that thread).
        """
        wall_end = time.monotonic() if wall_now is None else float(wall_now)
        cpu_end = time.thread_time() if cpu_now is None else float(cpu_now)
        phases: dict[str, dict[str, float]] = {}
        for i, (name, v0, w0, c0) in enumerate(self.marks):
            _, v1, w1, c1 = self.marks[i + 1] if i + 1 < len(self.marks) else (name, now, wall_end, cpu_end)
            entry = phases.setdefault(name, {"armed_s": 0.0, "wall_s": 0.0, "cpu_s": 0.0})
            entry["wall_s"] += max(0.0, w1 - w0)
            entry["cpu_s"] += max(0.0, c1 - c0)
            if v0 is not None and v1 is not None and math.isfinite(v0) and math.isfinite(v1):
                entry["armed_s"] += self._armed_within(v0, v1, now)
        compute = [phases[p] for p in COMPUTE_PHASES if p in phases]
        return {"armed_s": self.armed_s(now), "phases": phases,
                "compute_wall_s": sum(p["wall_s"] for p in compute), "compute_cpu_s": sum(p["cpu_s"] for p in compute),
                "compute_armed_s": sum(p["armed_s"] for p in compute)}
