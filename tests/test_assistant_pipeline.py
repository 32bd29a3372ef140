"""The numerics adapter designs with the delay the sampled controller really sees."""

from dataclasses import replace

import numpy as np
import pytest

from assistant.vehicles.hover import HoverProfile
from assistant.pipeline import DefaultPipeline, DesignSettings, identified_box
from identification import IdentifiedAxis, NotIdentifiableError, PlantModel
from tuning.margins import loop_margins


def test_design_model_carries_the_hold_half_sample():
    # identification reports the pure delay after a zero-order hold; the on-board
    # controller's hold adds dt/2 (5 ms at 100 Hz) of equivalent delay (docs/interfaces.md).
    ident = IdentifiedAxis(model=PlantModel.double_integrator(0.1, 0.115), b0_ci=(0.099, 0.101),
                           L_ci=(0.113, 0.117), fit_r2=0.99, axis="roll", extra={"hold_delay": 0.005})
    pipeline = DefaultPipeline(HoverProfile())
    model = pipeline.model("roll", ident)
    np.testing.assert_allclose(model.L, 0.120, rtol=0, atol=1e-12)  # exact sum
    assert model.b0 == ident.model.b0
    design = pipeline.design("roll", model)
    assert design.model is model  # typed: the design says which model it was made on
    m = pipeline.assess("roll", model, pipeline.profile.gains_from_design("roll", design))
    assert m.stable and m.pm_deg >= 30.0 - 1e-6  # the design's own constraint (PM 30 deg), met


def _ident(b0_ci, L_ci):
    return IdentifiedAxis(model=PlantModel.double_integrator(0.1, 0.115), b0_ci=b0_ci, L_ci=L_ci, fit_r2=0.99,
                          axis="roll", extra={"hold_delay": 0.005})


def test_robust_design_holds_the_constraints_at_the_corners_of_the_identified_box():
    # The tune's default: Ms <= 1.4 at the four corners of the 95 % box (L shifted by the same
    # 5 ms hold as the model), checked with the gate's margin code; the nominal design alone
    # reaches Ms 1.4 at the nominal model, so the robust one must be no faster there.
    ident = _ident((0.09, 0.11), (0.105, 0.125))
    pipeline = DefaultPipeline(HoverProfile())
    model = pipeline.model("roll", ident)
    (b_lo, b_hi), (l_lo, l_hi) = identified_box(model, ident)
    np.testing.assert_allclose([b_lo, b_hi, l_lo, l_hi], [0.09, 0.11, 0.110, 0.130], rtol=0, atol=1e-12)
    robust = pipeline.design("roll", model, None, ident)
    assert robust.optimization["robust"] and robust.optimization["binding_corner"]
    for b0 in (b_lo, b_hi):
        for L in (l_lo, l_hi):
            m = loop_margins(replace(model, b0=b0, L=L), robust.pid)
            assert m.stable and m.ms <= 1.4 * (1 + 5e-4), (b0, L, m.ms)  # the re-check tolerance of ude-opt
    nominal = DefaultPipeline(HoverProfile(), DesignSettings(robust=False)).design("roll", model, None, ident)
    assert not nominal.optimization["robust"]
    assert robust.evaluation.sim.IAE_d >= nominal.evaluation.sim.IAE_d * (1 - 0.02)  # robustness is not free (2 %: surrogate accuracy)


def test_a_gain_interval_through_zero_is_not_designed_for():
    ident = _ident((-0.01, 0.21), (0.105, 0.125))
    model = DefaultPipeline(HoverProfile()).model("roll", ident)
    with pytest.raises(NotIdentifiableError, match="does not exclude 0"):
        identified_box(model, ident)


@pytest.mark.parametrize("kwargs, match", [({"method": "pid"}, "method"), ({"method": "paper"}, "robust"),
                                           ({"T": 0.3}, "robust")])
def test_design_settings_refuse_what_cannot_be_designed(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DesignSettings(**kwargs)
