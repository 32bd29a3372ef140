"""ArduCopter in a tune session: the vehicle (flight, tests, verified pushes, restore).

:class:`ArduCopterVehicle` is a ``VehicleLike``: it backs up every ``ATC_*`` parameter it may
change (and the ones it sets for the test: ``GCS_PID_MASK``, ``SID_*`` of the SYSID disturbance test,
``SIM_ENGINE_*`` on SITL) through
the one push/verify/restore implementation, :class:`assistant.params.GainSets`; arms in GUIDED
and takes off before the first test (unless ``fly=False``: the pilot flies, mavtune only
commands the tests), flies attitude steps and a disturbance test per axis (SYSID mode's mixer chirp,
or on SITL the ``SIM_ENGINE_MUL`` torque step), records the session in MCAP,
and lands at ``close``. The session's gains of an ArduCopter axis are its ``ATC_*`` values (the
profile's vocabulary), so a ``WritePlan``'s keys are parameter names.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from assistant.airtime import AirTime
from assistant.link import Link, LinkError
from assistant.params import GainSets, ParamError, ParamTimeoutError, RestoreError
from assistant.recorder import McapRecorder, record_axis_test
from assistant.vehicles.base import LinkFailsafe
from assistant.vehicles.cascade_vehicle import CascadeVehicle
from assistant.vehicles.arducopter.flight import (COPTER_MODES, SAFE_MODES, CopterFlight, CopterRecord, FlightError,
                                                  StepPlan, SysidPlan)
from assistant.vehicles.tune_options import OptionRefused

__all__ = ["TEST_PARAMS", "ArduCopterVehicle"]

# restored in this order: the failed-motor mask off before its thrust multiplier goes back; the SYSID
# mode's values while SID_AXIS (which enables them) is still set, SID_AXIS last
SIM_PARAMS = ("SIM_ENGINE_FAIL", "SIM_ENGINE_MUL")
SID_PARAMS = ("SID_MAGNITUDE", "SID_F_START_HZ", "SID_F_STOP_HZ", "SID_T_FADE_IN", "SID_T_REC", "SID_T_FADE_OUT",
              "SID_AXIS")
#: Set on the ground before mavtune flies, restored at ``close`` (documented ranges in brackets): LAND descends at
#: ``WPNAV_SPEED_DN`` (1.5 m/s) to ``LAND_ALT_LOW`` 1 m [1-100 m] and at ``LAND_SPEED`` (0.5 m/s) only for the last
#: metre (default from 10 m: the whole landing from 4 m at 0.5 m/s); the take-off slews its throttle to lift-off in
#: ``TKOFF_SLEW_TIME`` 0.5 s [0.25-5 s] (default 2 s) and climbs at up to ``WPNAV_SPEED_UP`` 4 m/s [0.1-10 m/s]
#: with ``WPNAV_ACCEL_Z`` 2.5 m/s² [0.5-5 m/s²] (defaults 2.5 m/s, 1 m/s²). Measured on the SITL at 4 m: take-off
#: 6.4 -> 5.0 s, landing to disarmed 10.5 -> 7.9 s. The touch-down speed (``LAND_SPEED``) is the vehicle's own.
FLIGHT_PARAMS = {"LAND_ALT_LOW": 100.0, "TKOFF_SLEW_TIME": 0.5, "WPNAV_SPEED_UP": 400.0, "WPNAV_ACCEL_Z": 250.0}
TEST_PARAMS = ("GCS_PID_MASK", *SIM_PARAMS, *SID_PARAMS, *FLIGHT_PARAMS)
SYSID_AXES = ("roll", "pitch", "yaw")  # the mixer chirp flown after their step
FROM_STEP_AXES = ("roll", "pitch")  # ... from the step's return (yaw: after it, from a level hover)
_AXES = ("roll", "pitch", "yaw")


class ArduCopterVehicle(CascadeVehicle):
    """``VehicleLike`` for ArduCopter over one link (see module doc).

    Parameters
    ----------
    link : Link
        The link (opened by ``connect`` if not yet).
    backup_path : str or Path
        Where the JSON backup of every parameter it may change goes, before any change.
    profile : ArduCopterProfile
        The vehicle's profile (its ``mapped`` values are the designs the session pushes).
    plan : StepPlan, optional
        The test of one axis: attitude step and torque step. Default ``StepPlan()``.
    fly : bool, optional
        Arm, take off before the first test and land at ``close``. Default True.
    altitude_m : float, optional
        Take-off altitude, m. Default 3 (from 10 m the landing alone was 23 s of the flight at the default
        ``LAND_ALT_LOW``; from 4 m, with :data:`FLIGHT_PARAMS`, it is about 8 s). The tests lose little
        height: from 3 m, roll and pitch's steps and chirps went down to 2.87 m at the lowest (default
        gains; the SYSID mode's stick throttle then climbed to 3.8 m).
    rate_hz : float, optional
        Telemetry rate (vehicle time), Hz. Default 50.
    speed_floor : float, optional
        Slowest vehicle-time speed assumed for wall deadlines. Default 0.5.
    sitl : bool or None, optional
        The vehicle is ArduPilot's SITL (the torque step needs ``SIM_ENGINE_*``). Default: when
        ``SIM_ENGINE_MUL`` exists.
    connect_timeout : float, optional
        Wall s to wait for the first heartbeat. Default 10.
    restore_budget_s : float, optional
        Wall s a restore may take (read back, write, read back again). Default 40.
    log_path : str or Path or None, optional
        The session's MCAP log (events, parameters, the tests' samples); ``None``: none. Default None.
    on_phase : callable or None, optional
        Progress lines.
    land_between : bool or None, optional
        True: land after each test, before its data check, and take off for the next (it never hovers
        while mavtune computes: at a speed-up of 10 each wall second of compute is 10 s of hover).
        False: hover while it computes. ``None`` (auto): after the first test, land when the compute
        that follows would cost more armed time than a landing and a take-off (:meth:`land_decision`:
        the design timed on the ground, the vehicle's speed measured over the test). Default False.
    disturbance_given : bool, optional
        The torque step was asked for by the user: on a vehicle that cannot fly it (not SITL),
        ``connect`` refuses instead of leaving it out. Default False.
    disturbance_test : {"sysid", "engine"}, optional
        The disturbance test: ``"sysid"`` the SYSID mode's mixer chirp (any ArduCopter; roll and pitch,
        after their step), ``"engine"`` the SITL's ``SIM_ENGINE_MUL`` torque step (``plan.disturbance``).
        Default ``"engine"``.
    sysid_magnitude : float, optional
        ``SID_MAGNITUDE`` of the chirp (mixer units); 0: no SYSID test. Default 0.05.
    pilot_on_sticks : bool, optional
        A pilot is on the sticks and takes over after a lost link: fly even when the vehicle's GCS
        failsafe (``FS_GCS_ENABLE``) would not land or return it. Default False: ``connect``
        refuses with :class:`~assistant.vehicles.base.FailsafeRefused` (``fly=False`` is a pilot
        flying: no check).
    """

    def __init__(self, link: Link, backup_path: str | Path, *, profile: Any, plan: StepPlan | None = None, fly: bool = True,
                 altitude_m: float = 3.0, rate_hz: float = 50.0, speed_floor: float = 0.5,
                 sitl: bool | None = None, connect_timeout: float = 10.0, restore_budget_s: float = 40.0,
                 log_path: str | Path | None = None, on_phase: Callable[[str], None] | None = None,
                 disturbance_given: bool = False, land_between: bool | None = False, pilot_on_sticks: bool = False,
                 disturbance_test: str = "engine", sysid_magnitude: float = 0.05) -> None:
        if disturbance_test not in ("sysid", "engine"):
            raise ValueError(f"disturbance_test must be 'sysid' or 'engine', got {disturbance_test!r}")
        self.link = link
        self.backup_path = Path(backup_path)
        self.plan = plan or StepPlan()
        self.fly = fly
        self.altitude_m = altitude_m
        self.rate_hz = rate_hz
        self.speed_floor = speed_floor
        self.sitl = sitl
        self.connect_timeout = connect_timeout
        self.restore_budget_s = restore_budget_s
        self.log_path = Path(log_path) if log_path is not None else None
        self.on_phase = on_phase
        self.disturbance_given = disturbance_given
        self.land_between = land_between
        # auto land_between: the pipeline's design timed on the ground (wall s per axis), and the decisions
        self.compute_probe: Callable[[], float | None] | None = None
        self.design_wall_s: float | None = None
        self.land_speed_ms = 0.5  # LAND's descent below LAND_ALT_LOW (LAND_SPEED, read at backup)
        self.land_speed_high_ms = 0.5  # ... above it (WPNAV_SPEED_DN, read at backup)
        self.land_alt_low_m = 10.0  # LAND_ALT_LOW as flown
        self.land_decisions: list[dict[str, Any]] = []
        self._takeoff_s: float | None = None
        self._landing_s: float | None = None
        self._speed_mark: tuple[float, float] | None = None  # (vehicle s, wall s) after the take-off
        self._auto_land = False  # auto land_between: this test's decision
        # the session tests all axes as one group (its config's ``concurrent``): after the re-test only a
        # re-fly of bad data is flown, so landing before its data check costs no extra landing
        self.one_group = True
        self.pilot_on_sticks = pilot_on_sticks
        self.disturbance_test = disturbance_test
        self.sysid_magnitude = float(sysid_magnitude)
        self.sysid_plan: SysidPlan | None = (SysidPlan(magnitude=self.sysid_magnitude)
                                             if disturbance_test == "sysid" and self.sysid_magnitude > 0 else None)
        self.sysid_results: list[dict[str, Any]] = []  # per SYSID run: axis, gains label, the estimate (the pipeline's)
        self.gyro_filter_hz = 0.0  # INS_GYRO_FILTER, read at backup for the SYSID estimate (0: folded into L)
        self.failsafe: LinkFailsafe | None = None  # read at connect when mavtune flies
        self.link_report: dict[str, Any] = {}
        self.flight: CopterFlight | None = None
        self.gains: GainSets | None = None
        self.recorder: McapRecorder | None = None
        self.profile = profile
        self.mapped: dict[str, dict[str, float]] = profile.mapped  # axis -> ATC values of the design the session pushes
        self.original: dict[str, float] = {}
        self.test_vehicle_s = 0.0
        self.tests_s: list[float] = []
        self.flying = False
        self.close_problems: list[str] = []
        self.design_fields: dict[str, dict[str, float]] = {}  # axis -> the design the mapped values came from
        # quality(record) -> bool: whether a test's data are usable (the pipeline's rate fit); retried once
        self.quality: Callable[[CopterRecord], bool] | None = None
        self.quality_retries = 1
        self.retested: list[str] = []  # axes whose test was flown again
        self.on_tick: Callable[[], None] | None = None  # the session's abort check (set by the session)
        # speculate(record): the pipeline's early design, started on each first-test step (set by the pipeline)
        self.speculate: Callable[[CopterRecord], None] | None = None
        self.designs_ready: Callable[[], int] | None = None  # how many early designs are done (the pipeline's)
        self.early_designs: dict[str, Any] = {"used": [], "not_used": {}}  # the pipeline's, per axis (JSON)
        self.airtime = AirTime()  # phase marks and armed spans: where the airborne seconds go
        self.tests_by_phase: dict[str, float] = {}  # session phase -> vehicle s in its tests
        self._phase = "test"

    def on_session_phase(self, phase: str) -> None:
        """The session entered ``phase`` (its name): marked on the vehicle's clock."""
        self._phase = phase
        self._mark(phase)

    def _mark(self, phase: str) -> None:
        self.airtime.mark(phase, None if self.flight is None else self.flight.telemetry.vehicle_time, time.monotonic(),
                          time.thread_time())

    # --- VehicleLike ---------------------------------------------------------------------
    def connect(self) -> None:
        self.link.open()
        self.link.wait_vehicle(self.connect_timeout)
        self.flight = CopterFlight(self.link, speed_floor=self.speed_floor, on_phase=self.on_phase)
        self.flight.on_step = self._on_step
        self.flight.request_streams(self.rate_hz)
        self.flight.now()
        if self.sitl is None:
            try:
                self.flight.params.get("SIM_ENGINE_MUL")
                self.sitl = True
            except TimeoutError:
                self.sitl = False
        if self.disturbance_test == "engine" and not self.sitl and self.plan.disturbance:
            # the torque step needs SITL's SIM_ENGINE_*: a real vehicle has none to fly
            if self.disturbance_given:
                raise OptionRefused("--disturbance-test engine: this ArduCopter is not SITL (no SIM_ENGINE_MUL): its "
                                    "torque step cannot be flown; give --disturbance-test sysid (the SYSID mode's "
                                    "mixer chirp) or --disturbance 0")
            self.plan = StepPlan(**{**self.plan.__dict__, "disturbance": 0.0})
            if self.on_phase is not None:
                self.on_phase("not SITL: no torque step (the keep decision has the attitude step only)")
        if self.fly:
            self.check_failsafe()
        if self.log_path is not None:
            self.recorder = McapRecorder(self.log_path).__enter__()
        self.event(f"connected: {self.profile.description}; disturbance test: "
                   + ("SYSID mixer chirp" if self.sysid_plan is not None
                      else "SIM_ENGINE_MUL torque step" if self.plan.disturbance else "none"))

    def check_failsafe(self) -> LinkFailsafe:
        """Read the GCS failsafe; refuse (:class:`FailsafeRefused`) if it would not land or return the vehicle.

        ``pilot_on_sticks`` flies anyway, and says so.
        """
        fs = self.failsafe = self._flight().gcs_failsafe()
        fs.check(pilot_on_sticks=self.pilot_on_sticks, say=self.on_phase or (lambda text: None), url=self.link.url,
                 advice="5 land, 1 RTL")
        return fs

    def safe_state(self, heartbeat: Any) -> tuple[bool, str]:
        """Disarmed, or armed in RTL, LAND or SMART_RTL (the GCS failsafe's modes): parameters may be restored."""
        mode = next((k for k, v in COPTER_MODES.items() if v == int(heartbeat.custom_mode)),
                    f"mode {int(heartbeat.custom_mode)}")
        if not heartbeat.base_mode & 128:
            return True, f"disarmed ({mode})"
        return mode in SAFE_MODES, f"armed in {mode}"

    @property
    def telemetry(self) -> Any:
        return None if self.flight is None else self.flight.telemetry

    @property
    def current(self) -> dict[str, float]:
        """The last values the vehicle confirmed, per parameter."""
        return {} if self.gains is None else self.gains.known

    @property
    def pushed(self) -> set[str]:
        """Every parameter this session has written (gains and test parameters)."""
        return set() if self.flight is None else set(self.flight.params.touched)

    def backup(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        """Back up every ``ATC_*`` parameter of every axis and the test's own; returns the tuned axes' gains."""
        axes = tuple(axes)
        flight_params = self._flight_params() if self.fly else {}
        extra = [n for n in TEST_PARAMS if n == "GCS_PID_MASK" or (self.sitl and n in SIM_PARAMS)
                 or ((self.sitl or self.sysid_plan is not None) and n in SID_PARAMS) or n in flight_params]
        self.gains = GainSets(self._flight().params, _AXES, self.backup_path, profile=self.profile, extra=extra)
        params = self.gains.snapshot()
        self.original = dict(params)
        self._log_params(params, None)
        self.event(f"backup of {len(params)} parameters to {self.backup_path}")
        if self.sysid_plan is not None:
            self.gyro_filter_hz = self._read_gyro_filter()
        if self.land_between is None and self.fly:
            self._probe_compute()
        if int(params.get("GCS_PID_MASK", 0)) & 7 != 7:  # PID_TUNING of roll, pitch and yaw
            self._log_params(self.gains.set_extra({"GCS_PID_MASK": float(int(params["GCS_PID_MASK"]) | 7)}), params)
        change = {n: v for n, v in flight_params.items() if abs(params[n] - v) > 1e-6 * max(1.0, abs(v))}
        if change:  # the faster take-off and landing (FLIGHT_PARAMS), on the ground, restored at close
            self._log_params(self.gains.set_extra(change), params)
            self.event("take-off and landing: " + ", ".join(f"{n} {params[n]:g} -> {v:g}" for n, v in change.items()))
        return {a: self.gains.get("original", a) for a in axes}

    def _read_gyro_filter(self) -> float:
        """``INS_GYRO_FILTER`` (Hz), which the SYSID estimate models; 0 with an event when it cannot be read."""
        try:
            return float(self._flight().params.get_many(["INS_GYRO_FILTER"])["INS_GYRO_FILTER"])
        except (ParamError, ParamTimeoutError) as exc:
            self.event(f"INS_GYRO_FILTER not read ({exc}): the SYSID estimate folds the gyro filter into the delay")
            return 0.0

    def test(self, axes: Iterable[str], plan: Any = None) -> dict[str, Any]:
        flight = self._flight()
        phase = self._phase
        self._auto_land = False
        self._take_off(phase)
        axes = list(axes)
        gains = {a: dict(self.current) for a in axes}
        records: dict[str, Any] = {}
        spent = 0.0

        def fly(axis: str) -> Any:  # one axis's test; its vehicle time counts, the numerics between do not
            nonlocal spent
            self._take_off(phase)  # --land-between: landed for the data check
            self.event(f"step test on {axis}")
            t0 = flight.now()
            if self.sysid_plan is not None and axis in FROM_STEP_AXES:
                self.event(f"SYSID mixer chirp on {axis}, from the step's return")
                rec = flight.step_test(axis, self.plan, self.sysid_plan)
            else:
                rec = flight.step_test(axis, self.plan)
                if self.sysid_plan is not None and axis in SYSID_AXES:
                    self.event(f"SYSID mixer chirp on {axis}")
                    rec.sysid = flight.sysid_test(axis, self.sysid_plan, self.plan.envelope)
            spent += flight.now() - t0
            return rec

        for axis in axes:
            records[axis] = fly(axis)
        if self.land_between is None and self.fly and self.flying:
            self.land_decision(phase, len(axes))  # auto: decided from measured figures
        self._land_between()  # before the data check: it is compute too (the last chirp's tail: in LAND)
        flight.finish_sysid(self.plan.envelope)  # hovering: the last chirp's tail, level in GUIDED
        # data a rate fit cannot explain: that axis flown again once, after the others (the fit does
        # not keep the vehicle hovering between two tests)
        check = f"{'re-test' if phase == 're-test' else 'test'}: data check"
        if self.quality is not None:
            self._mark(check)
            if self.on_phase is not None:
                self.on_phase("data check (rate-plant fit)")
        for axis in axes:
            for _ in range(self.quality_retries):
                if self.quality is None or self.quality(records[axis]):
                    break
                self.retested.append(axis)
                if self.on_phase is not None:
                    self.on_phase(f"{axis}: test data not consistent (rate-plant fit), flying it again")
                self._mark(phase)
                records[axis] = fly(axis)
                self._land_between()
                flight.finish_sysid(self.plan.envelope)
                self._mark(check)
        for axis, rec in records.items():
            rec.parts["gains"] = gains[axis]
            if self.recorder is not None:
                record_axis_test(self.recorder, rec)
        self.test_vehicle_s += spent
        self.tests_s.append(spent)
        self.tests_by_phase[phase] = self.tests_by_phase.get(phase, 0.0) + spent
        return records

    def _on_step(self, rec: CopterRecord) -> None:
        """A step is recorded: in the first test, the pipeline's early design of its axis starts (a thread)."""
        if self._phase == "test" and self.speculate is not None:
            self.speculate(rec)

    def _take_off(self, phase: str) -> None:
        """Arm and take off if mavtune flies and is not in the air; marked ``take-off``, then ``phase`` again."""
        if not self.fly or self.flying:
            return
        flight = self._flight()
        self._mark("take-off")
        flight.arm()
        self.airtime.armed(flight.now())
        flight.takeoff(self.altitude_m)
        self.flying = True
        self._takeoff_s = flight.now() - self.airtime.spans[-1][0]  # type: ignore[operator]
        self._speed_mark = (flight.now(), time.monotonic())
        self.event(f"airborne at {self.altitude_m:g} m")
        self._mark(phase)

    def _land_between(self) -> None:
        """``land_between``: land now (mavtune computes on the ground); marked ``land``, then ``landed``."""
        auto = self.land_between is None and self._auto_land
        if not ((self.land_between or auto) and self.fly and self.flying):
            return
        flight = self._flight()
        flight.make_safe()
        self._mark("land")
        t0 = flight.now()
        flight.land()
        self._landing_s = flight.now() - t0
        self.airtime.disarmed(flight.now())
        self._mark("landed")
        self.flying = False
        self._say("landed (land between: auto)" if auto else "landed (--land-between)")

    def _flight_params(self) -> dict[str, float]:
        """The :data:`FLIGHT_PARAMS` this firmware has (an older one may lack one: its own value is flown)."""
        client = self._flight().params
        try:
            client.get_many(list(FLIGHT_PARAMS))
            return dict(FLIGHT_PARAMS)
        except TimeoutError:
            pass
        have = {}
        for name, value in FLIGHT_PARAMS.items():
            try:
                client.get(name)
                have[name] = value
            except TimeoutError:
                self._say(f"{name} not on this firmware: the take-off and landing fly without it")
        return have

    def _probe_compute(self) -> None:
        """Auto ``land_between``, on the ground: time the pipeline's design once, read ``LAND_SPEED``."""
        if self.compute_probe is not None:
            self.design_wall_s = self.compute_probe()
        try:
            got = self._flight().params.get_many(["LAND_SPEED", "LAND_ALT_LOW", "WPNAV_SPEED_DN"])
            self.land_speed_ms = float(got["LAND_SPEED"]) / 100.0
            self.land_speed_high_ms = float(got["WPNAV_SPEED_DN"]) / 100.0
            self.land_alt_low_m = float(FLIGHT_PARAMS["LAND_ALT_LOW"] if self.fly else got["LAND_ALT_LOW"]) / 100.0
        except TimeoutError:
            self._say("LAND_SPEED, LAND_ALT_LOW or WPNAV_SPEED_DN not read: assuming LAND descends at 0.5 m/s")

    def land_decision(self, phase: str, n_axes: int) -> bool:
        """Auto ``land_between`` after the flights of ``phase`` (``n_axes`` tested): land or hover for the compute.

        After a re-test (no design follows) it lands when ``one_group`` (nothing else is flown after it,
        but a re-fly of bad data: the landing at the end comes anyway, now instead of after the data check
        and the decision). After the first test it lands when
        ``speed x n x design_wall_s`` (the armed s the design would cost; ``n`` the axes whose early design,
        started in the air, is not done yet; ``speed`` the vehicle s per
        wall s measured since the take-off, ``design_wall_s`` timed on the ground; the fit and gate, about
        a fifth more, are not counted: the decision errs on hovering) exceeds the armed s a landing and a
        take-off cost (the take-off measured in this session; the landing measured, or the altitude at
        ``WPNAV_SPEED_DN`` down to ``LAND_ALT_LOW``, the rest at ``LAND_SPEED``, plus 3.5 s to touch down and
        disarm, measured on the SITL). The figures go to the
        JSON (``land_decisions``) and to the progress lines.
        """
        flight = self._flight()
        now_v, now_w = flight.now(), time.monotonic()
        speed = None
        if self._speed_mark is not None and now_w - self._speed_mark[1] > 0:
            speed = (now_v - self._speed_mark[0]) / (now_w - self._speed_mark[1])
        low = min(self.altitude_m, self.land_alt_low_m)
        landing_s = self._landing_s if self._landing_s is not None else \
            (self.altitude_m - low) / self.land_speed_high_ms + low / self.land_speed_ms + 3.5
        cost_s = landing_s + (self._takeoff_s or 0.0)
        ready = 0 if self.designs_ready is None else min(n_axes, self.designs_ready())  # early designs done
        compute_s = None if (speed is None or self.design_wall_s is None or phase != "test") else \
            speed * (n_axes - ready) * self.design_wall_s
        last = phase == "re-test" and self.one_group
        land = last or (compute_s is not None and compute_s > cost_s)
        entry: dict[str, Any] = {"phase": phase, "speed": speed, "design_wall_s": self.design_wall_s, "early_designs_done": ready,
                                 "compute_armed_s": compute_s, "land_takeoff_s": cost_s, "land": land}
        self.land_decisions.append(entry)
        self._auto_land = land
        if last:
            self._say("land between: land (the last test: the landing comes anyway)")
        elif compute_s is None:
            why = "no design follows" if phase != "test" else "no design timing or speed"
            self._say(f"land between: hover ({why})")
        else:
            self._say(f"land between: {'land' if land else 'hover'} (the design ~{compute_s:.1f} s armed at "
                      f"x{speed:.1f} vs {cost_s:.1f} s to land and take off)")
        return land

    # --- extras -------------------------------------------------------------------------------
    def restore_test_params(self) -> None:
        """Put back what the test itself changed (GCS_PID_MASK, SIM_ENGINE_*, SID_*), not the tuned gains."""
        if self.gains is not None:
            # the torque step writes SIM_ENGINE_* through the flight's client: those count as changed too
            self.gains.extra_changed |= {n for n in self.gains.extra_original if n in self._flight().params.touched}
            self._log_params(self.gains.restore_extra(), None)
            self._flight().forget_sysid()

    def close(self) -> None:
        """Land (if we flew) and put back the test's own parameters; problems are collected, not raised."""
        flight = self.flight
        if flight is not None and self.link.lost and not self.link_report.get("lost") and self.pushed:
            # lost before any gain was pushed: the test's own parameters still wait for the link (its budget)
            try:
                _, heartbeat = self._await_link()
                self.link_report.update(back=True, vehicle=self.safe_state(heartbeat)[1])
            except RestoreError as exc:
                self.close_problems.append(f"close: {exc}")
        if flight is not None and not self.link.lost:
            try:
                flight.make_safe()
                if self.flying and flight.telemetry.armed:
                    self._mark("land")
                    flight.land()
                    self.airtime.disarmed(flight.now())
                    self._mark("landed")
                    self._say("landed")
                self.flying = False
            except (FlightError, LinkError, TimeoutError, ParamError) as exc:
                self.close_problems.append(f"close: {exc}")
            try:  # whatever the landing did: the test's own parameters back
                self.restore_test_params()
            except (LinkError, TimeoutError, ParamError) as exc:
                self.close_problems.append(f"close: test parameters not restored: {exc}")
            flight.telemetry.close()
        for p in self.close_problems:
            self.event(f"close: {p}")
        if self.recorder is not None:
            self.recorder.close()
        self.link.close()

    @property
    def flight_s(self) -> float:
        return 0.0 if self.flight is None else self.flight.flight_s

    def summary(self) -> dict[str, Any]:
        """The vehicle's own figures for the session's JSON."""
        now = None if self.flight is None else self.flight.telemetry.vehicle_time
        return {"flight_s": self.flight_s, "tests_s": list(self.tests_s), "close_problems": list(self.close_problems),
                "airborne": self.airtime.summary(now), "tests_by_phase": dict(self.tests_by_phase),
                "retested": list(self.retested), "early_designs": {"used": list(self.early_designs["used"]),
                                                                   "not_used": dict(self.early_designs["not_used"])},
                "land_between": {"mode": "auto" if self.land_between is None else bool(self.land_between),
                                 "decisions": list(self.land_decisions)},
                "disturbance_test": {"method": "sysid" if self.sysid_plan is not None
                                     else "engine" if self.plan.disturbance else "none",
                                     "sysid_plan": self.sysid_plan.__dict__ if self.sysid_plan is not None else None,
                                     "runs": list(self.sysid_results)},
                "failsafe": {**self.failsafe.to_dict(), "pilot_on_sticks": self.pilot_on_sticks} if self.failsafe else None,
                "link": {"lost": False, **self.link_report, "recoveries": self.link.recoveries},
                "parameters": self.parameter_state()}

    def _flight(self) -> CopterFlight:
        if self.flight is None:
            raise LinkError("vehicle not connected (call connect first)")
        return self.flight

