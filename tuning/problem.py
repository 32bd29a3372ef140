"""The design problem: one object in (model with its uncertainty, constraints, objective, seeds), a ``Design`` out.

:func:`tuning.solve` takes a :class:`DesignProblem`; :func:`tuning.design` builds one from its
keywords. The identified model enters here once: the (b0, L) box, the unmodelled-dynamics
bound, the seeds and the global stage of ``ude-opt`` all act on the problem's corners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from identification.models import PlantModel
from tuning.errors import SpecError
from tuning.filters import DEFAULT_EFFORT_NOISE_MAX_V
from tuning.lmi import Uncertainty
from tuning.margins import DEFAULT_QUANTIZATION_DEG
from tuning.pid import PID2DOF
from tuning.reference import ReferenceModel
from tuning.search import DEFAULT_DM_MIN_FRACTION, DEFAULT_MS_MAX, Constraints
from tuning.simulate import Scenario
from tuning.unmodelled import Unmodelled

__all__ = ["DesignProblem", "ModelUncertainty", "Objective", "Seeds", "default_constraints"]

#: The classic rules that seed ``ude-opt`` (tuning.classic), each at its constraint-matched member.
SEED_RULES = ("zn", "amigo", "simc", "imc")


def default_constraints(model: PlantModel, **overrides: Any) -> Constraints:
    """The design's default constraints for ``model``: PM 30 deg, DM half the delay, GM 2, Ms 1.4, 1 V per step.

    ``overrides`` are :class:`Constraints` fields; ``dm_min_s=None`` (or absent) is half the model delay.
    """
    values: dict[str, Any] = {"dm_min_s": None, "ms_max": DEFAULT_MS_MAX, "noise_max_V": DEFAULT_EFFORT_NOISE_MAX_V,
                              "effort_noise_max_V": DEFAULT_EFFORT_NOISE_MAX_V}
    values.update(overrides)
    if values["dm_min_s"] is None:
        values["dm_min_s"] = DEFAULT_DM_MIN_FRACTION * model.L
    return Constraints(**values)


@dataclass(frozen=True)
class ModelUncertainty:
    """What is known of the model's errors.

    Parameters
    ----------
    box : ((float, float), (float, float)) or None, optional
        ``((b0_lo, b0_hi), (L_lo, L_hi))``, e.g. the identification's 95 % intervals: ``ude-opt``
        holds the constraints at its four corners too. Default ``None``.
    unmodelled : Unmodelled or None, optional
        The dynamics the model leaves out (:class:`tuning.unmodelled.Unmodelled`): ``ude-opt`` holds
        the constraints over it too. Default ``None``.
    lmi : Uncertainty or None, optional
        The norm-bounded structure of Theorem 1 for ``mu_bar``. Default ``None`` (the paper's).
    """

    box: Any = None
    unmodelled: Unmodelled | None = None
    lmi: Uncertainty | None = None

    def __post_init__(self) -> None:
        if self.unmodelled is not None and not isinstance(self.unmodelled, Unmodelled):
            raise SpecError(f"unmodelled must be a tuning.Unmodelled, got {type(self.unmodelled).__name__}")


@dataclass(frozen=True)
class Objective:
    """What ``ude-opt`` minimizes (IAE_d of a unit load step with the true delay) and its set-point part.

    Parameters
    ----------
    r_step : float, optional
        Commanded set-point step (output units) whose peak effort is reported. Default 1.
    u_max : float or None, optional
        Bound on that peak effort (actuator limit, V). Default ``None`` (reported only).
    delta : float, optional
        H-infinity level of Theorem 1 for ``mu_bar``. Default 1.
    """

    r_step: float = 1.0
    u_max: float | None = None
    delta: float = 1.0

    def __post_init__(self) -> None:
        if self.u_max is not None and not (isinstance(self.u_max, (int, float)) and math.isfinite(self.u_max)
                                           and self.u_max > 0):
            raise SpecError(f"u_max must be a finite effort > 0, got {self.u_max!r}")
        if not (isinstance(self.r_step, (int, float)) and math.isfinite(self.r_step) and self.r_step != 0):
            raise SpecError(f"r_step must be a finite non-zero step, got {self.r_step!r}")


@dataclass(frozen=True)
class Seeds:
    """Starting points of ``ude-opt`` besides the Table 1 row (docs/tuning.md, "seeds").

    Parameters
    ----------
    extra : tuple of PID2DOF or (str, PID2DOF), optional
        Given controllers (named or not). Default none.
    rules : tuple of str, optional
        Classic rules (``zn, amigo, simc, imc``) entered at their constraint-matched member. Default all four.
    global_stage : bool, optional
        The coarse (Ti, Td, N) grid of :func:`tuning.seeds.grid_seeds`. Default True.
    finalists : int, optional
        How many screened starts the solver runs to convergence (:func:`tuning.optimize.optimize_feedback`).
        Default 2.
    """

    extra: tuple = ()
    rules: tuple = SEED_RULES
    global_stage: bool = True
    finalists: int = 2

    def __post_init__(self) -> None:
        extra = tuple(self.extra or ())
        for s in extra:
            p = s[1] if isinstance(s, tuple) and len(s) == 2 else s
            if not isinstance(p, PID2DOF):
                raise SpecError(f"seeds must be PID2DOF or (name, PID2DOF), got {s!r}")
        object.__setattr__(self, "extra", extra)
        bad = [r for r in self.rules if r not in SEED_RULES]
        if bad:
            raise SpecError(f"seed rules must be among {', '.join(SEED_RULES)}, got {', '.join(map(str, bad))}")
        object.__setattr__(self, "rules", tuple(self.rules))
        if not (isinstance(self.finalists, int) and not isinstance(self.finalists, bool) and self.finalists >= 1):
            raise SpecError(f"finalists must be an integer >= 1, got {self.finalists!r}")


@dataclass(frozen=True)
class DesignProblem:
    """A design problem: the model and what is known of its errors, constraints, objective, seeds.

    Parameters
    ----------
    model : PlantModel
    ref : ReferenceModel
        The set-point response (rebuilt for the plant's order when made from a settling time).
    constraints : Constraints or None, optional
        ``ms_max`` and ``noise_max_V`` bound ``ude-opt``; ``effort_noise_max_V`` is the paper
        mode's noise rule. ``None``: :func:`default_constraints`. Default ``None``.
    uncertainty : ModelUncertainty, optional
    objective : Objective, optional
    seeds : Seeds, optional
    method : {"ude-opt", "paper"} or None, optional
        ``None``: ``paper`` when ``T`` is a number or ``iae_d`` is given, else ``ude-opt``.
    T : float, "auto" or None, optional
        ``paper``: UDE filter time constant, s, or the automatic choice of Remark 5.
    iae_d : float or None, optional
        ``paper``: target IAE_d of eq. (25) (sets T).
    N, tau : float or None, optional
        ``paper``: derivative filter factor and F lag; ``None`` applies the noise rule.
    quantization_deg : float, optional
        Sensor step, deg. Default 0.04.
    scenario : Scenario or None, optional
        Simulation scenario of the evaluation. Default :func:`tuning.simulate.default_scenario`.
    relax : bool, optional
        ``ude-opt``: when nothing meets the bounds, relax the noise cap, then Ms up to 2 (stated);
        ``False`` returns the best try marked infeasible. Default True.
    T_range : (float, float) or None, optional
        ``paper``, automatic T: the search interval, s. Default ``(ts/1000, 4 ts)``.
    max_iter : int, optional
        ``paper``, automatic T: bisection steps. Default 10.
    tradeoff_points : int, optional
        ``paper``, automatic T: points of the trade-off curve. Default 5.
    as_robust_as : PID2DOF or None, optional
        ``ude-opt``: a controller (e.g. a rule's) the design must be at least as robust as on every plant of the
        model's uncertainty: its own Ms and noise gain on the model (the worst case over the unmodelled weight)
        replace ``ms_max`` and ``noise_max_V``, and at each other corner (the box's, the unmodelled lag's, the
        richer fit's ``"reference"``) its own figures there bound the design's. ``relax`` scales them all alike.
        Default ``None``.
    """

    model: PlantModel
    ref: ReferenceModel
    constraints: Constraints | None = None
    uncertainty: ModelUncertainty = field(default_factory=ModelUncertainty)
    objective: Objective = field(default_factory=Objective)
    seeds: Seeds = field(default_factory=Seeds)
    method: str | None = None
    T: Any = None
    iae_d: float | None = None
    N: float | None = None
    tau: float | None = None
    quantization_deg: float = DEFAULT_QUANTIZATION_DEG
    scenario: Scenario | None = None
    relax: bool = True
    T_range: tuple | None = None
    max_iter: int = 10
    tradeoff_points: int = 5
    as_robust_as: PID2DOF | None = None

    def __post_init__(self) -> None:
        if self.as_robust_as is not None and not isinstance(self.as_robust_as, PID2DOF):
            raise SpecError(f"as_robust_as must be a PID2DOF, got {type(self.as_robust_as).__name__}")
        if not isinstance(self.model, PlantModel):
            raise SpecError(f"model must be a PlantModel, got {type(self.model).__name__}")
        if not isinstance(self.ref, ReferenceModel):
            raise SpecError(f"ref must be a ReferenceModel, got {type(self.ref).__name__}")
        if self.constraints is None:
            object.__setattr__(self, "constraints", default_constraints(self.model))
        elif not isinstance(self.constraints, Constraints):
            raise SpecError(f"constraints must be a tuning.Constraints, got {type(self.constraints).__name__}")
        for name, kind in (("uncertainty", ModelUncertainty), ("objective", Objective), ("seeds", Seeds)):
            if not isinstance(getattr(self, name), kind):
                raise SpecError(f"{name} must be a tuning.{kind.__name__}, got {type(getattr(self, name)).__name__}")
        q = self.quantization_deg
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not math.isfinite(q) or q <= 0:
            raise SpecError(f"quantization_deg must be a sensor step > 0 deg, got {q!r}")

    @classmethod
    def for_constraints(cls, model: PlantModel, ref: ReferenceModel, constraints: Constraints | None,
                        **fields: Any) -> "DesignProblem":
        """The problem under a gate's ``constraints``: their ``None`` Ms and paper noise rule take the defaults.

        ``noise_max_V = None`` stays: no cap on ``ude-opt``'s noise gain.
        """
        if constraints is None:
            return cls(model, ref, **fields)
        c = constraints
        if c.ms_max is None or c.effort_noise_max_V is None:
            c = replace(c, ms_max=DEFAULT_MS_MAX if c.ms_max is None else c.ms_max,
                        effort_noise_max_V=DEFAULT_EFFORT_NOISE_MAX_V if c.effort_noise_max_V is None
                        else c.effort_noise_max_V)
        return cls(model, ref, constraints=c, **fields)

    @property
    def ms_max(self) -> float:
        assert self.constraints is not None  # filled in __post_init__
        return DEFAULT_MS_MAX if self.constraints.ms_max is None else self.constraints.ms_max
