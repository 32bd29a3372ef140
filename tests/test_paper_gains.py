"""Table 1 reproduces the paper's worked examples (Example 1, Example 3, Table 3) once a0m, a1m are inferred.

How a0m, a1m are inferred (docs/tuning.md): Example 1 gives a0m = 0.02 directly. Example 3:
IAE_d = 5.9 at T = 0.64 gives a0m = b0 T / IAE_d = 3*0.64/5.9 (eq. 25), then a1m from its
Kp = 1.37: a1m = T (b0 Kp - a0m + a0) = 1.142. Hover (Table 3): IAE_d = 0.015 at T = 0.26
gives a0m = 0.1*0.26/0.015 = 1.733; a1m = T (b0 Kp - a0m) = 0.26 (11.78 - 1.733) = 2.612.
Tolerance: 1 % or half a unit of the last printed digit, whichever is larger (the paper
prints 2-3 significant figures).
"""

import pytest

from identification.models import PlantModel
from tuning import ReferenceModel, iae_d_predicted, table1_gains, T_from_iae_d

HOVER = PlantModel.double_integrator(0.1, 0.12)
HOVER_REF = ReferenceModel(0.1 * 0.26 / 0.015, 2.612)
EX1 = PlantModel.from_tf([3.6215], [330.46, 1.0], 11.7)
EX3 = PlantModel.from_tf([1.5], [0.5, 0.5, -1.0], 0.3)  # 1.5/((0.5s+1)(s-1)) = 3/(s^2 + s - 2)
EX3_REF = ReferenceModel(3 * 0.64 / 5.9, 1.142)


def _close(value, printed, decimals):
    tol = max(0.01 * abs(printed), 0.5 * 10.0**-decimals)
    assert abs(value - printed) <= tol, f"{value} vs printed {printed} (tol {tol})"


@pytest.mark.parametrize(
    "T, Kp, Td, Ti, beta",
    [(0.26, 117.8, 0.55, 1.77, 0.15), (0.13, 217.8, 0.47, 1.63, 0.08), (0.39, 84.4, 0.61, 1.90, 0.21)],
)
def test_table3_hover(T, Kp, Td, Ti, beta):
    p = table1_gains(HOVER, HOVER_REF, T)
    _close(p.Kp, Kp, 1)
    _close(p.Td, Td, 2)
    _close(p.Ti, Ti, 2)
    _close(p.beta, beta, 2)
    assert p.alpha == pytest.approx(0.12, rel=1e-12)  # alpha = L exactly (row 4)
    assert p.gamma == 0.0


def test_table3_iae_d_column():
    # eq. (25): IAE_d = b0 T / a0m; Table 3 prints 0.0075, 0.015, 0.0225 (rel 1e-3: a0m rounded to 4 digits)
    for T, printed in ((0.13, 0.0075), (0.26, 0.015), (0.39, 0.0225)):
        assert iae_d_predicted(HOVER, HOVER_REF, T) == pytest.approx(printed, rel=1e-3)
        assert T_from_iae_d(HOVER, HOVER_REF, printed) == pytest.approx(T, rel=1e-3)


def test_example1_foptd():
    # Row 2 of Table 1; printed Kp = 5.17, Td = 10.14, Ti = 87.98, beta = 0.35 at T = 30.91.
    ref = ReferenceModel(0.02)
    assert T_from_iae_d(EX1, ref, 17.0) == pytest.approx(31.02, rel=0.01)  # "IAE_d = 17" -> T ~ 30.91
    p = table1_gains(EX1, ref, 30.91)
    _close(p.Kp, 5.17, 2)
    _close(p.Td, 10.14, 2)
    _close(p.Ti, 87.98, 2)
    _close(p.beta, 0.35, 2)
    assert p.alpha == 0.0 and p.tau == 0.0


def test_example3_unstable_soptd():
    # Row 4; printed Kp = 1.37, Td = 0.41, Ti = 8.10, beta = 0.08, alpha = 0.3 at T = 0.64.
    p = table1_gains(EX3, EX3_REF, 0.64)
    _close(p.Kp, 1.37, 2)
    _close(p.Td, 0.41, 2)
    _close(p.Ti, 8.10, 2)
    _close(p.beta, 0.08, 2)
    assert p.alpha == pytest.approx(0.3)


EX2 = PlantModel.from_tf([0.67], [1.0, 1.67, 0.67], 1.5)


def test_example2_with_T_from_its_own_gains():
    # Table 1 gives Ti*beta = T; the printed Ti = 3.21, beta = 0.175 imply T = 0.56, and with
    # a0m = 0.16, a1m = 0.80 the printed Kp = 1.37, Td = 0.996 follow.
    assert 3.21 * 0.175 == pytest.approx(0.56, rel=0.01)
    p = table1_gains(EX2, ReferenceModel(0.16, 0.80), 0.5618)
    _close(p.Kp, 1.37, 2)
    _close(p.Td, 0.996, 3)
    _close(p.Ti, 3.21, 2)
    _close(p.beta, 0.175, 3)


@pytest.mark.xfail(strict=True, reason="paper misprint: Example 2's T = 0.85 contradicts its own gains (Ti*beta = 0.56)")
def test_example2_as_printed():
    # Any reference model: Ti*beta = T by Table 1, so printed Ti, beta cannot come from T = 0.85.
    p = table1_gains(EX2, ReferenceModel(0.16, 0.80), 0.85)
    _close(p.Ti * p.beta, 3.21 * 0.175, 2)


@pytest.mark.parametrize("model, ref", [(HOVER, HOVER_REF), (EX1, ReferenceModel(0.02)), (EX3, EX3_REF)])
def test_ti_over_kp_is_iae_d(model, ref):
    # eq. (25) as printed: IAE_d = Ti/Kp = b0 T / a0m (exact algebra, rel 1e-12)
    for T in (0.1, 0.5, 2.0):
        p = table1_gains(model, ref, T)
        assert p.Ti / p.Kp == pytest.approx(iae_d_predicted(model, ref, T) if model.b0 > 0 else -1, rel=1e-12)
