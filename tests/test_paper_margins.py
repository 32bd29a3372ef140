"""Table 4's margins against the true delay: what reproduces and what does not (docs/tuning.md)."""

import pytest

from dataclasses import replace

from identification.models import PlantModel
from tuning import ReferenceModel, loop_margins, table1_gains

HOVER = PlantModel.double_integrator(0.1, 0.12)
REF = ReferenceModel(1.733, 2.612)


def _paper(T):
    p = table1_gains(HOVER, REF, T)
    return replace(p, tau=p.alpha / 10)


@pytest.mark.xfail(strict=True, reason="Table 4's PM = 74 deg for T = 0.26 ignores the 0.12 s delay: "
                                       "with the true delay the PM is ~29 deg (paper realisation of F)")
def test_table4_pm_with_true_delay():
    assert loop_margins(HOVER, _paper(0.26)).pm_deg == pytest.approx(74.0, rel=0.1)


@pytest.mark.xfail(strict=True, reason="Table 4 lists T = 0.13 with PM 78 deg, but with the true delay it is unstable")
def test_table4_T013_is_stable_with_true_delay():
    assert loop_margins(HOVER, _paper(0.13)).stable


def test_table4_gm_column_is_the_lower_margin_without_delay():
    # The printed GM (0.082, 0.060, 0.11) matches the lower gain margin of the delay-free
    # loop without F within 12 % (we get 0.085, 0.058, 0.099: T = 0.39 is the 10 % outlier); not dB.
    from tuning import PID2DOF

    for T, printed in ((0.26, 0.082), (0.13, 0.060), (0.39, 0.11)):
        p = table1_gains(HOVER, REF, T)
        m = loop_margins(HOVER.with_delay(0.0), PID2DOF(p.Kp, p.Ti, p.Td, p.beta, 0.0, p.N))
        assert m.gm_lower == pytest.approx(printed, rel=0.12)
        assert m.gm_paper == m.gm_lower
