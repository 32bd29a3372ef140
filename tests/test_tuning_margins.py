"""Margins with the true delay against closed forms, and Nyquist stability against simulation."""

import math

import numpy as np
import pytest

from identification.models import PlantModel
from tuning import PID2DOF, ReferenceModel, loop_margins, simulate_closed_loop, table1_gains


@pytest.mark.parametrize("k, L", [(1.0, 0.2), (2.0, 0.1), (0.5, 1.0)])
def test_integrator_with_delay_closed_form(k, L):
    # L(s) = k e^{-Ls}/s (P control of b0/s, integral made negligible by Ti = 1e9):
    # wc = k, PM = 90 deg - k L (rad->deg), DM = PM/wc = pi/(2k) - L, phase crossover at
    # w180 = pi/(2L) with GM = w180/k. Tolerance rel 1e-6 (the 1/(Ti s) term is ~1e-9).
    model = PlantModel(b0=1.0, a0=0.0, L=L)
    m = loop_margins(model, PID2DOF(Kp=k, Ti=1e9, Td=0.0, beta=1.0))
    pm = 90.0 - math.degrees(k * L)
    assert m.stable
    assert m.wc == pytest.approx(k, rel=1e-6)
    assert m.pm_deg == pytest.approx(pm, rel=1e-6)
    assert m.dm_s == pytest.approx(math.pi / (2 * k) - L, rel=1e-5)
    assert m.gm_upper == pytest.approx(math.pi / (2 * L) / k, rel=1e-6)
    assert m.gm_lower == 0.0  # any gain reduction keeps an integrator loop stable
    assert m.hf_gain == pytest.approx(k)
    assert m.effort_noise_V == pytest.approx(k * math.radians(0.04))


def test_delay_beyond_margin_is_unstable():
    # PM = 90 - k L deg: k = 2, L = 0.9 gives 90 - 103 < 0 -> unstable.
    m = loop_margins(PlantModel(b0=1.0, a0=0.0, L=0.9), PID2DOF(Kp=2.0, Ti=1e9))
    assert not m.stable and m.rhp_closed_loop_poles >= 1


HOVER = PlantModel.double_integrator(0.1, 0.12)
REF = ReferenceModel(1.733, 2.612)


@pytest.mark.parametrize("T, stable", [(0.13, False), (0.26, True), (0.39, True)])
def test_hover_designs_with_the_true_delay(T, stable):
    # The finding: with the true 0.12 s delay the T = 0.13 design is unstable.
    pid = table1_gains(HOVER, REF, T).realised(0.012)
    m = loop_margins(HOVER, pid)
    assert m.stable is stable
    sim = simulate_closed_loop(HOVER, pid)
    y = sim.y[np.isfinite(sim.y)]
    diverged = bool(not np.isfinite(sim.y).all() or np.max(np.abs(y)) > 1e3)
    assert diverged is (not stable)  # Nyquist and the delay-buffer simulation agree
    if T == 0.26:
        assert m.pm_deg < 30.0  # "T = 0.26 has a small phase margin" (we get ~16 deg)


def test_without_delay_the_hover_designs_are_stable():
    for T in (0.13, 0.26, 0.39):
        assert loop_margins(HOVER.with_delay(0.0), table1_gains(HOVER, REF, T).realised(0.012)).stable


def test_example1_margins_match_table2():
    # Table 2, Example 1 (H-2PID): GM 3.59, PM 34.17 deg, DM 14.84 s; these do reproduce with
    # the true delay (rel 1 %): the printed GM is the upper margin of this stable plant.
    ex1 = PlantModel.from_tf([3.6215], [330.46, 1.0], 11.7)
    m = loop_margins(ex1, PID2DOF(Kp=3.067, Ti=37, Td=0.48, beta=0.16, gamma=0.11, N=0.1))
    assert m.gm_paper == pytest.approx(3.59, rel=0.01)
    assert m.gm_upper == pytest.approx(3.59, rel=0.01)
    assert m.pm_deg == pytest.approx(34.17, rel=0.01)
    assert m.dm_s == pytest.approx(14.84, rel=0.01)


def test_lower_gain_margin_of_the_double_integrator():
    # The LQR hover design: reducing the gain destabilises (phase below -180 deg at low w).
    m = loop_margins(HOVER, PID2DOF(Kp=113.7, Ti=1.84, Td=0.32, beta=0, gamma=0, N=0.1))
    assert 0.0 < m.gm_lower < 1.0 < m.gm_upper
    assert m.gm_paper == m.gm_lower
    # Scaling the gain just inside / outside the lower margin keeps / loses stability (rel 2 %).
    inside = loop_margins(HOVER, PID2DOF(Kp=113.7 * m.gm_lower * 1.02, Ti=1.84, Td=0.32, beta=0, N=0.1))
    outside = loop_margins(HOVER, PID2DOF(Kp=113.7 * m.gm_lower * 0.98, Ti=1.84, Td=0.32, beta=0, N=0.1))
    assert inside.stable and not outside.stable
    above = loop_margins(HOVER, PID2DOF(Kp=113.7 * m.gm_upper * 1.02, Ti=1.84, Td=0.32, beta=0, N=0.1))
    assert not above.stable
