"""PX4's own log: download the ULog over LOG_REQUEST, and cut each flown test's record out of it.

The ULog holds the rate loop at its own rate (with ``SDLOG_PROFILE`` 24: 250 Hz on SIH), which
MAVLink telemetry does not carry: ``vehicle_torque_setpoint.xyz`` (the rate controller's
normalized output), ``vehicle_angular_velocity.xyz`` (the filtered body rate the controller
sees), ``vehicle_rates_setpoint`` (the attitude loop's output), ``vehicle_attitude`` and
``vehicle_attitude_setpoint`` (quaternions). ULog timestamps are µs since boot, the same clock
as ``ATTITUDE.time_boot_ms``: a test's phase times (vehicle s) index the log directly. The
parameter changes of the disturbance are in the log with their times, which replace the
client-side ones.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from assistant.link import Link
from assistant.log_download import LogClient, LogEntry, TransferStats
from assistant.vehicles.px4.flight import DISTURB_ROTORS, Px4Record, Px4Test

__all__ = ["LogDownload", "download_latest", "download_records", "read_records", "Px4LogError", "TOPICS"]

TOPICS = ("vehicle_torque_setpoint", "vehicle_angular_velocity", "vehicle_rates_setpoint", "vehicle_attitude",
          "vehicle_attitude_setpoint", "actuator_motors")
_AXIS_INDEX = {"roll": 0, "pitch": 1, "yaw": 2}


class Px4LogError(ValueError):
    """The ULog lacks what a record needs (topic, time span)."""


@dataclass(frozen=True)
class LogDownload:
    """One downloaded log: where it went, its entry, the transfer's figures, and the wall time spent waiting for its size to settle."""

    path: Path
    entry: LogEntry
    stats: TransferStats
    settle_wall_s: float

    @property
    def rate_mb_s(self) -> float:
        return self.entry.size / 1e6 / self.stats.wall_s if self.stats.wall_s > 0 else float("nan")


#: Bytes per LOG_REQUEST_DATA (4000 LOG_DATA): PX4 serves one request at a time, and a whole log asked for at once
#: comes with holes (measured in Hold: 2.6 MB in 3.5 s at once, 1.4-2.2 s in pieces of 360 kB; log_download.LogClient)
LOG_WINDOW_BYTES = 4000 * 90


def download_latest(link: Link, path: str | Path, *, settle_timeout: float = 10.0, timeout: float = 300.0,
                    poll_s: float = 0.3, settle: bool = True, previous: str | Path | None = None) -> LogDownload:
    """Download the vehicle's newest log (by ``LOG_ENTRY.time_utc``) to ``path`` once its size has stopped growing.

    PX4 keeps writing its buffer for a moment after the disarm: the size ``LOG_ENTRY`` gives
    right after it is short (measured: 34 kB short of 3.4 MB). The size is polled until two
    listings ``poll_s`` apart agree.

    Parameters
    ----------
    link : Link
        Open link with the vehicle heard.
    path : str or Path
        Where the ``.ulg`` goes.
    settle_timeout : float, optional
        Wall seconds to wait for the size to settle (then the last size is taken). Default 10.
    timeout : float, optional
        Wall seconds for the transfer. Default 300.
    poll_s : float, optional
        Wall seconds between two listings. Default 0.3.
    settle : bool, optional
        Wait for the size to settle (a landed flight's log); ``False`` takes the log as far as it is
        written now (the vehicle still armed: its size grows). Default True.
    previous : str or Path or None, optional
        An earlier download of the same log (a file is only ever appended to): only the bytes past
        it are fetched. Default None.

    Raises
    ------
    Px4LogError
        The vehicle lists no log.
    """
    if poll_s <= 0 or settle_timeout <= 0 or timeout <= 0:
        raise ValueError("poll_s, settle_timeout and timeout must be > 0 s")
    client = LogClient(link, depth=1, window=LOG_WINDOW_BYTES)
    t0 = time.monotonic()
    deadline = t0 + settle_timeout
    entries = client.list_logs()
    if not entries:
        raise Px4LogError("the vehicle lists no log (LOG_ENTRY num_logs 0)")
    # the newest by its time, not by id: PX4 numbers its logs in directory order, which is not the order they
    # were written in (measured: after three flights ids 0, 1, 2 held the 1st, the 3rd and the 2nd log)
    entry = max(entries, key=lambda e: (e.time_utc, e.id))
    while settle and time.monotonic() < deadline:
        next_poll = time.monotonic() + poll_s
        while time.monotonic() < next_poll:  # a listing costs a round trip: poll, do not spin
            time.sleep(0.02)
        now = client.entry(entry.id)
        if now.size == entry.size:
            break
        entry = now
    settle_s = time.monotonic() - t0
    head = Path(previous).read_bytes() if previous is not None and Path(previous).is_file() else b""
    if head and 0 < len(head) < entry.size:
        tail, stats = client.read(entry.id, len(head), entry.size - len(head), timeout=timeout)
        client.end_transfer()
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(head + tail)
    else:
        stats = client.download(entry, path, timeout=timeout)
    return LogDownload(path=Path(path), entry=entry, stats=stats, settle_wall_s=settle_s)


def _topic(ulog: Any, name: str) -> dict[str, np.ndarray] | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def _euler(q: np.ndarray) -> np.ndarray:
    q0, q1, q2, q3 = q
    roll = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    pitch = np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))
    yaw = np.unwrap(np.arctan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3)))
    return np.vstack([roll, pitch, yaw])


def _quat(data: Mapping[str, np.ndarray], prefix: str) -> np.ndarray:
    return np.vstack([np.asarray(data[f"{prefix}[{i}]"], dtype=float) for i in range(4)])


def _first_after(t: np.ndarray, mask: np.ndarray, t_from: float, t_to: float) -> float | None:
    """The first time in ``t_from..t_to`` where ``mask`` holds."""
    sel = np.flatnonzero((t >= t_from) & (t <= t_to) & mask)
    return float(t[sel[0]]) if sel.size else None


#: How far before the end of a test's measured part (its torque step, else its step's return) the log's torque
#: set-points may end, s: a few samples at 250 Hz.
_COVER_TOL_S = 0.05


def download_records(link: Link, path: str | Path, tests: Mapping[str, Px4Test], *, settle: bool = True,
                     attempts: int = 4, wait_s: float = 2.0,
                     sleep: Callable[[float], object] | None = None) -> tuple[LogDownload, dict[str, Px4Record]]:
    """Download the newest log and cut each test's record from it, fetching again while it does not cover them.

    PX4's logger writes from a buffer: on a loaded host the last test may not be in the file yet, armed or just
    landed (a stalled logger passes the size-settled check; seen at a load average of ~20). Between tries
    ``LOG_REQUEST_END`` is sent (PX4 builds its log list when its log handler is idle, and a listing that still
    shows an older log as the newest fails the same way) and ``wait_s`` passes (``sleep``: the caller's, in
    vehicle time; default wall clock).

    Raises
    ------
    Px4LogError
        The last try's error (no log, a missing topic, a test not covered).
    TimeoutError
        A transfer did not finish.
    """
    if attempts < 1:
        raise ValueError(f"attempts must be >= 1, got {attempts!r}")
    for attempt in range(attempts):
        got = download_latest(link, path, settle=settle)
        try:
            return got, read_records(path, tests)
        except Px4LogError:
            if attempt == attempts - 1:
                raise
            LogClient(link).end_transfer()
            (sleep or time.sleep)(wait_s)
    raise AssertionError("unreachable")


def read_records(path: str | Path, tests: Mapping[str, Px4Test]) -> dict[str, Px4Record]:
    """Each flown test's record from the ULog at ``path``, at the rate-controller output's rate.

    The set-point step times are the logged attitude set-point's (``vehicle_attitude_setpoint``,
    the first sample past half the step), the torque-step times the logged parameter changes;
    the flight's own times are the fallback.

    Raises
    ------
    Px4LogError
        A topic is missing or the log does not cover a test.
    """
    from pyulog import ULog

    try:
        ulog = ULog(str(path), list(TOPICS), disable_str_exceptions=True)
    except Exception as exc:  # noqa: BLE001 - pyulog raises many types for a damaged file
        raise Px4LogError(f"{path}: not a readable ULog ({type(exc).__name__}: {exc})") from None
    data = {name: _topic(ulog, name) for name in TOPICS}
    for name in TOPICS[:4]:
        if data[name] is None:
            raise Px4LogError(f"{path}: no {name} in this ULog (log with SDLOG_PROFILE bit 3/4 for the rate loop)")
    torque, gyro, rates_sp, att = (data[n] for n in TOPICS[:4])
    assert torque is not None and gyro is not None and rates_sp is not None and att is not None
    t_u = torque["timestamp"] * 1e-6
    t_w = gyro["timestamp"] * 1e-6
    t_rs = rates_sp["timestamp"] * 1e-6
    t_a = att["timestamp"] * 1e-6
    angles = _euler(_quat(att, "q"))
    att_sp = data["vehicle_attitude_setpoint"]
    sp_t, sp_angles = (att_sp["timestamp"] * 1e-6, _euler(_quat(att_sp, "q_d"))) if att_sp is not None else (None, None)
    # the times a parameter's value changed (PX4 logs a changed parameter again when another one changes)
    changes: dict[str, list[tuple[float, float]]] = {}
    last = {k: float(v) for k, v in ulog.initial_parameters.items()}
    for stamp, name, value in ulog.changed_parameters:
        if last.get(name) != float(value):
            changes.setdefault(name, []).append((stamp * 1e-6, float(value)))
        last[name] = float(value)
    out = {}
    for axis, test in tests.items():
        k = _AXIS_INDEX[axis]
        sel = (t_u >= test.t0) & (t_u <= test.t_end)
        used_end = test.t_off  # the torque step's end (else the return's): the recovery after it is not measured
        if t_u.size and (t_u[0] > test.t0 or t_u[-1] < used_end - _COVER_TOL_S) and sel.sum() >= 50:
            # a log that ends inside the measured test (the logger's buffer not yet in the file): a record cut
            # from it is a fragment whose fit can come out with any gain (negative ones seen); fetched again instead
            raise Px4LogError(f"{path}: the log covers the {axis} test only in part ({test.t0:.2f}..{test.t_end:.2f} s; "
                              f"it holds {t_u[0]:.2f}..{t_u[-1]:.2f} s)")
        if sel.sum() < 50:
            raise Px4LogError(f"{path}: the log does not cover the {axis} test ({test.t0:.2f}..{test.t_end:.2f} s; "
                              f"it holds {t_u[0]:.2f}..{t_u[-1]:.2f} s)" if t_u.size else
                              f"{path}: the log does not cover the {axis} test (it holds no torque set-point)")
        t = t_u[sel]
        u = np.asarray(torque[f"xyz[{k}]"], dtype=float)[sel]
        rate = np.interp(t, t_w, np.asarray(gyro[f"xyz[{k}]"], dtype=float))
        rate_target = np.interp(t, t_rs, np.asarray(rates_sp[("roll", "pitch", "yaw")[k]], dtype=float))
        y = np.interp(t, t_a, angles[k])
        t_step, t_back = test.t_step, test.t_back
        parts: dict[str, np.ndarray] = {}
        if sp_t is not None and sp_angles is not None:
            sp = sp_angles[k] - (test.level_yaw if axis == "yaw" else 0.0)
            if axis == "yaw":
                sp = (sp + np.pi) % (2 * np.pi) - np.pi
            past_half = np.abs(sp) > 0.5 * abs(test.amplitude)
            up = _first_after(sp_t, past_half, test.t_step - 0.2, test.t_back)
            down = _first_after(sp_t, ~past_half, test.t_back - 0.2, test.t_end)
            t_step = up if up is not None else t_step
            t_back = down if down is not None and down > t_step else t_back
            parts["attitude_sp"] = np.interp(t, sp_t, sp)
        if axis == "yaw":
            y = (y - test.level_yaw + np.pi) % (2 * np.pi) - np.pi
        t_dist, t_off = test.t_dist, test.t_off
        if t_dist is not None:
            name = f"CA_ROTOR{DISTURB_ROTORS[axis][0]}_CT"
            stamps = [ts for ts, _ in changes.get(name, []) if test.t_back <= ts <= test.t_end + 0.5]
            if len(stamps) >= 2:
                t_dist, t_off = stamps[0], stamps[1]
        r = np.where((t >= t_step) & (t < t_back), test.amplitude, 0.0)
        parts["motors"] = np.vstack([np.interp(t, data["actuator_motors"]["timestamp"] * 1e-6,
                                               np.asarray(data["actuator_motors"][f"control[{i}]"], dtype=float))
                                     for i in range(4)]) if data["actuator_motors"] is not None else np.zeros((0, t.size))
        out[axis] = Px4Record(axis=axis, t=t, r=r, y=y, u=u, rate=rate, rate_target=rate_target, t_step=t_step,
                              t_back=t_back, t_dist=t_dist, t_off=t_off, t_end=test.t_end, amplitude=test.amplitude,
                              disturbance=test.disturbance, parts=parts)
    return out
