"""Tuning: the paper's UDE-based 2-DOF PID design, margins, indices, the LMI of Theorem 1, classic rules.

Numerics only; imports only the model types of ``identification``.
"""

from tuning.design import Design, design, solve, tradeoff_curve
from tuning.errors import InfeasibleError, LmiSolveError, NoFeasibleTError, SpecError, TuningError
from tuning.assessment import Evaluation, evaluate
from tuning.lmi import LmiResult, Uncertainty, mu_bar
from tuning.margins import Margins, loop_margins
from tuning.pid import PID2DOF
from tuning.problem import DesignProblem, ModelUncertainty, Objective, Seeds
from tuning.reference import ReferenceModel
from tuning.search import Constraints, SearchResult
from tuning.simulate import Scenario, SimIndices, SimResult, indices, simulate_closed_loop
from tuning.table1 import T_from_iae_d, iae_d_predicted, table1_gains
from tuning.unmodelled import Unmodelled

__all__ = [
    "Constraints", "Design", "DesignProblem", "Evaluation", "InfeasibleError", "LmiResult", "LmiSolveError", "Margins",
    "ModelUncertainty", "NoFeasibleTError", "Objective", "PID2DOF", "ReferenceModel", "Scenario", "SearchResult", "Seeds",
    "SimIndices", "SimResult", "SpecError", "T_from_iae_d", "TuningError", "Uncertainty", "Unmodelled", "design", "evaluate",
    "iae_d_predicted", "indices", "loop_margins", "mu_bar", "simulate_closed_loop", "solve", "table1_gains", "tradeoff_curve",
]
