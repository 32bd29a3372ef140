"""The delay-buffer simulation: eq. (15)/(25) on the rational model, exact delay shift, indices."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

import control

from identification.models import PlantModel
from tuning import PID2DOF, ReferenceModel, Scenario, indices, simulate_closed_loop, table1_gains
from tuning.errors import SpecError


@pytest.mark.parametrize(
    "model, ref, T",
    [
        (PlantModel.double_integrator(0.1), ReferenceModel(1.733, 2.612), 0.26),
        (PlantModel(b0=3.0, a0=-2.0, a1=1.0), ReferenceModel(0.325, 1.142), 0.64),
        (PlantModel(b0=2.0, a0=0.5), ReferenceModel(1.5), 0.3),
    ],
)
def test_rational_model_follows_the_reference_and_eq25(model, ref, T):
    pid = table1_gains(model, ref, T, N=1e-4)  # N -> 0: the ideal PID of Table 1
    sc = Scenario(t_end=80.0, d_time=40.0, dt_max=0.002)
    sim = simulate_closed_loop(model, pid, scenario=sc)
    # Set-point part equals the step response of G_m (eq. 15); tolerance 2e-3 of the step
    # (Tustin controller, ZOH plant at 2 ms, the N = 1e-4 filter).
    t_sp = sim.t[sim.t < 40.0]
    ym = control.step_response(ref.tf(), t_sp).outputs
    assert_allclose(sim.y[: len(t_sp)], ym, atol=2e-3)
    # Disturbance part: IAE_d = b0 T/a0m (eq. 25; G_yd has no overshoot for real poles), 1 %.
    assert indices(sim).IAE_d == pytest.approx(abs(model.b0) * T / ref.a0m, rel=0.01)


def test_delay_is_an_exact_shift():
    # With r = 0 and only a disturbance, the output of the delayed loop with zero controller
    # effect up to L is zero, and an open-loop-like check: y stays 0 until d_time + L.
    model = PlantModel.double_integrator(0.1, 0.12)
    pid = PID2DOF(Kp=50.0, Ti=2.0, Td=0.7, beta=0.3, N=0.1, alpha=0.12, tau=0.05)
    sim = simulate_closed_loop(model, pid, scenario=Scenario(t_end=10.0, d_time=5.0, r_step=0.0, dt_max=0.004))
    before = sim.t < 5.0 + 0.12 - 1e-9
    assert np.all(sim.y[before] == 0.0)
    assert sim.y[np.searchsorted(sim.t, 5.2)] < 0.0  # d = -1 pushes y negative after the delay


def test_dt_divides_the_delay():
    sc = Scenario(t_end=10.0, d_time=5.0, dt_max=0.004)
    dt = sc.step(0.125)
    assert 0.125 / dt == pytest.approx(round(0.125 / dt), abs=1e-9) and dt <= 0.004


def test_indices_partition():
    # TV is split exactly into the set-point and disturbance parts (rel 1e-12).
    model = PlantModel.double_integrator(0.1)
    sim = simulate_closed_loop(model, PID2DOF(Kp=10.0, Ti=5.0, Td=1.0, N=0.1), scenario=Scenario(t_end=20.0, d_time=10.0))
    ind = indices(sim)
    assert ind.TV == pytest.approx(ind.TV_setpoint + ind.TV_disturbance, rel=1e-12)
    assert ind.IAE > 0 and ind.ITAE > 0 and ind.IAE_d > 0 and ind.overshoot_pct >= 0


@pytest.mark.parametrize("kwargs", [dict(t_end=-1.0, d_time=0.5), dict(t_end=10.0, d_time=12.0), dict(t_end=float("nan"), d_time=1.0)])
def test_bad_scenario(kwargs):
    with pytest.raises(SpecError):
        Scenario(**kwargs)


def test_discretisation_equals_control_c2d():
    # The numpy ZOH/Tustin of tuning.simulate against python-control (rel 1e-9 / abs 1e-12).
    from tuning.simulate import _tustin, _zoh

    plant = control.ss(control.tf([3.0], [1.0, 1.0, -2.0]))
    ref = control.c2d(plant, 0.004, method="zoh")
    Ad, Bd = _zoh(np.asarray(plant.A), np.asarray(plant.B), 0.004)
    assert_allclose(Ad, ref.A, rtol=1e-9, atol=1e-12)
    assert_allclose(Bd, ref.B, rtol=1e-9, atol=1e-12)
    ctrl = PID2DOF(Kp=50.0, Ti=2.0, Td=0.7, beta=0.3, N=0.1, alpha=0.12, tau=0.05).state_space()
    ref = control.c2d(ctrl, 0.004, method="tustin")
    for mine, theirs in zip(_tustin(ctrl, 0.004), (ref.A, ref.B, ref.C, ref.D)):
        assert_allclose(mine, theirs, rtol=1e-9, atol=1e-12)
