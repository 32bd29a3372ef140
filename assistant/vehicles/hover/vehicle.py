"""The vehicle as the tune session sees it, over MAVLink (link, parameters, telemetry, step tests, log)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, TypeVar

from assistant.link import Link, LinkError, LinkTimeoutError
from assistant.params import GainSets, ParamClient, RestoreError, RestoreReport, WritePlan
from assistant.vehicles import VehicleProfile, by_name, detect
from assistant.recorder import McapRecorder
from assistant.vehicles.hover.steptest import StepTester, TestPlan, VehicleNotReadyError, set_idle_telemetry
from assistant.telemetry import Telemetry

__all__ = ["MavlinkVehicle"]

_ARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM
_T = TypeVar("_T")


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
        (:func:`assistant.vehicles.detect`); a name or a profile forces it. Default ``"auto"``.
    restore_budget_s : float, optional
        Wall seconds a restore may take (its own budget, apart from the session's):
        reads back, writes in a safe order, reads back again until true. Default 40.
    """

    def __init__(self, link: Link, backup_path: str | Path, *, log_path: str | Path | None = None,
                 rate_hz: float = 100.0, connect_timeout: float = 10.0, speed_floor: float = 0.5,
                 arm: bool = True, on_phase: Callable[[str], None] | None = None,
                 vehicle: str | VehicleProfile = "auto", restore_budget_s: float = 40.0) -> None:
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
        self.restore_budget_s = restore_budget_s
        self.on_tick: Callable[[], None] | None = None  # the session's abort check, called from every wait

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
                                 log_dir=self.backup_path.parent, log_prefix=f"{stem}-vehicle", on_tick=self._tick)
        set_idle_telemetry(self.link)
        self.telemetry.wait_first(5.0 / self.speed_floor)
        self.event(f"connected: {self.profile.description}")

    def _tick(self) -> None:
        if self.on_tick is not None:
            self.on_tick()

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

    def push(self, plan: WritePlan, label: str = "tuned") -> None:
        """Store ``plan.goal`` as the named set ``label`` and write ``plan`` in its (checked) order, verified."""
        sets = self._require(self.gains)
        for axis, values in plan.goal.items():
            sets.store(label, axis, values)
        stored = sets.push(plan)
        self.event(f"pushed gain set {label!r} for {','.join(plan.goal)} in {len(plan.steps)} checked writes")
        self._adopt_stored(stored)

    def known_gains(self, axis: str) -> dict[str, float] | None:
        """The gains of ``axis`` the vehicle last confirmed (no traffic); ``None`` when not known."""
        return None if self.gains is None else self.gains.known_gains(axis)

    @property
    def restore_command(self) -> str:
        """The command that finishes a restore from this session's backup."""
        return f"mavtune params restore --file {self.backup_path} --connect {self.link.url}"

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
                telemetry = self._require(self.telemetry)
                t0 = telemetry.vehicle_time or 0.0
                records = tester.run(axes, plan or TestPlan(), gains)
                # the log download is not test time: the vehicle only hovers meanwhile
                self.test_vehicle_s += (telemetry.vehicle_time or t0) - t0 - tester.download_vehicle_s
                gap = max(r.max_gap for r in records.values())
                if gap <= self.max_gap_s:
                    break
                self.event(f"telemetry gap of {gap:.2f} s in the test (attempt {attempt + 1})")
        finally:
            if not self.link.lost:
                set_idle_telemetry(self.link)
        return records

    def restore(self, safe: Any = None) -> RestoreReport:
        """Level, no disturbance, then the original gains back in a safe order, read back (its own budget)."""
        sets = self._require(self.gains)
        if self.tester is not None and not self.link.lost:
            problems = self.tester.make_safe(self._axes)
            for p in problems:
                self.event(f"make safe: {p}")
        try:
            report = sets.restore(safe, deadline_s=self.restore_budget_s)
        except RestoreError as exc:
            if exc.report is not None:
                self._adopt_stored({n: v for n, v in exc.report.actual.items() if v is not None})
            self.event(f"restore incomplete: {exc}")
            raise
        self._adopt_stored({n: v for n, v in report.actual.items() if v is not None})
        self.event("original gains restored (read back)")
        return report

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
        """Armed as expected before a test: arm if allowed (and confirm it in the heartbeat), else refuse."""
        armed_flag = self.link.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        hb = self.link.wait("HEARTBEAT", timeout=3.0 / self.speed_floor)
        if hb.base_mode & armed_flag:
            return
        if not self.arm:
            raise VehicleNotReadyError("the vehicle is disarmed and arming was not allowed: arm it before the tune")
        self.link.command_long(_ARM, [1.0], timeout=0.5)
        self._armed_by_us = True
        try:
            self.link.wait("HEARTBEAT", lambda m: bool(m.base_mode & armed_flag), timeout=3.0 / self.speed_floor)
        except LinkTimeoutError:
            raise VehicleNotReadyError("the vehicle accepted the arm command but its heartbeats say disarmed") from None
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
    def _require(obj: _T | None) -> _T:
        if obj is None:
            raise LinkError("vehicle not connected (call connect first)")
        return obj
