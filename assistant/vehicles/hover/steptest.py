"""Step tests over MAVLink: telemetry rates, set-point steps, disturbance steps, envelope watch.

One test on a set of axes, in vehicle time (``ATTITUDE.time_boot_ms``)::

    settle ─┬─ step r = ±A ─┬─ disturbance d = V ─┬─ d = 0, r = 0 ─┬─ end
           t_step          t_dist                t_off            t_end

Waits are in vehicle time with a monotonic wall deadline on each, so the
simulator may run at any speed. The attitude is watched on every wait; leaving
the envelope aborts the test (set-point back to level, disturbance off) with
:class:`EnvelopeExceededError`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from assistant.link import CommandRejectedError, Link, LinkError, LinkTimeoutError
from assistant.log_download import LogClient, LogDownloadError, McapWindows
from assistant.telemetry import Telemetry
from contract import AXIS_NUMBER, MAV_CMD_DISTURBANCE, euler_from_quaternion, quaternion_from_euler

__all__ = [
    "TestPlan",
    "AxisRecord",
    "EnvelopeExceededError",
    "VehicleNotReadyError",
    "ReadyCheck",
    "set_idle_telemetry",
    "set_stream_rates",
    "set_telemetry_rates",
    "SUPERVISION_RATES",
    "StepTester",
]

_ATTITUDE_ONLY = 0b0100_0111  # SET_ATTITUDE_TARGET type_mask: ignore body rates and thrust


class EnvelopeExceededError(RuntimeError):
    """The attitude left the configured envelope during a test."""


class VehicleNotReadyError(RuntimeError):
    """Before a test the vehicle was not armed, level and still in time (the message says which)."""


@dataclass(frozen=True)
class ReadyCheck:
    """What "ready for a test" means: level within ``level_tol`` rad (roll, pitch), every body
    rate below ``rate_tol`` rad/s, both for ``still_for`` s, reached within ``wait`` s (vehicle time).

    Defaults: 3 deg, 3 deg/s, 0.5 s, 20 s (a rig resting on its stops at 37 deg levels in a few s).
    """

    level_tol: float = math.radians(3.0)
    rate_tol: float = math.radians(3.0)
    still_for: float = 0.5
    wait: float = 20.0

    def __post_init__(self) -> None:
        for name in ("level_tol", "rate_tol", "still_for", "wait"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _wrap(angle: float) -> float:
    """``angle`` in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class TestPlan:
    """Timing and amplitudes of one step test (vehicle time).

    Parameters
    ----------
    amplitude : float, optional
        Set-point step in rad. Default 0.0873 (5 deg, as in the paper's Section VI).
    disturbance : float, optional
        Disturbance step in V added to the axis input. Default -2 (0 = none).
    settle, hold, disturb, back : float, optional
        Durations in s: before the step (default 0.5), step held before the
        disturbance (default 3.5), disturbance held (default 3.5), after both
        are removed (default 1.0).
    envelope : float, optional
        Largest allowed |angle| in rad on the tested axes. Default 0.35 (20 deg).
    """

    __test__ = False  # not a pytest test class

    amplitude: float = math.radians(5.0)
    disturbance: float = -2.0
    settle: float = 0.5
    hold: float = 3.5
    disturb: float = 3.5
    back: float = 1.0
    envelope: float = 0.35

    def __post_init__(self) -> None:
        for name in ("amplitude", "disturbance", "settle", "hold", "disturb", "back", "envelope"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("settle", "hold", "disturb", "back"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 s, got {getattr(self, name)}")
        if self.hold <= 0:
            raise ValueError(f"hold must be > 0 s, got {self.hold}")
        if self.envelope <= 0:
            raise ValueError(f"envelope must be > 0 rad, got {self.envelope}")
        if not 0 < abs(self.amplitude) < self.envelope:
            raise ValueError(f"amplitude must be non-zero and inside the envelope (|A| < {self.envelope:g} rad), "
                             f"got {self.amplitude:g}")

    @property
    def duration(self) -> float:
        """Total vehicle time of one test in s."""
        return self.settle + self.hold + self.disturb + self.back


@dataclass
class AxisRecord:
    """One axis's samples of one test and its phase times (vehicle s)."""

    axis: str
    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    t_step: float
    t_dist: float | None
    t_off: float
    t_end: float
    amplitude: float
    volts: float
    gains: dict[str, float] = field(default_factory=dict)
    hold: float | None = None  # planned durations (s): the measured windows are cut to them so that
    disturb: float | None = None  # tests stretched by command latency compare with each other
    source: str = "telemetry"  # where t, r, y, u, d come from: "log" (the vehicle's own) or "telemetry"
    log_file: str | None = None  # the downloaded window, when source is "log"

    @property
    def max_gap(self) -> float:
        """Longest interval between samples, s (telemetry lost when much above the sample period)."""
        return float(np.max(np.diff(self.t))) if self.t.size > 1 else math.inf

    @property
    def window_ends(self) -> tuple[float | None, float]:
        """(end of the set-point window = disturbance start, end of the disturbance window), cut to the plan."""
        t_dist = self.t_dist
        if t_dist is None:
            end = self.t_off if self.hold is None else min(self.t_off, self.t_step + self.hold)
            return None, end
        end = self.t_off if self.disturb is None else min(self.t_off, t_dist + self.disturb)
        return t_dist, end

    def to_step_data(self) -> Any:
        """The samples as ``identification.StepData``."""
        from identification import StepData

        return StepData(t=self.t, u=self.u, y=self.y, r=self.r, d=self.d, axis=self.axis, source="mavtune steptest")


def set_telemetry_rates(link: Link, rate_hz: float, *, timeout: float = 0.5, confirm_s: float = 2.0,
                        rounds: int = 3) -> None:
    """Ask for ATTITUDE, PID_TUNING and ATTITUDE_TARGET at ``rate_hz`` and confirm they flow.

    What identification from telemetry needs (the fallback when the vehicle serves no
    log); see :func:`set_stream_rates` for the parameters.
    """
    if not 0 < rate_hz <= 1000:
        raise ValueError(f"rate_hz must be in (0, 1000] Hz, got {rate_hz}")
    set_stream_rates(link, {"ATTITUDE": rate_hz, "PID_TUNING": rate_hz, "ATTITUDE_TARGET": rate_hz},
                     timeout=timeout, confirm_s=confirm_s, rounds=rounds)


# During a test whose data come from the vehicle's log: the envelope, the vehicle clock and
# the set-point confirmation. About 1.3 kB/s of MAVLink 2 instead of ~25 kB/s at 100 Hz.
SUPERVISION_RATES: dict[str, float | None] = {"ATTITUDE": 20.0, "ATTITUDE_TARGET": 10.0, "PID_TUNING": None}


def set_stream_rates(link: Link, rates: Mapping[str, float | None], *, timeout: float = 0.5,
                     confirm_s: float = 2.0, rounds: int = 3) -> None:
    """Set each stream of ``rates`` (message name -> Hz, ``None`` = off) and confirm those on flow.

    An ACK of ``MAV_CMD_SET_MESSAGE_INTERVAL`` names only the command, so on a lossy
    link a late ACK of an earlier request can pass for this one's: each stream asked
    for is confirmed by what arrives (PID_TUNING present; timestamped ones two samples
    at most 1.5 intervals apart in vehicle time), and asked again if not.

    Parameters
    ----------
    rates : mapping of str to float or None
        Rate in Hz, in (0, 1000], or ``None`` to stop the stream.
    timeout : float, default 0.5
        First ACK wait of each request, s (see :meth:`Link.command_long`).
    confirm_s : float, default 2.0
        Wall time to see the streams after a round of requests, s.
    rounds : int, default 3
        Request rounds before giving up.

    Raises
    ------
    LinkTimeoutError
        A stream still missing after ``rounds`` rounds.
    """
    m = link.mavlink
    ids = {name: getattr(m, f"MAVLINK_MSG_ID_{name}") for name in rates}
    for name, hz in rates.items():
        if hz is not None and not 0 < hz <= 1000:
            raise ValueError(f"rates[{name!r}] must be in (0, 1000] Hz or None, got {hz}")
    for name, hz in rates.items():
        if hz is None:
            link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [ids[name], -1], timeout=timeout)
    missing = {name: hz for name, hz in rates.items() if hz is not None}
    for _ in range(max(1, rounds)):
        for name, hz in missing.items():
            link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [ids[name], 1e6 / hz], timeout=timeout)
        slowest = min(missing.values())
        for name in _streams_flowing(link, set(missing), 1.5e3 / slowest, confirm_s):
            del missing[name]
        if not missing:
            return
    asked = sorted({f"{hz:g} Hz" for hz in missing.values()})
    raise LinkTimeoutError(f"telemetry {', '.join(missing)} not streaming at {' / '.join(asked)} after {rounds} requests")


def _streams_flowing(link: Link, names: set[str], max_spacing_ms: float, wall_s: float) -> set[str]:
    """Which of ``names`` arrive within ``wall_s`` (timestamped ones at most ``max_spacing_ms`` apart)."""
    seen: set[str] = set()
    last_ms: dict[str, int] = {}
    deadline = time.monotonic() + wall_s
    with link.subscribe(names) as sub:
        while seen != names and (remaining := deadline - time.monotonic()) > 0:
            try:
                msg = sub.get(remaining)
            except LinkTimeoutError:
                break
            kind = msg.get_type()
            if kind == "PID_TUNING":
                seen.add(kind)
                continue
            t = msg.time_boot_ms
            if kind in last_ms and 0 < t - last_ms[kind] <= max_spacing_ms:
                seen.add(kind)
            last_ms[kind] = t
    return seen


IDLE_ATTITUDE_HZ = 10.0  # outside tests: enough for the envelope and the vehicle clock


def set_idle_telemetry(link: Link, *, timeout: float = 0.5) -> None:
    """Between tests: ATTITUDE at IDLE_ATTITUDE_HZ, PID_TUNING and ATTITUDE_TARGET off.

    Parameter traffic (backup, push, verify) then does not compete with 100 Hz
    streams, which a telemetry radio or a fast simulator would make it lose.
    """
    m = link.mavlink
    link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [m.MAVLINK_MSG_ID_ATTITUDE, 1e6 / IDLE_ATTITUDE_HZ], timeout=timeout)
    for msg_id in (m.MAVLINK_MSG_ID_PID_TUNING, m.MAVLINK_MSG_ID_ATTITUDE_TARGET):
        link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, -1], timeout=timeout)  # -1: stop the stream


class StepTester:
    """Runs step tests through a link and a telemetry collector.

    Parameters
    ----------
    link : Link
        Open link with the vehicle heard.
    telemetry : Telemetry
        Collector listening on ``link``.
    speed_floor : float, optional
        Slowest simulator speed assumed for wall deadlines (vehicle s per wall s).
        Default 0.5.
    on_phase : callable or None, optional
        ``on_phase(text)`` progress callback. Default ``None``.
    log_dir : str or Path or None, optional
        Where the test windows downloaded from the vehicle's on-board log go. ``None``
        (default): identify from telemetry only.
    log_prefix : str, optional
        File name prefix of the downloaded windows. Default ``"vehicle-log"``.

    Notes
    -----
    Where the data of a test come from is chosen once, at the first :meth:`prepare`:
    from the vehicle's own log (``LOG_REQUEST_*``, :class:`assistant.log_download.McapWindows`)
    when it serves one being written, live telemetry then dropping to
    ``SUPERVISION_RATES``; otherwise from 100 Hz telemetry. ``source`` says which and
    ``source_reason`` why.
    """

    def __init__(self, link: Link, telemetry: Telemetry, *, speed_floor: float = 0.5,
                 on_phase: Callable[[str], None] | None = None, log_dir: str | Path | None = None,
                 log_prefix: str = "vehicle-log", on_tick: Callable[[], None] | None = None,
                 ready: ReadyCheck | None = None) -> None:
        if speed_floor <= 0:
            raise ValueError(f"speed_floor must be > 0, got {speed_floor}")
        self.link = link
        self.telemetry = telemetry
        self.speed_floor = float(speed_floor)
        self.on_phase = on_phase or (lambda text: None)
        self.on_tick = on_tick or (lambda: None)
        self.ready = ready or ReadyCheck()
        self.disturbance_supported: bool | None = None
        # The set-point held, absolute (rad). Yaw is taken from the vehicle before the first command:
        # a set-point is never an absolute move to a yaw of 0 the vehicle is not at.
        self.setpoint: dict[str, float | None] = {"roll": 0.0, "pitch": 0.0, "yaw": None}
        self.windows = McapWindows(LogClient(link), log_dir, log_prefix) if log_dir is not None else None
        self.source: str | None = None  # "log" or "telemetry", chosen at the first prepare()
        self.source_reason = ""
        self._latencies: list[float] = []  # vehicle s from sending a set-point change to its effect
        self._last_stamp = -1  # ms: set-point stamps strictly increase, so the vehicle can drop a reordered one
        self.download_vehicle_s = 0.0  # vehicle time the last run spent downloading its log window

    def prepare(self, rate_hz: float) -> str:
        """Choose the data source (once) and set the streams a test needs; returns the source.

        ``rate_hz`` is the telemetry rate of the fallback (ATTITUDE, PID_TUNING, ATTITUDE_TARGET).
        """
        if self.source is None:
            if self.windows is None:
                self.source, self.source_reason = "telemetry", "no log directory given"
            elif self.windows.probe():
                self.source = "log"
                self.source_reason = "the vehicle serves its on-board log (LOG_REQUEST_DATA)"
            else:
                self.source = "telemetry"
                self.source_reason = "the vehicle serves no on-board log being written: identifying from telemetry"
            self.on_phase(f"data source: {self.source} ({self.source_reason})")
        if self.source == "log":
            set_stream_rates(self.link, SUPERVISION_RATES)
        else:
            set_telemetry_rates(self.link, rate_hz)
        return self.source

    # --- commands -------------------------------------------------------------
    def command_setpoint(self, angles: dict[str, float], *, retries: int = 5, timeout: float = 1.0) -> float:
        """Send a quaternion set-point and confirm it in PID_TUNING.desired (bounded retries).

        Returns
        -------
        float
            Vehicle time (s) of the first sample that showed the new set-point
            on every axis of ``angles``.
        """
        if self.setpoint["yaw"] is None:
            self.setpoint["yaw"] = float(self.telemetry.attitude.get("yaw", 0.0))
        previous = [self.setpoint["roll"], self.setpoint["pitch"], self.setpoint["yaw"]]
        self.setpoint.update(angles)
        full = self._held()
        q = quaternion_from_euler(*full)
        enc = self.link.encoder
        want = {AXIS_NUMBER[a]: v for a, v in angles.items()}
        stamps: dict[int, float] = {}

        def matches(msg: Any) -> bool:  # runs in the reader thread, before the telemetry listener
            if msg.get_type() == "ATTITUDE_TARGET":  # the whole set-point in force, stamped
                got = euler_from_quaternion(msg.q)
                if all(abs(math.remainder(g - w, 2 * math.pi)) < 1e-4 for g, w in zip(got, full)):
                    for axis in want:
                        stamps.setdefault(axis, msg.time_boot_ms / 1000.0)
                    return True
                return False
            # yaw's desired is reported next to the unwrapped angle: compare modulo a turn
            if msg.axis in want and abs(_wrap(msg.desired - want[msg.axis])) < 1e-4:
                stamps.setdefault(msg.axis, self.telemetry.vehicle_time or 0.0)
                return True
            return False

        confirm = "ATTITUDE_TARGET" if self.source == "log" else "PID_TUNING"
        changed = full != previous
        sent_at = self.telemetry.vehicle_time
        with self.link.subscribe(confirm, matches) as sub:
            for attempt in range(retries):
                # a retry sent just before the next command can be delivered after it (link jitter): strictly
                # increasing stamps let the vehicle tell the older one (sitl.server drops it)
                stamp = max(int((self.telemetry.vehicle_time or 0.0) * 1000), self._last_stamp + 1) & 0xFFFFFFFF
                self._last_stamp = stamp
                self.link.send(enc.set_attitude_target_encode(stamp, self.link.target_system,
                                                              self.link.target_component, _ATTITUDE_ONLY, q,
                                                              0.0, 0.0, 0.0, 0.0))
                deadline = time.monotonic() + timeout
                while len(stamps) < len(want) and time.monotonic() < deadline:
                    try:
                        sub.get(max(1e-3, deadline - time.monotonic()))
                    except LinkTimeoutError:
                        break
                if len(stamps) == len(want):
                    if changed and attempt == 0 and sent_at is not None:
                        self._latencies.append(max(stamps.values()) - sent_at)
                    return max(stamps.values())
        raise LinkTimeoutError(f"set-point {angles} not confirmed by {confirm} after {retries} tries")

    def _held(self) -> list[float]:
        """The absolute set-point held, [roll, pitch, yaw] (rad); yaw is known from the first command on."""
        roll, pitch, yaw = self.setpoint["roll"], self.setpoint["pitch"], self.setpoint["yaw"]
        if roll is None or pitch is None or yaw is None:
            raise RuntimeError(f"set-point not complete: {self.setpoint}")
        return [roll, pitch, yaw]

    @property
    def lead(self) -> float:
        """Vehicle seconds a command takes to act, as last seen (the smallest of the last 5 set-point changes).

        What the telemetry shows lags the vehicle by the downlink, and a command reaches it
        after the uplink: a phase ends when its command arrives, so the waits end this much
        early and each phase lasts as planned on a slow link too (identification then sees
        the same data composition whatever the latency).
        """
        return max(0.0, min(self._latencies[-5:])) if self._latencies else 0.0

    def inject_disturbance(self, axis: str, volts: float, *, timeout: float = 0.5, duration: float = 0.0) -> bool:
        """Add ``volts`` to ``axis``'s input for ``duration`` s of vehicle time (0: until replaced); ``False`` when the vehicle has no injection."""
        if self.disturbance_supported is False:
            return False
        m = self.link.mavlink
        self.telemetry.expect_disturbance(axis, volts)
        number = AXIS_NUMBER[axis]
        accepted = m.MAV_RESULT_ACCEPTED
        # An accepted injection ACK echoes its axis in result_param2 (docs/interfaces.md).
        result = self.link.command_long(MAV_CMD_DISTURBANCE, [number, volts, duration], timeout=timeout,
                                        accept_unsupported=True,
                                        answers=lambda a: a.result != accepted or a.result_param2 == number)
        self.disturbance_supported = result != m.MAV_RESULT_UNSUPPORTED
        if not self.disturbance_supported:
            self.telemetry.expect_disturbance(axis, None)
        return self.disturbance_supported

    def make_safe(self, axes: Iterable[str]) -> list[str]:
        """Level set-point and no disturbance; returns the problems met (the link may be gone)."""
        problems = []
        axes = list(axes)
        try:  # level roll and pitch; yaw holds where it is (never an absolute turn)
            yaw = self.telemetry.attitude.get("yaw")
            hold = {a: (float(yaw) if yaw is not None else 0.0) if a == "yaw" else 0.0 for a in axes}
            self.command_setpoint(hold, retries=2, timeout=0.3)
        except (LinkError, LinkTimeoutError) as exc:
            problems.append(f"level set-point: {exc}")
        if self.disturbance_supported:
            for axis in axes:
                try:
                    self.inject_disturbance(axis, 0.0, timeout=0.3)
                except (LinkError, LinkTimeoutError) as exc:
                    problems.append(f"clear disturbance on {axis}: {exc}")
        return problems

    # --- waiting ----------------------------------------------------------------
    def _wait(self, t_vehicle: float, axes: list[str], envelope: float,
              base: dict[str, float] | None = None) -> None:
        """Wait for vehicle time ``t_vehicle`` watching the envelope (around ``base``) at every ATTITUDE."""
        wall = (t_vehicle - (self.telemetry.vehicle_time or 0.0)) / self.speed_floor + 2.0
        chunk_end = self.telemetry.vehicle_time or 0.0
        base = base or {}
        while chunk_end < t_vehicle:
            chunk_end = min(t_vehicle, chunk_end + 0.05)
            now = self.telemetry.wait_until(chunk_end, max(wall, 2.0))
            chunk_end = max(chunk_end, now)
            self.on_tick()
            att = self.telemetry.attitude
            for axis in axes:
                angle = _wrap(att.get(axis, 0.0) - base.get(axis, 0.0))
                if abs(angle) > envelope:
                    raise EnvelopeExceededError(f"{axis} at {math.degrees(angle):.1f} deg left the envelope "
                                                f"of ±{math.degrees(envelope):.1f} deg at t={now:.2f} s")

    # --- before a test ---------------------------------------------------------------
    def pretest(self, axes: Iterable[str]) -> dict[str, float]:
        """Bring the vehicle level and still before a test; returns the base attitude of the test.

        Commands roll = pitch = 0 with yaw held where it is, then waits (vehicle time,
        ``self.ready.wait`` at most) until roll and pitch are within ``level_tol`` and every
        body rate below ``rate_tol`` for ``still_for`` s. The set-point steps of the test
        are relative to the returned base (yaw: the attitude at the start of the test).

        Raises
        ------
        VehicleNotReadyError
            Not level and still in time (the message gives the attitude and rates).
        """
        c = self.ready
        self.on_phase("level and still")
        att = self.telemetry.attitude
        yaw = float(att.get("yaw", 0.0))
        self.command_setpoint({"roll": 0.0, "pitch": 0.0, "yaw": yaw})
        start = self.telemetry.vehicle_time or 0.0
        now, still_since = start, None
        wall = c.wait / self.speed_floor + 2.0
        while True:
            now = self.telemetry.wait_until(now + 0.05, wall)
            self.on_tick()
            att = self.telemetry.attitude
            level = max(abs(att.get("roll", 0.0)), abs(att.get("pitch", 0.0)))
            rate = max(abs(att.get(k, 0.0)) for k in ("rollspeed", "pitchspeed", "yawspeed"))
            if level <= c.level_tol and rate <= c.rate_tol:
                still_since = now if still_since is None else still_since
                if now - still_since >= c.still_for:
                    break
            else:
                still_since = None
            if now - start > c.wait:
                raise VehicleNotReadyError(
                    f"not ready for a test after {c.wait:g} s: roll {math.degrees(att.get('roll', 0.0)):.1f} deg, "
                    f"pitch {math.degrees(att.get('pitch', 0.0)):.1f} deg (level within "
                    f"{math.degrees(c.level_tol):g} deg asked), largest rate {math.degrees(rate):.1f} deg/s "
                    f"(still below {math.degrees(c.rate_tol):g} deg/s asked)")
        base = {"roll": 0.0, "pitch": 0.0, "yaw": float(self.setpoint["yaw"] or 0.0)}
        return {a: base[a] for a in axes}

    # --- the test ----------------------------------------------------------------
    def run(self, axes: Iterable[str], plan: TestPlan, gains: dict[str, dict[str, float]] | None = None
            ) -> dict[str, AxisRecord]:
        """Run one test on ``axes`` at once and return each axis's record.

        Raises
        ------
        EnvelopeExceededError
            The attitude left ``plan.envelope`` (the vehicle is made safe first).
        LinkLostError, LinkTimeoutError
            The link failed.
        """
        axes = list(axes)
        for axis in axes:
            if axis not in AXIS_NUMBER:
                raise ValueError(f"axis must be one of roll, pitch, yaw, got {axis!r}")
        self.telemetry.wait_first(5.0 / self.speed_floor)
        base = self.pretest(axes)
        t0 = self.telemetry.vehicle_time or 0.0  # the record starts once level and still
        log_start = self.windows.mark() if self.source == "log" and self.windows is not None else None  # every control step of the test lies after it
        from_log = log_start is not None
        try:
            self.on_phase("settle")
            t_start = min(t0, self.command_setpoint(dict(base)))
            self._wait(t_start + plan.settle, axes, plan.envelope, base)
            self.on_phase("set-point step")
            t_step = self.command_setpoint({a: base[a] + plan.amplitude for a in axes})
            lead = self.lead if from_log else 0.0  # telemetry: the windows are cut to the plan instead
            self._wait(t_step + plan.hold - min(lead, plan.hold / 2), axes, plan.envelope, base)
            t_dist: dict[str, float] | None = None
            if plan.disturbance != 0.0 and plan.disturb > 0:
                self.on_phase("disturbance step")
                # From the log, the vehicle itself ends the disturbance after plan.disturb (param3): the
                # phase lasts as planned whatever the link's latency (telemetry looks d up from the ACKs).
                duration = plan.disturb if from_log else 0.0
                injected = [self.inject_disturbance(a, plan.disturbance, duration=duration) for a in axes]
                if all(injected):
                    t_dist = {a: self.telemetry.wait_disturbance_start(a, 2.0 / self.speed_floor) for a in axes}
                    self._wait(min(t_dist.values()) + plan.disturb - min(lead, plan.disturb / 2), axes,
                               plan.envelope, base)
            self.on_phase("back to level")
            t_off = self.command_setpoint(dict(base))  # ends both windows
            if t_dist is not None:
                for axis in axes:
                    self.inject_disturbance(axis, 0.0)
            self._wait(t_off + plan.back, axes, plan.envelope, base)
            t_end = self.telemetry.vehicle_time
            if t_end is None:  # wait_first() above saw an ATTITUDE: the vehicle time is never unset again
                raise RuntimeError("no vehicle time at the end of the test")
        except (EnvelopeExceededError, CommandRejectedError):
            self.make_safe(axes)
            raise
        self.download_vehicle_s = 0.0
        if log_start is not None:
            before = self.telemetry.vehicle_time or t_end
            windows = self._log_windows(axes, log_start, t_start, t_end)
            self.download_vehicle_s = max(0.0, (self.telemetry.vehicle_time or before) - before)
        else:
            windows = {axis: self.telemetry.window(axis, t_start, t_end) for axis in axes}
        records = {}
        for axis in axes:
            w = _relative(windows[axis], t_step)
            # The vehicle applied each change at the first sample showing it (not when we saw the echo).
            step_at = _first_time(w["t"], np.abs(w["r"] - plan.amplitude) < 1e-4, t_step)
            off_at = _first_time(w["t"], (w["t"] > step_at) & (np.abs(w["r"]) < 1e-4), t_off)
            dist_at = None if t_dist is None else t_dist[axis]
            if from_log and t_dist is not None:  # the log has the disturbance of every step: no ACK timing
                dist_at = _first_time(w["t"], (w["t"] > step_at) & (np.abs(w["d"] - plan.disturbance) < 1e-6),
                                      t_dist[axis])
            if from_log:  # the planned settle and back around the step: the same data whatever the latency
                keep = (w["t"] >= step_at - plan.settle - 1e-9) & (w["t"] <= off_at + plan.back + 1e-9)
                w = {k: (v[keep] if isinstance(v, np.ndarray) else v) for k, v in w.items()}
                t_end = min(t_end, float(w["t"][-1])) if w["t"].size else t_end
            records[axis] = AxisRecord(axis=axis, t=w["t"], r=w["r"], y=w["y"], u=w["u"], d=w["d"],
                                       t_step=step_at, t_dist=dist_at,
                                       t_off=off_at, t_end=t_end,
                                       amplitude=plan.amplitude, volts=plan.disturbance if t_dist is not None else 0.0,
                                       hold=plan.hold, disturb=plan.disturb,
                                       gains=dict((gains or {}).get(axis, {})),
                                       source="log" if from_log else "telemetry",
                                       log_file=w.get("file"))
        return records

    def _log_windows(self, axes: list[str], log_start: int, t_start: float, t_end: float
                     ) -> dict[str, dict[str, Any]]:
        """Each axis's samples in ``[t_start, t_end]`` from the vehicle's log, downloaded now."""
        from identification import read_log
        from identification import IdentificationError

        if self.windows is None:
            raise RuntimeError("no log windows: the test data comes from telemetry")
        self.on_phase("log download")
        try:
            path = self.windows.fetch(log_start, timeout=max(60.0, 20.0 / self.speed_floor))
            data = read_log(path)
        except (LogDownloadError, IdentificationError) as exc:
            raise LinkTimeoutError(f"test window not read from the vehicle's log: {exc}") from exc
        out = {}
        recorder = self.telemetry.recorder
        for axis in axes:
            sd = data.get(axis)
            if sd is None:
                raise LinkTimeoutError(f"the vehicle's log {path} has no {axis} data")
            sel = (sd.t >= t_start) & (sd.t <= t_end)
            zeros = np.zeros(int(sel.sum()))
            w = {"t": sd.t[sel], "r": sd.r[sel] if sd.r is not None else zeros, "y": sd.y[sel], "u": sd.u[sel],
                 "d": sd.d[sel] if sd.d is not None else zeros, "file": str(path)}
            out[axis] = w
            if recorder is not None:  # the session log keeps the test data it was identified from
                for t, r, y, u, d in zip(w["t"], w["r"], w["y"], w["u"], w["d"]):
                    recorder.write(f"/pid/{axis}", float(t), {"desired": float(r), "achieved": float(y), "u": float(u),
                                                              "d": float(d)})
        return out


def _relative(w: dict[str, Any], t_step: float) -> dict[str, Any]:
    """The window with ``r`` and ``y`` taken relative to the base set-point (the set-point held
    before the step, in the vehicle's own frame: yaw's may be unwrapped past a turn)."""
    before = w["r"][w["t"] < t_step]
    if before.size == 0 or not np.any(np.abs(before) > 0):
        return w
    base = float(np.median(before))
    return {**w, "r": w["r"] - base, "y": w["y"] - base}


def _first_time(t: np.ndarray, mask: np.ndarray, default: float) -> float:
    hits = np.flatnonzero(mask)
    return float(t[hits[0]]) if hits.size else float(default)
