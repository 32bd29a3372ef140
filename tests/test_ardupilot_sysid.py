"""The SYSID-mode disturbance test on the real ArduCopter firmware (SITL), against the SIM_ENGINE_MUL torque step.

One flight at speed-up 10: with the firmware's default roll gains and with a tuned set (the values
``mavtune tune`` left on this SITL), the roll axis flies the attitude step with the SITL's
``SIM_ENGINE_MUL`` torque step (10 % of motor 1's thrust, 1.5 s), then ArduCopter's SYSID mode's
mixer chirp (``SID_AXIS`` 10, 0.05, 1-8 Hz). Both give IAE_d of a unit torque step held 1.5 s, in
rad·s per unit of rate-controller output, and they must agree within 30 %:

- the torque step's size in output units is itself an estimate (the plant equation averaged over
  the last 60 % of the step, while GUIDED's altitude hold is still making up the lost thrust, so the
  torque grows under it);
- the SYSID value rests on the plant gain ``b0`` fitted to the measured disturbance response
  within ~5 % (fit rms 0.05-0.12), and IAE_d moves ~1.5 % per % of ``b0`` on the default gains.

Measured (2 flights, 4 gain sets each; docs/ardupilot.md): 0.99-1.03 with the default, soft and
medium sets, 0.86-0.95 with the tuned one; one near-marginal set (GM ~1.1) read 2x off once.
The firmware is found at $MAVTUNE_ARDUCOPTER or <repo>/../shared/peers/arducopter; without it the
test skips.
"""

from __future__ import annotations

import pytest

from assistant.vehicles.arducopter.sitl import ArduCopterSitl, SitlNotFound, find_arducopter
from testkit.arducopter import TUNED_ROLL, set_gcs_failsafe, sysid_vs_engine

try:
    PEER = find_arducopter()
except SitlNotFound as exc:
    PEER = None
    REASON = str(exc)
needs_peer = pytest.mark.skipif(PEER is None, reason=REASON if PEER is None else "")
SPEEDUP = 10.0
TOLERANCE = 0.30  # relative, see the module doc


@needs_peer
@pytest.mark.timeout(240)
def test_sysid_iae_d_agrees_with_the_torque_step(tmp_path):
    with ArduCopterSitl(SPEEDUP) as sitl:
        set_gcs_failsafe(sitl.connect_url, SPEEDUP)
        results = sysid_vs_engine(sitl.connect_url, {"default": {}, "tuned": TUNED_ROLL}, tmp_path)
    for name, (engine, est) in results.items():
        assert engine > 0
        assert 0.8 <= est.magnitude_ratio <= 1.1, (name, est)  # the plant equation sees the injection's size
        assert est.fit_rms < 0.2, (name, est)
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
