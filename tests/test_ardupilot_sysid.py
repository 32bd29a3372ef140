"""The SYSID-mode disturbance test on the real ArduCopter firmware (SITL), against the SIM_ENGINE_MUL torque step.

One flight at speed-up 10: with the firmware's default roll gains and with a tuned set (the values
``mavtune tune`` left on this SITL), the roll axis flies the attitude step with the SITL's
``SIM_ENGINE_MUL`` torque step (10 % of motor 1's thrust, 1.5 s), then ArduCopter's SYSID mode's
mixer chirp (``SID_AXIS`` 10, 0.05, 1-8 Hz). Both give IAE_d of a unit torque step held 1.5 s, in
rad·s per unit of rate-controller output, and they must agree within 20 %:

- the SYSID value is a model's: the 400 Hz simulation of the cascade on the plant gain ``b0`` fitted
  to the measured disturbance response (fit rms 0.05-0.13, ``b0`` within ~15 % of the step's), with the
  gyro filter ``INS_GYRO_FILTER`` modelled. That simulation has a threshold in ``b0`` above which the
  loop rings (high-frequency pessimism, docs/ardupilot.md): ~400 for the default gains (sweep fits
  269-305 beside two burners), far above for the tuned ones. With the filter left in the delay it was
  ~325, and two of eight loaded runs read 1.42-1.44;
- the torque step's size is steady (the plant-equation estimate over the step's thirds: 0.086-0.088).

Measured (bench/ardupilot_sysid.py, the default 4 s sweep, four flights beside two CPU burners;
docs/ardupilot.md): ratio 1.02-1.03 with the default gains, 0.95-0.97 with the tuned ones (fit rms
0.15-0.18); shorter sweeps (3.5 s, 3 s) read up to 4.4x high once in three flights. The torque step is
timed from its send: timed from the parameter's echo (up to 0.18 s later beside two burners) the tuned
gains' torque step lost 20 % of its IAE_d, and this test failed on it (ratio 1.21).
The firmware is found at $MAVTUNE_ARDUCOPTER or <repo>/../shared/peers/arducopter; without it the
test skips.
"""

from __future__ import annotations

import pytest

from assistant.vehicles.arducopter.sitl import ArduCopterSitl
from testkit.arducopter import TUNED_ROLL, requires_arducopter, set_gcs_failsafe, sysid_vs_engine
from testkit.zygote import run as cli_run

SPEEDUP = 10.0
TOLERANCE = 0.20  # relative, see the module doc


@requires_arducopter
@pytest.mark.timeout(240)
def test_sysid_iae_d_agrees_with_the_torque_step(tmp_path):
    with ArduCopterSitl(SPEEDUP) as sitl:
        set_gcs_failsafe(sitl.connect_url, SPEEDUP)
        results = sysid_vs_engine(sitl.connect_url, {"default": {}, "tuned": TUNED_ROLL}, tmp_path)
    for name, (engine, est) in results.items():
        assert engine > 0
        assert 0.8 <= est.magnitude_ratio <= 1.1, (name, est)  # the plant equation sees the injection's size
        # accepted by the estimate's own bound (0.35); seen 0.05-0.13 idle, up to 0.20 beside the whole suite
        # (50 Hz telemetry on a loaded host): the agreement below is the claim
        assert est.fit_rms < 0.35, (name, est)
        assert abs(est.IAE_d / engine - 1.0) <= TOLERANCE, (name, engine, est)
    # the tune's improvement is seen alike by both tests (default ~1.2 -> tuned ~0.09)
    assert results["tuned"][1].IAE_d < 0.2 * results["default"][1].IAE_d


def test_chirp_is_the_firmwares_sweep():
    """The chirp's instantaneous frequency runs from SID_F_START_HZ (two cycles) to SID_F_STOP_HZ at SID_T_REC,
    at SID_MAGNITUDE between the fades; a dwell (equal frequencies) is a sine of that frequency."""
    import numpy as np

    from assistant.vehicles.arducopter.flight import SysidPlan
    from assistant.vehicles.arducopter.sysid import chirp

    plan = SysidPlan(magnitude=0.05, f_start_hz=1.0, f_stop_hz=8.0, t_rec=8.0, t_fade_in=1.0, t_fade_out=1.0)
    t = np.arange(0.0, 9.0, 1e-4)
    d = chirp(t, plan)
    assert np.max(np.abs(d)) == pytest.approx(0.05, rel=1e-3)
    assert np.all(d[t > 8.0] == 0) and np.all(d[t <= 0] == 0)
    crossings = t[1:][np.diff(np.signbit(d)) != 0]
    early = np.diff(crossings[(crossings > 0.05) & (crossings < 1.9)])
    assert np.allclose(early, 0.5, atol=1e-3)  # half periods of 1 Hz in the first two cycles
    late = np.diff(crossings[(crossings > 7.0) & (crossings < 8.0)])
    assert 1.0 / (2 * late[-1]) == pytest.approx(8.0, rel=0.03)  # at the end of the sweep: 8 Hz
    dwell = SysidPlan(magnitude=0.02, f_start_hz=3.0, f_stop_hz=3.0, t_rec=4.0, t_fade_in=0.5, t_fade_out=0.5)
    mid = (t > 1.0) & (t < 3.0)
    assert np.allclose(chirp(t[mid], dwell), 0.02 * np.sin(2 * np.pi * 3.0 * t[mid]), atol=1e-9)


def test_sysid_plan_checks_its_arguments():
    from assistant.vehicles.arducopter.flight import SysidPlan

    with pytest.raises(ValueError, match="magnitude"):
        SysidPlan(magnitude=0.5)
    with pytest.raises(ValueError, match="t_rec"):
        SysidPlan(f_start_hz=0.2, t_rec=8.0)  # two cycles at 0.2 Hz are 10 s
    assert SysidPlan().params("pitch")["SID_AXIS"] == 11
    assert list(SysidPlan().params("roll"))[0] == "SID_AXIS"  # written first: it enables the others


@requires_arducopter
@pytest.mark.timeout(300)
def test_no_fly_tune_uses_the_sysid_test(tmp_path):
    """``--no-fly``, as on a real vehicle: the "pilot" (this test, on SERIAL0) holds the copter in a GUIDED
    hover; mavtune, on SERIAL1, flies only the tests, and its keep decision has the SYSID test's IAE_d
    before and after, with SIM_ENGINE_* never written."""
    import json
    from pathlib import Path

    from assistant.link import Link
    from assistant.vehicles.arducopter.flight import CopterFlight

    root = Path(__file__).resolve().parents[1]
    with ArduCopterSitl(SPEEDUP) as sitl:
        set_gcs_failsafe(sitl.connect_url, SPEEDUP)
        with Link(sitl.connect_url, lost_after=5.0) as pilot:
            pilot.wait_vehicle(10.0)
            flight = CopterFlight(pilot, speed_floor=1.0)
            flight.request_streams(10.0)
            flight.arm()
            flight.takeoff(10.0)
            proc = cli_run(["tune", "--connect", f"tcp:127.0.0.1:{sitl.port + 2}",
                                   "--axes", "roll", "--no-fly", "--yes", "--json", "--no-report", "--log-dir",
                                   str(tmp_path)], timeout=240, cwd=str(root))
            assert proc.returncode == 0, proc.stderr[-2000:]
            out = json.loads(proc.stdout)
            assert flight.telemetry.armed  # the pilot's vehicle is still flying: mavtune did not land it
            flight.land()
    assert out["state"] == "done", (out.get("abort_reason"), proc.stderr[-1500:])
    assert out["flight_s"] == 0  # mavtune flew nothing but the tests
    runs = out["disturbance_test"]["runs"]
    assert out["disturbance_test"]["method"] == "sysid" and len(runs) == 2, out["disturbance_test"]
    roll = out["axes"]["roll"]
    assert [roll["before"]["IAE_d"], roll["after"]["IAE_d"]] == [r["IAE_d"] for r in runs], (roll, runs)
    assert roll["decision"]["metric"] == "IAE_d" and roll["decision"]["before"] == runs[0]["IAE_d"], roll["decision"]
    assert out["parameters"]["SIM_ENGINE_MUL"]["state"] == "original"
    sid = {n: p["state"] for n, p in out["parameters"].items() if n.startswith("SID_")}
    assert len(sid) == 7 and set(sid.values()) == {"original"}, sid  # backed up, written, put back
    assert "SYSID mixer chirp" in proc.stderr and "torque step" not in proc.stderr
