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
    model = pipeline.adopt("roll", ident)
    np.testing.assert_allclose(model.L, 0.120, rtol=0, atol=1e-12)  # exact sum
    assert model.b0 == ident.model.b0 and pipeline.identified["roll"] is ident
    _, design = pipeline.design(model)
    assert pipeline.designs["roll"].model is model  # the design is kept under its axis for the report
