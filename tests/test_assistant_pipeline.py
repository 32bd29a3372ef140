"""The numerics adapter designs with the delay the sampled controller really sees."""

import numpy as np

from assistant.pipeline import DefaultPipeline
from identification import IdentifiedAxis, PlantModel


def test_design_model_carries_the_hold_half_sample():
    # identification reports the pure delay after a zero-order hold; the on-board
    # controller's hold adds dt/2 (5 ms at 100 Hz) of equivalent delay (docs/interfaces.md).
    ident = IdentifiedAxis(model=PlantModel.double_integrator(0.1, 0.115), b0_ci=(0.099, 0.101),
                           L_ci=(0.113, 0.117), fit_r2=0.99, axis="roll", extra={"hold_delay": 0.005})
    pipeline = DefaultPipeline()
    model = pipeline.model("roll", ident)
    np.testing.assert_allclose(model.L, 0.120, rtol=0, atol=1e-12)  # exact sum
    assert model.b0 == ident.model.b0
    design = pipeline.design("roll", model)
    assert design.model is model  # typed: the design says which model it was made on
    m = pipeline.assess("roll", model, pipeline.profile.gains_from_design("roll", design))
    assert m.stable and m.pm_deg >= 30.0 - 1e-6  # the design's own constraint (PM 30 deg), met
