"""Telemetry collection in vehicle time: ATTITUDE, ATTITUDE_TARGET and PID_TUNING per axis.

A :class:`Telemetry` is a link listener (it runs in the link's reader thread):
it stamps each ``PID_TUNING`` with the ``time_boot_ms`` of the ``ATTITUDE``
before it (docs/interfaces.md §3), keeps the samples per axis for the step
tests, and forwards everything to an optional :class:`McapRecorder`.

A link may deliver datagrams out of order (the SITL sends each control step's
ATTITUDE and PID_TUNINGs in one datagram): a late sample is inserted where its
time puts it, and the injected disturbance of a sample is looked up by its time,
so reordering costs nothing and loss costs only the lost samples.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from typing import Any

import numpy as np

from assistant.link import Link, LinkTimeoutError
from assistant.recorder import McapRecorder
from contract import AXIS_NUMBER, MAV_CMD_DISTURBANCE, euler_from_quaternion

__all__ = ["Telemetry", "AxisSamples", "PID_AXIS"]

PID_AXIS = {number: axis for axis, number in AXIS_NUMBER.items()}  # PID_TUNING.axis -> axis name
_FIELDS = ("t", "r", "y", "u")


class AxisSamples:
    """Growing arrays of one axis: ``t`` (s), ``r``, ``y`` (rad), ``u`` (V)."""

    def __init__(self) -> None:
        self._cols: dict[str, list[float]] = {k: [] for k in _FIELDS}

    def append(self, t: float, r: float, y: float, u: float) -> None:
        """Add one sample in time order (a late one is inserted; a second one at the same ``t`` dropped)."""
        cols = self._cols
        times = cols["t"]
        if not times or t > times[-1]:
            for key, value in zip(_FIELDS, (t, r, y, u)):
                cols[key].append(value)
            return
        i = bisect.bisect_left(times, t)
        if times[i] == t:
            return  # a PID_TUNING without a fresh ATTITUDE before it (lost packet): keep the first
        for key, value in zip(_FIELDS, (t, r, y, u)):
            cols[key].insert(i, value)

    def __len__(self) -> int:
        return len(self._cols["t"])

    def window(self, t0: float, t1: float) -> dict[str, np.ndarray]:
        """Samples with ``t0 <= t <= t1`` as arrays."""
        t = np.asarray(self._cols["t"])
        sel = (t >= t0) & (t <= t1)
        return {k: np.asarray(v)[sel] for k, v in self._cols.items()}


class Telemetry:
    """Collects the vehicle's telemetry in vehicle time (see module doc).

    Parameters
    ----------
    link : Link
        Open link; the collector registers itself as a listener.
    recorder : McapRecorder or None, optional
        Where to write ``/attitude``, ``/setpoint``, ``/pid/<axis>``. Default ``None``.
    """

    def __init__(self, link: Link, recorder: McapRecorder | None = None) -> None:
        self.link = link
        self.recorder = recorder
        self._lock = threading.Condition()
        self._attitude_t: float | None = None  # latest vehicle time seen, s
        self._stamp_t: float | None = None  # time of the last ATTITUDE received: stamps the PID_TUNINGs after it
        self.first_time: float | None = None  # vehicle time of the first ATTITUDE, s
        self.attitude: dict[str, float] = {}
        self.axes = {name: AxisSamples() for name in PID_AXIS.values()}
        # per axis: vehicle times (s) the injected disturbance changed, and the volts from then on
        self._d_times: dict[str, list[float]] = {name: [-math.inf] for name in PID_AXIS.values()}
        self._d_volts: dict[str, list[float]] = {name: [0.0] for name in PID_AXIS.values()}
        self._pending: tuple[str, float] | None = None
        self._unstamped: list[tuple[str, float]] = []  # acked disturbances waiting for the next ATTITUDE
        self.disturbance_times: dict[str, float] = {}  # vehicle time each axis's last disturbance began, s
        link.add_listener(self._on_message)

    def close(self) -> None:
        self.link.remove_listener(self._on_message)

    # --- reader-thread side --------------------------------------------------
    def _on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE":
            t = msg.time_boot_ms / 1000.0
            att = {"roll": msg.roll, "pitch": msg.pitch, "yaw": msg.yaw,
                   "rollspeed": msg.rollspeed, "pitchspeed": msg.pitchspeed, "yawspeed": msg.yawspeed}
            with self._lock:
                self._stamp_t = t
                if self._attitude_t is None or t > self._attitude_t:
                    self._attitude_t = t
                    self.attitude = att
                if self.first_time is None:
                    self.first_time = t
                started, self._unstamped = self._unstamped, []
                for axis, volts in started:
                    self.disturbance_times[axis] = t
                    i = bisect.bisect_right(self._d_times[axis], t)
                    del self._d_times[axis][i:], self._d_volts[axis][i:]  # a newer command replaces what follows
                    self._d_times[axis].append(t)
                    self._d_volts[axis].append(volts)
                self._lock.notify_all()
            if self.recorder is not None:
                self.recorder.write("/attitude", t, att)
                for axis, volts in started:
                    self.recorder.write("/disturbance", t, {"axis": axis, "volts": volts})
        elif kind == "PID_TUNING":
            pid_axis = PID_AXIS.get(msg.axis)
            t = self._stamp_t
            if pid_axis is None or t is None:
                return
            u = msg.P + msg.I + msg.D + msg.FF
            with self._lock:
                self.axes[pid_axis].append(t, msg.desired, msg.achieved, u)
                if self.recorder is not None:  # the log holds d as known now; window() looks it up again
                    d = self._d_volts[pid_axis][bisect.bisect_right(self._d_times[pid_axis], t) - 1]
            if self.recorder is not None:
                self.recorder.write(f"/pid/{pid_axis}", t, {"desired": msg.desired, "achieved": msg.achieved, "u": u,
                                                            "P": msg.P, "I": msg.I, "D": msg.D, "FF": msg.FF, "d": d})
        elif kind == "COMMAND_ACK" and msg.command == MAV_CMD_DISTURBANCE and msg.result == 0:
            # The vehicle applies the disturbance from its next control step on and sends the
            # ACK in that step's datagram, before its ATTITUDE: the start time is that ATTITUDE's.
            with self._lock:
                if self._pending is None or PID_AXIS.get(msg.result_param2) != self._pending[0]:
                    return  # a late ACK of another axis's command: not this one's start
                pending, self._pending = self._pending, None
                self._unstamped.append(pending)
        elif kind == "ATTITUDE_TARGET" and self.recorder is not None:
            roll, pitch, yaw = euler_from_quaternion(msg.q)
            self.recorder.write("/setpoint", msg.time_boot_ms / 1000.0, {"roll": roll, "pitch": pitch, "yaw": yaw})

    # --- caller side -----------------------------------------------------------
    @property
    def vehicle_time(self) -> float | None:
        """Latest ``ATTITUDE.time_boot_ms`` in s, or ``None`` before the first."""
        return self._attitude_t

    def window(self, axis: str, t0: float, t1: float) -> dict[str, np.ndarray]:
        """One axis's samples with ``t0 <= t <= t1`` (a consistent copy: the reader keeps appending).

        ``d`` (V), the injected disturbance at each sample, is looked up here, not when the
        sample came: a disturbance ACK that arrives late still applies to the samples after it.
        """
        with self._lock:
            w = self.axes[axis].window(t0, t1)
            changes = np.asarray(self._d_times[axis])
            volts = np.asarray(self._d_volts[axis])
        w["d"] = volts[np.searchsorted(changes, w["t"], side="right") - 1]
        return w

    def expect_disturbance(self, axis: str, volts: float | None) -> None:
        """Announce a disturbance command: ``volts`` count on ``axis`` from its accepted COMMAND_ACK on.

        ``volts=None`` withdraws the announcement (the vehicle refused).
        """
        with self._lock:
            self._pending = None if volts is None else (axis, float(volts))
            self.disturbance_times.pop(axis, None)

    def wait_disturbance_start(self, axis: str, wall_timeout: float) -> float:
        """Vehicle time (s) the last accepted disturbance on ``axis`` began (waits for the next ATTITUDE)."""
        deadline = time.monotonic() + wall_timeout
        with self._lock:
            while axis not in self.disturbance_times:
                self.link.check()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeoutError(f"no ATTITUDE after the disturbance on {axis} within {wall_timeout:g} s")
                self._lock.wait(min(remaining, 0.05))
            return self.disturbance_times[axis]

    def wait_until(self, t_vehicle: float, wall_timeout: float) -> float:
        """Block until vehicle time reaches ``t_vehicle`` (s); returns it.

        The wall deadline (monotonic) bounds the wait whatever the simulator speed.

        Raises
        ------
        LinkTimeoutError
            Vehicle time did not get there within ``wall_timeout`` s.
        LinkLostError
            The link was lost meanwhile.
        """
        deadline = time.monotonic() + wall_timeout
        with self._lock:
            while self._attitude_t is None or self._attitude_t < t_vehicle:
                self.link.check()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    now = self._attitude_t
                    raise LinkTimeoutError(f"vehicle time stuck at {now} s, wanted {t_vehicle:.3f} s "
                                           f"within {wall_timeout:g} s wall (no ATTITUDE?)")
                self._lock.wait(min(remaining, 0.05))
            return self._attitude_t

    def wait_first(self, wall_timeout: float) -> float:
        """Wait for the first ATTITUDE; returns its vehicle time in s."""
        return self.wait_until(-math.inf, wall_timeout)

