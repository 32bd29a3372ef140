"""ude-opt on open-loop unstable plants: the solver's grid stability count and a feasible design.

A local solver's step can jump across -1 on the Nyquist plot: for an open-loop unstable
plant the loop then loses its encirclement and is unstable although every sampled
constraint (|S| <= Ms, off the gain-margin segment) holds. The grid count must agree with
python-control's dense Nyquist contour (tuning.margins), and the design must come out
stable and within its bounds, checked independently.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from identification.models import PlantModel
from tuning import ReferenceModel, design
from tuning.margins import loop_margins
from tuning.optimize import _GRID, _Corner, crossover_scale, nyquist_stable
from tuning.pid import PID2DOF

PLANTS = {
    "unstable FOPTD e^-0.2s/(s-1)": PlantModel.from_tf([1.0], [1.0, -1.0], 0.2),
    "paper Ex. 3, 1.5 e^-0.3s/((0.5s+1)(s-1))": PlantModel.from_tf([1.5], list(np.polymul([0.5, 1.0], [1.0, -1.0])), 0.3),
    "hover 0.1/s^2 e^-0.12s": PlantModel.from_tf([0.1], [1.0, 0.0, 0.0], 0.12),
    "lag e^-s/(s+1)": PlantModel.from_tf([1.0], [1.0, 1.0], 1.0),
    "integrating e^-s/s": PlantModel.from_tf([1.0], [1.0, 0.0], 1.0),
}


def _corner(model: PlantModel) -> _Corner:
    scale = crossover_scale(model)
    w = np.logspace(math.log10(1e-2 / scale), math.log10(1e2 / scale), _GRID)
    tf = control.tf(model.num, model.den)
    return _Corner("nominal", model, w, np.asarray(tf(1j * w)).ravel() * np.exp(-1j * w * model.L), tf, None)


@pytest.mark.parametrize("name", list(PLANTS))
def test_grid_count_agrees_with_the_dense_nyquist_contour(name):
    # 80 seeded random PIDs over 3-4 decades of each gain: every decided case must agree
    # exactly with loop_margins' count (its own 12000-point contour); at least half decided.
    model = PLANTS[name]
    corner = _corner(model)
    scale = crossover_scale(model)
    rng = np.random.default_rng(7)
    decided = 0
    for _ in range(80):
        kp = math.exp(rng.uniform(-3.0, 3.0)) / abs(model.b0) * (scale ** (len(model.den) - 2) if model.den[-1] == 0 else 1.0)
        pid = PID2DOF(Kp=kp, Ti=math.exp(rng.uniform(-2.0, 3.0)) * scale, Td=math.exp(rng.uniform(-3.0, 1.0)) * scale, N=0.1)
        got = nyquist_stable(pid, corner)
        if got is None:
            continue
        decided += 1
        assert got == loop_margins(model, pid).stable, pid
    assert decided >= 40


def test_unstable_foptd_designs_within_the_default_bounds():
    # A PID reaches Ms 1.37 on this plant (Kp 2, Ti 7.4, Td 0.07 by Nelder-Mead on Ms), so the
    # default bounds are feasible: no relaxation, and the independent check must confirm them
    # (Ms within the 5e-4 re-check tolerance; PM, DM, both gain margins).
    model = PLANTS["unstable FOPTD e^-0.2s/(s-1)"]
    for ts in (3.0, 4.0, 8.0):  # the reference models the bench and the CLI ask for
        d = design(model, ReferenceModel.from_settling(ts, order=1))
        assert d.optimization["feasible"] and not d.optimization["relaxed"], (ts, d.optimization["relaxed"])
        m = loop_margins(model, d.pid)
        assert m.stable
        assert m.ms <= 1.4 * (1 + 5e-4)
        assert m.pm_deg >= 30.0 - 1e-6 and m.dm_s >= 0.1 - 1e-9
        assert m.gm_lower <= 0.5 + 1e-9 and m.gm_upper >= 2.0 - 1e-9
