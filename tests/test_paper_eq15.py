"""Eq. (15) on the rational model and the PID equivalences of Table 1 (frequency responses)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

import control

from identification.models import PlantModel
from tuning import ReferenceModel, table1_gains
from tuning.ude import ideal_pid_feedback, ideal_pid_setpoint, ude_controller

W = 1j * np.logspace(-3, 3, 61)
CASES = [
    (PlantModel(b0=2.0, a0=0.5), ReferenceModel(1.5), 0.3),  # first order
    (PlantModel(b0=3.0, a0=-2.0, a1=1.0), ReferenceModel(0.325, 1.142), 0.64),  # unstable second order
    (PlantModel(b0=3.0, a0=-2.0, a1=1.0, b1=0.7), ReferenceModel(0.325, 1.142), 0.64),  # with a zero
    (PlantModel.double_integrator(0.1), ReferenceModel(1.733, 2.612), 0.26),  # hover, rational part
]


def _gm(model, ref):
    # G_m = C_m (sI - A_m)^-1 B_m with C_m = C of eq. (2): includes the plant's zero b1/b0.
    num = [ref.a0m * model.b1 / model.b0, ref.a0m] if model.order == 2 and model.b1 else [ref.a0m]
    return control.tf(num, ref.tf().den[0][0])


@pytest.mark.parametrize("model, ref, T", CASES)
def test_eq15_tracking_and_disturbance(model, ref, T):
    C_r, C_y = ude_controller(model, ref, T)
    G = control.tf(model.num, model.den)
    Gm = _gm(model, ref)
    G_yr = G * C_r / (1 + G * C_y)
    G_yd = G / (1 + G * C_y)
    # exact algebra: rel 1e-9
    assert_allclose(G_yr(W), Gm(W), rtol=1e-9)
    assert_allclose(G_yd(W), (model.b0 / ref.a0m) * control.tf([T, 0], [T, 1])(W) * Gm(W), rtol=1e-9)


@pytest.mark.xfail(strict=True, reason="paper misprint: eq. (15) omits the factor b0/a0m in G_yd (eq. 25 uses it)")
def test_eq15_as_printed():
    model, ref, T = CASES[3]
    C_r, C_y = ude_controller(model, ref, T)
    G = control.tf(model.num, model.den)
    assert_allclose((G / (1 + G * C_y))(W), (control.tf([T, 0], [T, 1]) * ref.tf())(W), rtol=1e-6)


@pytest.mark.parametrize("model, ref, T", CASES[:3])
def test_pid_equals_ude_rows_1_and_3(model, ref, T):
    # Table 1 rows 1 and 3 (no delay): PID_r = C_r and PID_y F = C_y exactly (ideal derivative).
    p = table1_gains(model, ref, T)
    C_r, C_y = ude_controller(model, ref, T)
    assert_allclose(ideal_pid_setpoint(p)(W), C_r(W), rtol=1e-9)
    assert_allclose(ideal_pid_feedback(p)(W), C_y(W), rtol=1e-9)


@pytest.mark.parametrize(
    "model, ref, T",
    [
        (PlantModel(b0=3.6215 / 330.46, a0=1 / 330.46, L=11.7), ReferenceModel(0.02), 30.91),  # row 2
        (PlantModel(b0=3.0, a0=-2.0, a1=1.0, L=0.3), ReferenceModel(0.325, 1.142), 0.64),  # row 4
        (PlantModel.double_integrator(0.1, 0.12), ReferenceModel(1.733, 2.612), 0.26),  # row 4, hover
    ],
)
def test_pid_equals_ude_times_inverse_lag_rows_2_and_4(model, ref, T):
    # Rows 2 and 4: the delay approximated as 1/(Ls + 1) gives PID_y F = C_y (Ls + 1) (eq. 20 and
    # Table 1; in row 4 the factor (Ls + 1) is F itself, alpha = L). Exact algebra: rel 1e-9.
    p = table1_gains(model, ref, T)
    C_r, C_y = ude_controller(model.with_delay(0.0), ref, T)
    assert_allclose(ideal_pid_feedback(p)(W), (C_y * control.tf([model.L, 1.0], [1.0]))(W), rtol=1e-9)
    assert_allclose(ideal_pid_setpoint(p)(W), C_r(W), rtol=1e-9)
