"""The vehicle as the tune session sees it, over MAVLink (link, parameters, telemetry, step tests, log)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from assistant.link import Link, LinkError, LinkTimeoutError
from assistant.params import GainSets, ParamClient
from assistant.profiles import VehicleProfile, by_name, detect
from assistant.recorder import McapRecorder
from assistant.steptest import StepTester, TestPlan, set_idle_telemetry
from assistant.telemetry import Telemetry

__all__ = ["MavlinkVehicle"]

_ARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM


class MavlinkVehicle:
    """Implements :class:`assistant.session.VehicleLike` over a :class:`Link`.

    Parameters
    ----------
    link : Link
        Not yet opened link (``connect`` opens it).
    backup_path : str or Path
        Where the parameter backup JSON goes.
    log_path : str or Path or None, optional
        MCAP log of the session; ``None`` records nothing. Default ``None``.
    rate_hz : float, optional
        Telemetry rate asked for ATTITUDE, PID_TUNING, ATTITUDE_TARGET. Default 100.
    connect_timeout : float, optional
        Wall seconds to wait for the first heartbeat. Default 10.
    speed_floor : float, optional
        Slowest vehicle-time speed assumed for wall deadlines. Default 0.5.
    arm : bool, optional
        Arm the vehicle if it is disarmed (and disarm it at ``close``). Default True.
    on_phase : callable or None, optional
        Progress callback for test phases.
    vehicle : str or VehicleProfile, optional
        ``"auto"`` picks the profile from the vehicle's heartbeat at ``connect``
        (:func:`assistant.profiles.detect`); a name or a profile forces it. Default ``"auto"``.
    """

    def __init__(self, link: Link, backup_path: str | Path, *, log_path: str | Path | None = None,
                 rate_hz: float = 100.0, connect_timeout: float = 10.0, speed_floor: float = 0.5,
                 arm: bool = True, on_phase: Callable[[str], None] | None = None,
                 vehicle: str | VehicleProfile = "auto") -> None:
        self.link = link
        self._profile_choice = vehicle
        self.profile: VehicleProfile | None = vehicle if isinstance(vehicle, VehicleProfile) else None
        self.backup_path = Path(backup_path)
        self.log_path = Path(log_path) if log_path is not None else None
        self.rate_hz = rate_hz
        self.connect_timeout = connect_timeout
        self.speed_floor = speed_floor
        self.arm = arm
        self.on_phase = on_phase
        self.recorder: McapRecorder | None = None
        self.telemetry: Telemetry | None = None
        self.params: ParamClient | None = None
        self.gains: GainSets | None = None
        self.tester: StepTester | None = None
        self._armed_by_us = False
        self._axes: tuple[str, ...] = ()
        self._current: dict[str, float] = {}  # last values the vehicle confirmed
        self.close_problems: list[str] = []
        self.test_vehicle_s = 0.0  # vehicle time spent in step tests
        self.max_gap_s = 10.0 / rate_hz  # a test missing more than 10 samples in a row is run again...
        self.gap_retries = 1  # ...once

    # --- VehicleLike ---------------------------------------------------------------
    def connect(self) -> None:
        self.link.open()
        self.link.wait_vehicle(self.connect_timeout)
        if self.profile is None:
            hb = self.link.vehicle_heartbeat
            self.profile = (detect(hb.autopilot, hb.type) if self._profile_choice == "auto"
                            else by_name(str(self._profile_choice)))
        if self.log_path is not None:
            self.recorder = McapRecorder(self.log_path).__enter__()
        self.telemetry = Telemetry(self.link, self.recorder)
        self.params = ParamClient(self.link)
        # The test windows of the vehicle's own log go beside the session's files.
        stem = self.log_path.stem if self.log_path is not None else self.backup_path.stem
        self.tester = StepTester(self.link, self.telemetry, speed_floor=self.speed_floor, on_phase=self.on_phase,
                                 log_dir=self.backup_path.parent, log_prefix=f"{stem}-vehicle")
        set_idle_telemetry(self.link)
        self.telemetry.wait_first(5.0 / self.speed_floor)
        self.event(f"connected: {self.profile.description}")

    def event(self, text: str) -> None:
        if self.recorder is not None and self.telemetry is not None:
            self.recorder.event(self.telemetry.vehicle_time or 0.0, text)

    def backup(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        self._axes = tuple(axes)
        self.gains = GainSets(self._require(self.params), self._axes, self.backup_path, profile=self._require(self.profile))
        params = self.gains.snapshot()
        self._current = dict(params)
        self._log_params(params, previous=None)
        self.event(f"backup of {len(params)} parameters to {self.backup_path}")
        return {a: self.gains.get("original", a) for a in self._axes}

    def push(self, gains: Mapping[str, Mapping[str, float]], label: str = "tuned") -> None:
        """Store ``gains`` as the named set ``label`` (``tuned``, ``original``...) and push it, verified."""
        sets = self._require(self.gains)
        for axis, values in gains.items():
            sets.store(label, axis, values)
        stored = sets.apply(label, list(gains))
        self.event(f"pushed gain set {label!r} for {','.join(gains)}")
        self._adopt_stored(stored)

    def read_gains(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        axes = list(axes)
        profile = self._require(self.profile)
        params = self._require(self.params).get_many(profile.all_param_names(axes))
        return {a: profile.params_to_gains(a, params) for a in axes}

    def test(self, axes: Iterable[str], plan: TestPlan | None) -> dict[str, Any]:
        tester = self._require(self.tester)
        if self.arm:
            self._ensure_armed()
        axes = list(axes)
        gains = self.read_gains(axes)
        self.event(f"step test on {','.join(axes)}")
        try:
            for attempt in range(1 + self.gap_retries):
                # Asked again on a retry: the ACK a lossy link gave may have been a late one
                # of an earlier request, and the stream it was for never started.
                tester.prepare(self.rate_hz)  # the vehicle's log if it serves one, else telemetry
                t0 = self._require(self.telemetry).vehicle_time or 0.0
                records = tester.run(axes, plan or TestPlan(), gains)
                # the log download is not test time: the vehicle only hovers meanwhile
                self.test_vehicle_s += (self.telemetry.vehicle_time or t0) - t0 - tester.download_vehicle_s
                gap = max(r.max_gap for r in records.values())
                if gap <= self.max_gap_s:
                    break
                self.event(f"telemetry gap of {gap:.2f} s in the test (attempt {attempt + 1})")
        finally:
            if not self.link.lost:
                set_idle_telemetry(self.link)
        return records

    def restore(self) -> None:
        sets = self._require(self.gains)
        if self.tester is not None and not self.link.lost:
            problems = self.tester.make_safe(self._axes)
            for p in problems:
                self.event(f"make safe: {p}")
        stored = sets.restore()
        self._adopt_stored(stored)
        self.event("original gains restored")

    def check(self) -> None:
        self.link.check()

    # --- extras ------------------------------------------------------------------------
    def close(self) -> None:
        """Level, disarm if we armed, stop recording, close the link (best effort, problems reported)."""
        problems = []
        if not self.link.lost and self.tester is not None:
            problems += self.tester.make_safe(self._axes or ("roll", "pitch", "yaw"))
            if self._armed_by_us:
                try:
                    self.link.command_long(_ARM, [0.0], timeout=0.5)
                except (LinkError, LinkTimeoutError) as exc:
                    problems.append(f"disarm: {exc}")
        if self.telemetry is not None:
            self.telemetry.close()
        for p in problems:
            self.event(f"close: {p}")
        if self.recorder is not None:
            self.recorder.close()
        self.link.close()
        self.close_problems = problems

    def _ensure_armed(self) -> None:
        hb = self.link.wait("HEARTBEAT", timeout=3.0 / self.speed_floor)
        if hb.base_mode & self.link.mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            return
        self.link.command_long(_ARM, [1.0], timeout=0.5)
        self._armed_by_us = True
        self.event("armed")

    def _adopt_stored(self, stored: Mapping[str, float]) -> None:
        """Log the values the vehicle confirmed against the previous ones, then remember them."""
        self._log_params(stored, previous=self._current)
        self._current.update(stored)

    def _log_params(self, params: Mapping[str, float], previous: Mapping[str, float] | None) -> None:
        if self.recorder is None:
            return
        t = (self.telemetry.vehicle_time if self.telemetry else None) or 0.0
        for name, value in params.items():
            prev = None if previous is None else previous.get(name)
            self.recorder.write("/params", t, {"name": name, "value": float(value), "previous": prev, "accepted": True})

    @staticmethod
    def _require(obj: Any) -> Any:
        if obj is None:
            raise LinkError("vehicle not connected (call connect first)")
        return obj
