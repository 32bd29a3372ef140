"""One roll test flown on the real PX4 firmware (SIH, a process on UDP loopback; nothing mocked), its ULog
downloaded over LOG_REQUEST, its rate plant identified and checked against SIH's physics; and, offline, the
rate-plant fit's physical bound a0 >= 0 on a synthetic closed-loop record.

The firmware is found at $MAVTUNE_PX4 or <repo>/../shared/peers/px4; without it the flight tests skip.
Speed factor 5 (measured 4.6x on a loaded 2-core machine): ~35 s of vehicle time in ~8 s of wall
clock; every wait is in vehicle time with wall ceilings for a machine at a third of that speed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistant.vehicles.px4.flight import Px4EnvelopeError, Px4Plan, Px4Record
from assistant.vehicles.px4.ident import SIH, fit_rate
from testkit.px4 import fly, requires_px4


@requires_px4
def test_roll_test_flown_downloaded_identified(tmp_path):
    # 1.5 s phases (the plan's defaults are 1 s): the timing checks below bound the link's latency by half a
    # phase, and at speed 5 half of 1 s of vehicle time is 0.1 s of wall clock, less than a loaded host's 0.15 s
    plan = Px4Plan(settle=1.0, hold=1.5, back=1.5)
    run = fly(tmp_path, ("roll",), speed=5.0, plan=plan)
    test = run.tests["roll"]
    # the flight: landed and disarmed, the disturbance's CT values back (read from the vehicle)
    assert not run.armed_after and not run.problems
    assert run.ct_after == run.ct_original and all(v == pytest.approx(6.5) for v in run.ct_after.values())
    assert [p for p, _ in run.phases][:3] == ["arm", "take-off", "offboard"] and [p for p, _ in run.phases][-2:] == ["land", "disarmed"]
    # the flight's last test ends with the torque step: Hold recovers (no recovery phase of its own)
    assert test.t0 < test.t_step < test.t_back < test.t_dist < test.t_off == test.t_end  # type: ignore[operator]
    # a log is served while it is still written (armed, in Hold), bytes of a ULog
    assert run.armed_read["ulog_magic"] and run.armed_read["bytes"] == 64 * 1024
    assert run.download is not None
    # the download is whole: PX4 wrote the same file (its size settled after the disarm)
    disk = sorted((tmp_path / "px4" / "rootfs" / "log").glob("*/*.ulg"))[-1]
    assert run.download.path.read_bytes() == disk.read_bytes()

    rec = run.records["roll"]
    assert rec.t.size > 200 and rec.max_gap < 0.02  # 250 Hz rate loop, no dropouts
    # each event is in the log where the flight commanded it, or after it by the link's latency (PX4 stamps a
    # set-point or a parameter change on arrival): at speed 5 a loaded host's 0.15 s of wall clock is 0.76 s of
    # vehicle time (seen), so the bound is the phase itself: the event lands in the first half of its phase
    for logged, commanded, phase_end in ((rec.t_step, test.t_step, test.t_back), (rec.t_dist, test.t_dist, test.t_off),
                                         (rec.t_off, test.t_off, test.t_off + plan.recover)):
        assert -0.1 < logged - commanded < 0.5 * (phase_end - commanded), (logged, commanded, phase_end)  # type: ignore[operator]
    # the response: the roll angle reached the 10 deg step (SIH's EKF tilt is off by up to 1-2 deg)
    hold = (rec.t > rec.t_step + 0.8) & (rec.t < rec.t_back)
    assert abs(rec.y[hold].mean() - rec.amplitude) < math.radians(2.0)

    fit = run.fits["roll"]
    # Physics (the peer's README): b0 = 4 L T_MAX / (sqrt(2) I) = 113 rad/s^2 per unit torque set-point
    # (PX4's allocator gives each motor ±1/sqrt(2) per unit roll torque), a0 = KDW/I = 1 /s.
    assert SIH.b0("roll") == pytest.approx(113.14, rel=1e-3)
    # The FOPTD structure lumps the 0.05 s motor lag and the 40 Hz gyro filter into L, biasing b0 low
    # (expected_fit: the same structure fitted to the noise-free physics driven by this u gave 98 of 113).
    # Tolerance ±15 % against that: the fit's own 95 % interval on SIH's noise is ±8-10 %.
    expected = run.expected["roll"]
    assert 0.75 * SIH.b0("roll") < expected["b0"] < SIH.b0("roll")
    assert fit.b0 == pytest.approx(expected["b0"], rel=0.15), (fit.to_dict(), expected)
    # the delay: the motor lag (0.05 s) seen as a delay, plus the gyro filter and a sample: 0.02..0.08 s
    assert 0.02 < fit.L < 0.08
    assert fit.b0_ci[0] < fit.b0 < fit.b0_ci[1] and (fit.b0_ci[1] - fit.b0_ci[0]) / fit.b0 < 0.5
    # the torque step: CT x1.25 on the right pair makes the pairs' commands differ by 2 m_h 0.25/2.25 (m_h =
    # g/(4 T_MAX) = 0.49): 0.218 N m = +0.077 in torque set-point units (physics, SIH.torque_step). From the
    # plant equation it is about -mean(u) once recovered, so the b0 bias barely enters; ±10 %: the hover
    # thrust (0.48-0.50) and the mean of the noisy output over 1.5 s
    assert SIH.torque_step("roll", 0.25) == pytest.approx(0.0770, abs=1e-4)
    assert run.d_eq["roll"] == pytest.approx(SIH.torque_step("roll", 0.25), rel=0.10)


@requires_px4
def test_envelope_abort_restores_the_allocator_and_lands(tmp_path):
    # CT x2 on the right pair: the allocator commands those rotors a third less, a torque step ~4x the
    # default's (5 deg peak); the envelope of 8 deg is left during it, the 5 deg step stays inside (overshoot < 4 %)
    plan = Px4Plan(amplitude=math.radians(5.0), disturbance=1.0, envelope=math.radians(8.0), disturb=3.0)
    run = fly(tmp_path, ("roll",), speed=5.0, plan=plan)
    assert isinstance(run.error, Px4EnvelopeError), run.error
    assert "roll: torque step" in [p for p, _ in run.phases]  # left during the torque step, not the attitude step
    assert not run.problems, run.problems
    # make_safe put the allocator's coefficients back (read back from the vehicle), then PX4 landed and disarmed
    assert run.ct_after == run.ct_original and all(v == pytest.approx(6.5) for v in run.ct_after.values())
    assert not run.armed_after and [p for p, _ in run.phases][-2:] == ["land", "disarmed"]


@requires_px4
def test_download_takes_the_newest_log_not_the_highest_id(tmp_path):
    # PX4 numbers LOG_ENTRY in directory order (after three logs, ids 0, 1, 2 were the 1st, 3rd and 2nd):
    # the log downloaded after three arm-disarm cycles must start after the third arming, whatever its id
    import time

    from pyulog import ULog

    from assistant.link import Link
    from assistant.log_download import LogClient
    from assistant.params import ParamClient
    from assistant.vehicles.px4.flight import Px4Flight
    from assistant.vehicles.px4.peer import Px4Peer
    from assistant.vehicles.px4.ulog import download_latest

    with Px4Peer(5.0, run_dir=tmp_path / "px4") as peer, Link(peer.connect_url, lost_after=10.0) as link:
        link.wait_vehicle(15.0)
        flight = Px4Flight(link, speed_floor=0.5, params=ParamClient(link, timeout=1.0, retries=6))
        flight.request_streams(50.0)
        flight.wait_ready()
        armed_at = []
        for _ in range(3):
            armed_at.append(flight.arm())
            flight.sleep(1.5)
            link.command_long(400, [0.0], timeout=0.5)  # disarm on the ground
            flight.sleep(1.0)
            time.sleep(1.1)  # PX4 names a log by the host clock's second: one file each
        entries = LogClient(link).list_logs()
        got = download_latest(link, tmp_path / "latest.ulg")
    assert len(entries) == 3
    newest = max(entries, key=lambda e: e.time_utc)
    assert got.entry.id == newest.id
    first = ULog(str(tmp_path / "latest.ulg"), ["vehicle_attitude"]).get_dataset("vehicle_attitude").data["timestamp"]
    # the third cycle's log: it starts after the second cycle's disarm (sent 1.5 s after that arm). Not "within
    # 1 s before the third arm": armed_at is when the ACK was read, late on a loaded host (23.19 s for 24.21 seen)
    assert first[0] * 1e-6 > armed_at[1] + 1.5


@requires_px4
def test_an_axis_whose_data_check_fails_is_flown_again_in_the_air(tmp_path):
    """The pipeline's data check (here one that refuses roll's first record) flies that axis once more before
    landing: a second test of it, a second download, the record cut from the second test; one take-off."""
    from assistant.link import Link
    from assistant.vehicles.px4.peer import Px4Peer
    from assistant.vehicles.px4.profile import Px4Profile
    from assistant.vehicles.px4.vehicle import Px4Vehicle
    from testkit.px4 import set_datalink_failsafe

    seen: list[float] = []

    def refuse_the_first(rec) -> bool:
        seen.append(rec.t_step)
        return len(seen) > 1

    with Px4Peer(5.0, run_dir=tmp_path / "px4") as peer:
        set_datalink_failsafe(peer)
        vehicle = Px4Vehicle(Link(peer.connect_url, lost_after=10.0), tmp_path / "backup.json", profile=Px4Profile(),
                             speed_floor=0.5)
        vehicle.connect()
        try:
            vehicle.backup(("roll",))
            vehicle.quality = refuse_the_first
            records = vehicle.test(("roll",))
            assert vehicle.airborne  # still in Hold: the second test needed no take-off
        finally:
            vehicle.close()
        phases = [p for p, _ in vehicle.flight.phases]
    assert vehicle.retested == ["roll"] and len(seen) == 1, (vehicle.retested, seen)  # flown twice, checked once
    assert phases.count("take-off") == 1 and phases.count("roll: step") == 2, phases
    assert len(vehicle.downloads) == 2 and all(d["airborne"] for d in vehicle.downloads), vehicle.downloads
    # the record is the second test's: its step after the first's (first: settle 0.5 s after the offboard switch)
    t_first, t_second = [t for p, t in vehicle.flight.phases if p == "roll: step"]
    assert records["roll"].t_step >= t_second > t_first, (records["roll"].t_step, t_first, t_second)
    assert not vehicle.flight.telemetry.armed  # landed at close


def _rate_loop(seed: int, a0: float, b0: float = 100.0, L: float = 0.04, dt: float = 0.004) -> Px4Record:
    """A rate loop closed by a P controller (0.1 per rad/s, crossover 10 rad/s) on ``b0/(s + a0) e^{-Ls}``, exact
    discrete time (input held, the delay 10 samples), gyro noise 3 deg/s rms fed back; rate set-point 1 rad/s for
    1.5 s of 4 s (the step part of a PX4 record: no torque step)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(4.0 / dt))) * dt
    r = np.where((t >= 1.0) & (t < 2.5), 1.0, 0.0)
    pole = math.exp(-a0 * dt)
    gain = b0 * (1.0 - pole) / a0 if a0 > 0 else b0 * dt
    lag = int(round(L / dt))
    w, u, y = 0.0, np.zeros(t.size), np.zeros(t.size)
    for k in range(t.size):
        y[k] = w + math.radians(3.0) * rng.standard_normal()
        u[k] = 0.1 * (r[k] - y[k])
        w = pole * w + gain * (u[k - lag] if k >= lag else 0.0)
    return Px4Record(axis="roll", t=t, r=r, y=np.cumsum(y) * dt, u=u, rate=y, rate_target=r, t_step=1.0, t_back=2.5,
                     t_dist=None, t_off=float(t[-1]), t_end=float(t[-1]), amplitude=1.0, disturbance=0.0)


def test_rate_fit_holds_a0_at_its_physical_bound():
    # An integrator, b0/s e^{-0.04 s} (a0 = 0, no damping): with this noise (seed 0) the fit without the bound gives
    # a0 = -0.013 /s (95 % up to +0.005), which no multirotor's body rate has (a0 = damping/inertia >= 0). The
    # least-squares fit within a0 >= 0 lies on the bound: a0 = 0 exactly, b0 and L refitted with it. Tolerances:
    # b0 ±2 % and L ±3 ms (the fit's own 95 % intervals here are ±0.8 % and ±1.7 ms), each interval holding the truth
    fit = fit_rate(_rate_loop(0, a0=0.0))
    unbounded = fit.ident.extra["a0_at_bound"]
    assert unbounded["a0"] < 0.0 <= unbounded["a0_ci"][1], unbounded
    assert fit.a0 == 0.0 and fit.a0_ci[0] == 0.0 and fit.a0_ci[1] == pytest.approx(unbounded["a0_ci"][1])
    assert any(w.startswith("a0 held at its physical bound 0") for w in fit.ident.warnings), fit.ident.warnings
    assert fit.b0 == pytest.approx(100.0, rel=0.02) and fit.b0_ci[0] < 100.0 < fit.b0_ci[1], fit.to_dict()
    assert fit.L == pytest.approx(0.04, abs=0.003) and fit.L_ci[0] < 0.04 < fit.L_ci[1], fit.to_dict()


def test_rate_fit_of_a_damped_plant_is_not_bounded():
    # SIH's a0 = KDW/I = 1 /s: the fit is free (no bound, no warning of it) and finds it within its interval
    fit = fit_rate(_rate_loop(0, a0=1.0))
    assert "a0_at_bound" not in fit.ident.extra and not any("a0 held" in w for w in fit.ident.warnings)
    assert fit.a0_ci[0] < 1.0 < fit.a0_ci[1] and fit.b0 == pytest.approx(100.0, rel=0.02), fit.to_dict()
    assert fit.L == pytest.approx(0.04, abs=0.003), fit.to_dict()
