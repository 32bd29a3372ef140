"""Classic rules: the published formulas where they apply, a plain 'not applicable' where they don't."""

import math

import pytest

from identification.models import PlantModel
from tuning import loop_margins
from tuning.classic import classic_tunings, process_class
from tuning.errors import SpecError

HOVER = PlantModel.double_integrator(0.1, 0.12)


def by_method(model):
    return {c.method: c for c in classic_tunings(model)}


def test_double_integrator_only_simc_applies():
    c = by_method(HOVER)
    assert not c["zn"].applicable and "double integrator" in c["zn"].reason
    assert not c["amigo"].applicable and not c["imc"].applicable
    simc = c["simc"]
    assert simc.applicable
    # Skogestad 2003, double integrating: Kc = 1/(4 k'' (tc+theta)^2), tI = tD = 4 (tc+theta),
    # tc = theta = 0.12; series -> parallel: Kp = 2 Kc, Ti = 8 (tc+theta), Td = 2 (tc+theta). Exact (rel 1e-12).
    s = 0.24
    assert simc.pid.Kp == pytest.approx(2 / (4 * 0.1 * s * s), rel=1e-12)
    assert simc.pid.Ti == pytest.approx(8 * s, rel=1e-12)
    assert simc.pid.Td == pytest.approx(2 * s, rel=1e-12)
    assert loop_margins(HOVER, simc.pid).stable


def test_foptd_formulas():
    K, T, L = 2.0, 10.0, 1.0
    c = by_method(PlantModel(b0=K / T, a0=1 / T, L=L))
    zn, amigo, imc, simc = c["zn"].pid, c["amigo"].pid, c["imc"].pid, c["simc"].pid
    assert (zn.Kp, zn.Ti, zn.Td) == pytest.approx((1.2 * T / (K * L), 2 * L, L / 2), rel=1e-12)
    assert amigo.Kp == pytest.approx((0.2 + 0.45 * T / L) / K, rel=1e-12)
    assert amigo.Ti == pytest.approx((0.4 * L + 0.8 * T) / (L + 0.1 * T) * L, rel=1e-12)
    assert imc.Ti == pytest.approx(T + L / 2, rel=1e-12)
    assert (simc.Kp, simc.Ti, simc.Td) == pytest.approx((T / (K * 2 * L), min(T, 8 * L), 0.0), rel=1e-12)


def test_zn_ultimate_gain_of_soptd_with_true_delay():
    # ZN ultimate-gain rule: at w180 the phase of G e^{-jwL} is -180 deg and Kp = 0.6 Ku (rel 1e-6).
    m = PlantModel.from_tf([0.67], [1.0, 1.67, 0.67], 1.5)
    zn = by_method(m)["zn"].pid
    Pu = 2 * zn.Ti
    w = 2 * math.pi / Pu
    g = 0.67 / complex(-w * w + 0.67, 1.67 * w)
    assert math.degrees(math.atan2(g.imag, g.real)) - math.degrees(w * 1.5) == pytest.approx(-180.0, abs=1e-4)
    assert zn.Kp == pytest.approx(0.6 / abs(g), rel=1e-6)


def test_unstable_plant_none_apply():
    c = classic_tunings(PlantModel.from_tf([3.0], [1.0, 1.0, -2.0], 0.3))
    assert all(not t.applicable and t.reason for t in c) and all(t.pid is None for t in c)
    assert process_class(PlantModel.from_tf([3.0], [1.0, 1.0, -2.0], 0.3))[0] == "unstable"


def test_unknown_method():
    with pytest.raises(SpecError, match="unknown classic method"):
        classic_tunings(HOVER, ["pid-o-matic"])


def test_a_double_pole_is_not_called_oscillatory():
    import numpy as np

    # (0.1 s + 1)^2 has discriminant a1^2 - 4 a0 = 0 exactly; in floating point it comes out
    # about -6e-14, which must not make the rules refuse a plain SOPTD process.
    from identification import PlantModel
    from tuning.classic import process_class

    model = PlantModel.from_tf([1.0], np.polymul([0.1, 1.0], [0.1, 1.0]), 1.0)
    kind, params = process_class(model)
    assert kind == "soptd"
    np.testing.assert_allclose([params["T1"], params["T2"]], [0.1, 0.1], rtol=1e-6)  # exact double pole
