"""PX4 in a tune session: the vehicle (flights, tests from the ULog, verified pushes, restore).

:class:`Px4Vehicle` is a ``VehicleLike``. Each ``test`` is one flight (:meth:`Px4Flight.fly`: arm in
Hold and take off before the first, OFFBOARD attitude steps and the allocator's torque steps,
then Hold), then the vehicle's own ULog is downloaded over LOG_REQUEST (PX4 serves the log it is
writing) and each axis's record cut from it at the rate controller's rate
(:mod:`assistant.vehicles.px4.ulog`); the vehicle waits in Hold meanwhile, or lands between tests
(``land_between``). PX4 logs from arming to disarm; the rate loop needs ``SDLOG_PROFILE`` bits 3
and 4 (set at boot).

Pushes and restores go through :class:`assistant.params.GainSets` (``MC_*`` values, each verified
by its echo); the torque step's ``CA_ROTORn_CT`` are backed up as the test's own parameters and
read back at the end.
"""

from __future__ import annotations

import math

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from assistant.link import Link, LinkError
from assistant.params import GainSets, ParamError
from assistant.recorder import McapRecorder, record_axis_test
from assistant.vehicles.base import LinkFailsafe
from assistant.vehicles.cascade_vehicle import CascadeVehicle
from assistant.vehicles.px4.flight import DISTURB_ROTORS, Px4Flight, Px4FlightError, Px4Plan
from assistant.vehicles.px4.parameters import CONTEXT
from assistant.vehicles.px4.ulog import Px4LogError, download_records

__all__ = ["Px4Vehicle", "TEST_PARAMS"]

_AXES = ("roll", "pitch", "yaw")
#: What a test sets besides the gains: the thrust coefficients of the torque step's rotors.
TEST_PARAMS = tuple(sorted({f"CA_ROTOR{i}_CT" for rotors in DISTURB_ROTORS.values() for i in rotors}))


class Px4Vehicle(CascadeVehicle):
    """``VehicleLike`` for a PX4 multicopter over one link (see module doc).

    Parameters
    ----------
    link : Link
        The link (opened by ``connect`` if not yet; ``udpout:`` sends a HEARTBEAT first).
    backup_path : str or Path
        Where the JSON backup of every parameter it may change goes, before any change.
    profile : Px4Profile
        The vehicle's profile (its ``mapped`` values are the designs the session pushes).
    plan : Px4Plan, optional
        The test of one axis. Default ``Px4Plan()``.
    altitude_m : float, optional
        Take-off altitude, m. Default 2.5 (PX4's ``MIS_TAKEOFF_ALT`` default: a short climb).
    rate_hz : float, optional
        MAVLink telemetry rate for the flight's supervision, Hz. Default 50.
    speed_floor : float, optional
        Slowest vehicle-time speed assumed for wall deadlines. Default 0.5.
    connect_timeout : float, optional
        Wall s to wait for the first heartbeat. Default 10.
    restore_budget_s : float, optional
        Wall s a restore may take. Default 40.
    log_path : str or Path or None, optional
        The session's MCAP log; ``None``: none. Default None.
    log_dir : str or Path or None, optional
        Where the downloaded ULogs go. Default: beside the backup.
    land_between : bool, optional
        Land after each test and take off for the next (the vehicle never hovers while mavtune
        computes); else it waits in Hold. Default False.
    on_phase : callable or None, optional
        Progress lines.
    pilot_on_sticks : bool, optional
        A pilot takes over after a lost link: fly even when ``NAV_DLL_ACT`` would not land or return
        the vehicle. Default False: ``connect`` refuses (:class:`~assistant.vehicles.base.FailsafeRefused`).
    """

    def __init__(self, link: Link, backup_path: str | Path, *, profile: Any, plan: Px4Plan | None = None,
                 altitude_m: float = 2.5, rate_hz: float = 50.0, speed_floor: float = 0.5,
                 connect_timeout: float = 10.0, restore_budget_s: float = 40.0, log_path: str | Path | None = None,
                 log_dir: str | Path | None = None, land_between: bool = False,
                 on_phase: Callable[[str], None] | None = None, pilot_on_sticks: bool = False) -> None:
        self.link = link
        self.backup_path = Path(backup_path)
        self.profile = profile
        self.mapped: dict[str, dict[str, float]] = profile.mapped
        self.plan = plan or Px4Plan()
        self.altitude_m = altitude_m
        self.rate_hz = rate_hz
        self.speed_floor = speed_floor
        self.connect_timeout = connect_timeout
        self.restore_budget_s = restore_budget_s
        self.log_path = Path(log_path) if log_path is not None else None
        self.log_dir = Path(log_dir) if log_dir is not None else self.backup_path.parent
        self.land_between = land_between
        self.on_phase = on_phase
        self.pilot_on_sticks = pilot_on_sticks
        self.failsafe: LinkFailsafe | None = None
        self.link_report: dict[str, Any] = {}
        self.flight: Px4Flight | None = None
        self.gains: GainSets | None = None
        self.recorder: McapRecorder | None = None
        self.context: dict[str, float] = {}
        self.test_vehicle_s = 0.0
        self.tests_s: list[float] = []
        self.airborne = False
        self.hover_measured = False
        self.downloads: list[dict[str, Any]] = []
        self.close_problems: list[str] = []
        self.quality: Any = None  # the pipeline's "fly it again" check: an axis whose rate fit fails is flown again
        self.prefit: Any = None  # the pipeline's fit of several records side by side, before that check
        self.retested: list[str] = []  # axes flown again for that
        self.on_tick: Callable[[], None] | None = None
        self.session_phase = "test"  # the session's phase (on_session_phase): after the re-test it lands first

    # --- VehicleLike ---------------------------------------------------------------------
    def on_session_phase(self, phase: str) -> None:
        """The session entered ``phase`` (its value: "test", "re-test", ...)."""
        self.session_phase = phase

    def connect(self) -> None:
        self.link.open()
        self.link.wait_vehicle(self.connect_timeout)
        self.flight = Px4Flight(self.link, speed_floor=self.speed_floor, on_phase=self.on_phase)
        self.flight.request_streams(self.rate_hz)
        self.flight.now()
        self.context = self.flight.params.get_many(list(CONTEXT))
        self.check_failsafe()
        if self.log_path is not None:
            self.recorder = McapRecorder(self.log_path).__enter__()
        self.event(f"connected: {self.profile.description}")

    def check_failsafe(self) -> LinkFailsafe:
        """Read ``NAV_DLL_ACT``; refuse (:class:`FailsafeRefused`) if it would not land or return the vehicle."""
        fs = self.failsafe = self._flight().datalink_failsafe()
        fs.check(pilot_on_sticks=self.pilot_on_sticks, say=self.on_phase or (lambda text: None), url=self.link.url,
                 advice="3 Land, 2 Return")
        return fs

    @property
    def telemetry(self) -> Any:
        return None if self.flight is None else self.flight.telemetry

    @property
    def current(self) -> dict[str, float]:
        """The last values the vehicle confirmed, per parameter (with the filters and loop rate read)."""
        return {**self.context, **({} if self.gains is None else self.gains.known)}

    def backup(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        """Back up every ``MC_*`` parameter of every axis and the torque step's ``CA_ROTORn_CT``."""
        axes = tuple(axes)
        self.gains = GainSets(self._flight().params, _AXES, self.backup_path, profile=self.profile, extra=TEST_PARAMS)
        params = self.gains.snapshot()
        self._log_params(params, None)
        self.event(f"backup of {len(params)} parameters to {self.backup_path}")
        return {a: self.gains.get("original", a) for a in axes}

    def test(self, axes: Iterable[str], plan: Any = None) -> dict[str, Any]:
        """Fly the tests of ``axes`` (taking off first if on the ground), hold, download the ULog, cut the records.

        In the air the vehicle waits in Hold while the log so far is downloaded (PX4 serves a log it
        is still writing) and mavtune computes; with ``land_between`` it lands after each test and
        takes off again for the next (the log of a landed flight is whole). After the session's
        re-test it lands before the download in any case (nothing is flown after it; with ``--sequential`` the
        next axis's test takes off again). An axis whose first-test data fail the pipeline's check
        (``quality``) is flown once more before the landing.
        """
        flight = self._flight()
        axes = list(axes)
        self.event(f"step tests on {','.join(axes)}")
        try:
            if not self.airborne:
                flight.request_streams(self.rate_hz)
                flight.wait_ready()
                flight.read_ct()
                flight.phase("arm")
                flight.arm()
                self.airborne = True
                flight.takeoff(self.altitude_m)
                self.event(f"airborne at {self.altitude_m:g} m")
            # the same vehicle and load on every flight: the hover thrust measured once, over the first lead
            flight.offboard(measure_hover=not self.hover_measured)
            self.hover_measured = True
            tests = {a: flight.step_test(a, self.plan, last=a == axes[-1]) for a in axes}
            flight.hold_mode()
            # after the re-test no design follows, only the keep-or-revert push, which PX4 takes on the
            # ground: the landing that comes anyway comes before the download (5 s of hover at 1x saved)
            if self.land_between or self.session_phase == "re-test":
                flight.land()
                self.airborne = False
                self.event("landed")
        except BaseException:
            self.close_problems += flight.make_safe()
            raise
        records = self._download(tests)
        spent = sum(t.t_end - t.t0 for t in tests.values())
        # data the rate fit cannot explain (the pipeline's check; e.g. a fit with a negative gain): that axis
        # is flown once more while still in the air, then the log is fetched again (no extra take-off)
        if self.prefit is not None and self.quality is not None and self.airborne:
            self.prefit(records)
        bad = [a for a in axes if self.quality is not None and self.airborne and not self.quality(records[a])]
        if bad:
            if self.on_phase is not None:
                self.on_phase(f"{','.join(bad)}: test data not consistent (rate-plant fit), flying it again")
            try:
                flight.offboard()
                for axis in bad:
                    tests[axis] = flight.step_test(axis, self.plan, last=axis == bad[-1])
                    spent += tests[axis].t_end - tests[axis].t0
                    self.retested.append(axis)
                flight.hold_mode()
            except BaseException:
                self.close_problems += flight.make_safe()
                raise
            records = self._download(tests)
        self.test_vehicle_s += spent
        self.tests_s.append(spent)
        for rec in records.values():
            rec.parts["gains"] = dict(self.current)
            if self.recorder is not None:
                record_axis_test(self.recorder, rec)
        return records

    def _download(self, tests: dict[str, Any]) -> dict[str, Any]:
        """Download the ULog so far (the whole log) and cut each test's record from it (retried while it lags)."""
        flight = self._flight()
        if self.on_phase is not None:
            self.on_phase("log download" + (" (in Hold)" if self.airborne else ""))
        path = self.log_dir / f"{self.backup_path.stem}-px4-{len(self.downloads) + 1}.ulg"
        # The whole log each time: fetching only the bytes past an earlier download of a log PX4 is still
        # writing got no LOG_DATA at all for 300 s (twice, at a load average of ~20), the whole log always came.
        # Retried on an idle machine with two short tries (LOG_REQUEST_END and a fresh listing between): in a
        # tune the request at an offset went unanswered in 2 runs of 2, though a scripted arm-hold-step
        # sequence was served; the whole log (13-17 MB) then came in 14-24 s.
        try:
            got, records = download_records(self.link, path, tests, settle=not self.airborne, sleep=flight.sleep)
        except (Px4LogError, TimeoutError) as exc:
            raise Px4FlightError(f"the flight's ULog could not be downloaded and read: {exc}") from exc
        self.downloads.append({"path": str(path), "bytes": got.entry.size, "wall_s": got.stats.wall_s,
                               "airborne": self.airborne})
        return records

    # --- extras -------------------------------------------------------------------------------
    def close(self) -> None:
        """Torque step off, land if still armed, the test's own parameters back; problems are collected."""
        flight = self.flight
        if flight is not None and not self.link.lost:
            try:
                self.close_problems += flight.make_safe()
                if flight.telemetry.armed:
                    flight.land()
                    self.airborne = False
                    self.event("landed")
                if self.gains is not None:
                    self._log_params(self.gains.restore_extra(), None)
            except (Px4FlightError, LinkError, TimeoutError, ParamError) as exc:
                self.close_problems.append(f"close: {exc}")
            flight.telemetry.close()
        for p in self.close_problems:
            self.event(f"close: {p}")
        if self.recorder is not None:
            self.recorder.close()
        self.link.close()

    @property
    def flight_s(self) -> float:
        """Vehicle seconds airborne (take-off command to disarm; up to now while still in the air)."""
        if self.flight is None:
            return 0.0
        up = self.flight._t_takeoff
        now = self.flight.telemetry.t
        return self.flight.flight_s + (now - up if up is not None and now is not None else 0.0)

    def safe_state(self, heartbeat: Any) -> tuple[bool, str]:
        """Disarmed, or armed in AUTO.RTL, AUTO.LAND or AUTO.PRECLAND (the data-link failsafe's): restorable."""
        main, sub = (int(heartbeat.custom_mode) >> 16) & 0xFF, (int(heartbeat.custom_mode) >> 24) & 0xFF
        name = {(4, 3): "Hold", (4, 5): "Return", (4, 6): "Land", (4, 9): "Precision land", (6, 0): "Offboard"}.get(
            (main, sub), f"mode {main}.{sub}")
        if not heartbeat.base_mode & 128:
            return True, f"disarmed ({name})"
        return (main, sub) in {(4, 5), (4, 6), (4, 9)}, f"armed in {name}"

    def airborne_phases(self) -> dict[str, float]:
        """Vehicle seconds airborne per flight phase, summed over the flights (take-off command to disarm).

        From the flight's phase stamps: each phase lasts until the next one starts, ``land`` until the
        disarm (:meth:`Px4Flight.land` stamps it); the axis is dropped from a test phase's name (``roll: step`` counts as ``step``).
        """
        if self.flight is None:
            return {}
        out: dict[str, float] = {}
        stamps = list(self.flight.phases)
        up = False
        for i, (name, t) in enumerate(stamps):
            up = (up or name == "take-off") and name != "disarmed"
            end = stamps[i + 1][1] if i + 1 < len(stamps) else self.flight.telemetry.t
            if not up or end is None or not (math.isfinite(t) and math.isfinite(end)) or end < t:
                continue
            key = name.split(": ", 1)[-1]
            out[key] = out.get(key, 0.0) + float(end - t)
        return {k: round(v, 3) for k, v in out.items()}

    def summary(self) -> dict[str, Any]:
        return {"flight_s": self.flight_s, "airborne_phases": self.airborne_phases(),
                "land_between": self.land_between, "tests_s": list(self.tests_s),
                "ulogs": list(self.downloads), "retested": list(self.retested), "close_problems": list(self.close_problems),
                "failsafe": {**self.failsafe.to_dict(), "pilot_on_sticks": self.pilot_on_sticks} if self.failsafe else None,
                "link": {"lost": False, **self.link_report, "recoveries": self.link.recoveries},
                "parameters": self.parameter_state()}

    def _flight(self) -> Px4Flight:
        if self.flight is None:
            raise LinkError("vehicle not connected (call connect first)")
        return self.flight

