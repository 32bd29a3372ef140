"""``design()``: the paper's 2-DOF PID for a model and a reference model, with T given, from IAE_d or automatic."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from identification.models import PlantModel
from tuning.errors import SpecError, positive_number
from tuning.assessment import evaluate
from tuning.filters import DEFAULT_EFFORT_NOISE_MAX_V, noise_limited_filters
from tuning.lmi import Uncertainty
from tuning.margins import DEFAULT_QUANTIZATION_DEG
from tuning.pid import PID2DOF
from tuning.problem import DesignProblem, ModelUncertainty, Objective, Seeds, default_constraints
from tuning.reference import ReferenceModel
from tuning.design_result import Design
from tuning.search import DEFAULT_GM_MIN, DEFAULT_MS_MAX, DEFAULT_PM_MIN_DEG, Constraints, search_T
from tuning.simulate import Scenario
from tuning.table1 import T_from_iae_d, iae_d_predicted, table1_gains
from tuning.unmodelled import Unmodelled

__all__ = ["Design", "design", "solve", "tradeoff_curve", "METHODS", "DEFAULT_METHOD"]

#: Design methods: ``ude-opt`` (default, docs/tuning.md) and ``paper`` (Table 1 with the T rule of Remark 5).
METHODS = ("ude-opt", "paper")
DEFAULT_METHOD = "ude-opt"
#: Largest reference settling time, in units of the plant's time scale (delay or fastest pole):
#: beyond it the simulations would run for millions of the loop's time constants.
SETTLING_RANGE = (1e-2, 1e3)


def time_scale(model: PlantModel) -> float:
    """The plant's own time scale, s: its delay, else its fastest pole, else ``1/sqrt|b0|``."""
    if model.L > 0:
        return model.L
    poles = np.roots(model.den)
    fast = [abs(p) for p in poles if abs(p) > 1e-12]
    return 1.0 / max(fast) if fast else 1.0 / math.sqrt(abs(model.b0))


def _check_time_scales(model: PlantModel, ref: ReferenceModel, T) -> None:
    """Refuse settling times and T that would make the simulation or the search unbounded."""
    scale = time_scale(model)
    ts = ref.settling_estimate_s
    lo, hi = SETTLING_RANGE[0] * scale, SETTLING_RANGE[1] * scale
    if not lo <= ts <= hi:
        raise SpecError(f"reference settling time {ts:.4g} s is outside [{lo:.3g}, {hi:.3g}] s "
                        f"({SETTLING_RANGE[0]:g} to {SETTLING_RANGE[1]:g} times the plant's time scale {scale:.3g} s)")
    if isinstance(T, (int, float)) and not isinstance(T, bool) and math.isfinite(T) and T > 0:
        if T > 100.0 * ts:
            raise SpecError(f"T = {T:g} s is outside (0, {100 * ts:.3g}] s (100 times the reference settling time)")


def _T_range(model: PlantModel, ref: ReferenceModel) -> tuple[float, float]:
    ts = ref.settling_estimate_s
    return ts / 1000.0, 4.0 * ts


def design(
    model: PlantModel,
    ref: ReferenceModel,
    *,
    method: str | None = None,
    T: float | str | None = None,
    iae_d: float | None = None,
    delta: float = 1.0,
    mu_min: float | None = None,
    pm_min_deg: float = DEFAULT_PM_MIN_DEG,
    dm_min_s: float | None = None,
    gm_min: float = DEFAULT_GM_MIN,
    N: float | None = None,
    tau: float | None = None,
    quantization_deg: float = DEFAULT_QUANTIZATION_DEG,
    effort_noise_max_V: float = DEFAULT_EFFORT_NOISE_MAX_V,
    T_range: tuple[float, float] | None = None,
    max_iter: int = 10,
    tradeoff_points: int = 5,
    scenario: Scenario | None = None,
    uncertainty: Uncertainty | None = None,
    ms_max: float = DEFAULT_MS_MAX,
    noise_max_V: float | None = DEFAULT_EFFORT_NOISE_MAX_V,
    box=None,
    r_step: float = 1.0,
    u_max: float | None = None,
    relax: bool = True,
    seeds=None,
    unmodelled: Unmodelled | None = None,
    as_robust_as: PID2DOF | None = None,
) -> Design:
    """The UDE-based 2-DOF PID: optimized (``ude-opt``, default) or the paper's Table 1 with T given/auto.

    Parameters
    ----------
    model : PlantModel
    ref : ReferenceModel
        Rebuilt for the plant's order when it was made from a settling time. In ``ude-opt``
        it sets the set-point part (beta, gamma fitted to it); in ``paper`` the feedback too.
    method : {"ude-opt", "paper"} or None, optional
        ``None``: ``"paper"`` when ``T`` is a number or ``iae_d`` is given (the paper's design at
        that T), else ``"ude-opt"``. ``"ude-opt"`` minimizes the simulated IAE_d with the true
        delay under ``ms_max``, ``noise_max_V``, PM, DM, both GMs (and ``mu_min``) over the free
        parameters (:mod:`tuning.optimize`). Default ``None``.
    T : float, "auto" or None, optional
        UDE filter time constant in s; ``"auto"`` (or ``None`` with no ``iae_d``) searches
        the smallest T meeting the constraints (Remark 5). Default ``None``.
    iae_d : float or None, optional
        Target IAE_d of eq. (25); gives ``T = iae_d a0m / |b0|``.
    delta : float, optional
        H-infinity level of Theorem 1. Default 1.
    mu_min, pm_min_deg, dm_min_s, gm_min : optional
        Constraints of the automatic choice (see :class:`tuning.search.Constraints`).
        Defaults: none, 30 deg, half the model delay, 2 (what Ms <= 2 guarantees).
    N, tau : float or None, optional
        Derivative filter factor and F lag; ``None`` applies the noise rule of
        :mod:`tuning.filters` (N = 0.1 unless the noise limit needs more).
    quantization_deg : float, optional
        Sensor step, deg. Default 0.04.
    effort_noise_max_V : float, optional
        Effort jump allowed per sensor step, V. Default 1.
    T_range : (float, float) or None, optional
        Search interval, s. Default ``(ts/1000, 4 ts)`` with ts the reference settling time.
    max_iter : int, optional
        Bisection steps of the search. Default 10.
    tradeoff_points : int, optional
        Points of the trade-off curve around the chosen T (auto only; 0 for none). Default 5.
    scenario : Scenario or None, optional
        Simulation scenario; default :func:`tuning.simulate.default_scenario`.
    uncertainty : Uncertainty or None, optional
    ms_max : float, optional
        ``ude-opt``: largest Ms. Default 1.4.
    noise_max_V : float or None, optional
        ``ude-opt``: largest ``max|C_y S| * q``, V per sensor step (``None``: no cap). Default 1.
    box : ((float, float), (float, float)) or None, optional
        ``ude-opt``: ``((b0_lo, b0_hi), (L_lo, L_hi))``, e.g. the 95 % intervals of the identified
        model; the constraints then hold at its four corners too (robust mode). Default ``None``.
    r_step : float, optional
        ``ude-opt``: the commanded set-point step (output units) whose peak effort is reported. Default 1.
    u_max : float or None, optional
        ``ude-opt``: bound on that peak effort (actuator limit, V). Default ``None`` (reported only).
    relax : bool, optional
        ``ude-opt``: when nothing meets the bounds, relax the noise cap, then Ms up to 2 (stated in the
        result); ``False`` returns the best try marked infeasible instead. Default True.
    seeds : list of PID2DOF or None, optional
        ``ude-opt``: extra starting controllers for the solver (e.g. a rule's), besides the Table 1
        row, the classic rules at their constraint-matched member and the global stage. Default none.
    unmodelled : Unmodelled or None, optional
        ``ude-opt``: the dynamics the model leaves out (e.g. ``Unmodelled(lag_s=0.5)``: the process
        is at worst ``model/(0.5 s + 1)``); the constraints hold over it too (with ``reference_is_process``, the Ms
        and noise bounds on its reference, the process, alone). Default ``None``.
    as_robust_as : PID2DOF or None, optional
        ``ude-opt``: a controller (e.g. a rule's) the design must be at least as robust as at every corner of
        the model's uncertainty; its own Ms and noise gain replace ``ms_max`` and ``noise_max_V``
        (:class:`tuning.DesignProblem`). Default ``None``.

    Notes
    -----
    The keywords build a :class:`tuning.DesignProblem` and :func:`solve` it; build the problem
    directly for the seed options (rules, global stage) and to keep it.

    Returns
    -------
    Design

    Raises
    ------
    SpecError
        Invalid arguments.
    NoFeasibleTError
        ``method="paper"``, ``T="auto"`` and no T meets the constraints.
    """
    if not isinstance(model, PlantModel):
        raise SpecError(f"model must be a PlantModel, got {type(model).__name__}")
    constraints = default_constraints(model, pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, mu_min=mu_min,
                                      effort_noise_max_V=effort_noise_max_V, ms_max=ms_max, noise_max_V=noise_max_V)
    problem = DesignProblem(
        model, ref, constraints=constraints,
        uncertainty=ModelUncertainty(box=box, unmodelled=unmodelled, lmi=uncertainty),
        objective=Objective(r_step=r_step, u_max=u_max, delta=delta),
        seeds=Seeds(extra=tuple(seeds or ())), method=method, T=T, iae_d=iae_d, N=N, tau=tau,
        quantization_deg=quantization_deg, scenario=scenario, relax=relax, T_range=T_range, max_iter=max_iter,
        tradeoff_points=tradeoff_points, as_robust_as=as_robust_as)
    return solve(problem)


def solve(problem: DesignProblem) -> Design:
    """The design of ``problem``: ``ude-opt`` (default) or the paper's Table 1 with T given or automatic.

    Parameters
    ----------
    problem : DesignProblem

    Returns
    -------
    Design

    Raises
    ------
    SpecError
        Invalid problem.
    NoFeasibleTError
        ``method="paper"``, ``T="auto"`` and no T meets the constraints.
    """
    if not isinstance(problem, DesignProblem):
        raise SpecError(f"problem must be a tuning.DesignProblem, got {type(problem).__name__}")
    model, T, iae_d = problem.model, problem.T, problem.iae_d
    constraints = problem.constraints
    assert constraints is not None  # DesignProblem fills the defaults
    delta = problem.objective.delta
    quantization_deg = problem.quantization_deg
    ref = problem.ref.for_order(model.order)
    q_rad = math.radians(quantization_deg)
    _check_time_scales(model, ref, T)
    auto = T is None or (isinstance(T, str) and T.lower() == "auto")
    method = problem.method
    if method is None:
        method = DEFAULT_METHOD if (auto and iae_d is None) else "paper"
    if method not in METHODS:
        raise SpecError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "ude-opt":
        if not auto or iae_d is not None:
            raise SpecError("T and iae_d fix the paper's design: give method='paper' (--method paper) or leave T auto")
        from tuning.udeopt import design_ude_opt

        ev, T_eq, notes, optimization = design_ude_opt(replace(problem, ref=ref))
        return Design(pid=ev.pid, T=T_eq, ref=ref, model=model, evaluation=ev, iae_d_predicted=ev.sim.IAE_d,
                      search=None, notes=notes, method="ude-opt", optimization=optimization,
                      seed=optimization.get("seed"))
    uncertainty = problem.uncertainty.lmi
    scenario = problem.scenario
    effort_noise_max_V = constraints.effort_noise_max_V or DEFAULT_EFFORT_NOISE_MAX_V
    N, tau = problem.N, problem.tau

    def make_pid_and_notes(T_val: float) -> tuple[PID2DOF, list[str]]:
        """Table 1 gains at ``T_val`` with N and tau by the noise rule (or as given)."""
        return noise_limited_filters(table1_gains(model, ref, T_val, N=0.1), quantization_rad=q_rad,
                                     effort_noise_max_V=effort_noise_max_V, N=N, tau=tau)

    def make_pid(T_val: float) -> PID2DOF:
        return make_pid_and_notes(T_val)[0]

    search = None
    if iae_d is not None:
        if T is not None:
            raise SpecError("give either T or iae_d, not both")
        T_val = T_from_iae_d(model, ref, iae_d)
    elif auto:
        paper_constraints = Constraints(
            pm_min_deg=constraints.pm_min_deg, dm_min_s=constraints.dm_min_s, gm_min=constraints.gm_min,
            mu_min=constraints.mu_min, effort_noise_max_V=effort_noise_max_V,
        )
        search = search_T(model, make_pid, paper_constraints, delta=delta,
                          T_range=problem.T_range or _T_range(model, ref), uncertainty=uncertainty,
                          max_iter=problem.max_iter, quantization_deg=quantization_deg)
        T_val = search.T
    elif isinstance(T, str):
        try:
            T_val = float(T)
        except ValueError:
            raise SpecError(f"T must be a number or 'auto', got {T!r}") from None
    else:
        T_val = T
    if search is None:
        T_val = positive_number("T", T_val, "T (UDE filter time constant) must be > 0 s")
        if T_val > 100.0 * ref.settling_estimate_s:
            raise SpecError(f"T = {T_val:g} s is outside (0, {100 * ref.settling_estimate_s:.3g}] s "
                            "(100 times the reference settling time)")
    pid, filter_notes = make_pid_and_notes(T_val)
    ev = evaluate(model, pid, delta=delta, scenario=scenario, quantization_deg=quantization_deg, uncertainty=uncertainty)
    if search is not None and problem.tradeoff_points > 0:
        Ts = np.unique(np.concatenate([T_val * np.geomspace(0.5, 3.0, problem.tradeoff_points), [T_val]]))
        search.tradeoff = tradeoff_curve(model, ref, Ts, make_pid, delta=delta, constraints=search.constraints,
                                         quantization_deg=quantization_deg, uncertainty=uncertainty)
    return Design(pid=pid, T=float(T_val), ref=ref, model=model, evaluation=ev,
                  iae_d_predicted=iae_d_predicted(model, ref, T_val), search=search, notes=filter_notes + ev.warnings)


def tradeoff_curve(
    model: PlantModel,
    ref: ReferenceModel,
    Ts,
    make_pid,
    *,
    delta: float = 1.0,
    constraints: Constraints | None = None,
    quantization_deg: float = DEFAULT_QUANTIZATION_DEG,
    uncertainty: Uncertainty | None = None,
) -> list[dict]:
    """Rows ``T, IAE_d, mu_bar, PM_deg, DM_s, GM_lower, GM_upper, Ms, noise_gain, effort_noise_V, TV, stable, feasible``.

    ``IAE_d`` is eq. (25); TV is from the default scenario simulated at the 0.01 s on-board
    period (what the 100 Hz controller would see, and 4x cheaper than the fine step).
    """
    from tuning.simulate import default_scenario

    rows = []
    for T_val in Ts:
        try:
            pid = make_pid(float(T_val))
        except SpecError:
            continue  # no valid Table 1 gains at this T (e.g. Kp <= 0): not a point of the curve
        sc = default_scenario(model, pid)
        sc = Scenario(t_end=sc.t_end, d_time=sc.d_time, r_step=sc.r_step, d_step=sc.d_step, dt_max=0.01)
        ev = evaluate(model, pid, delta=delta, quantization_deg=quantization_deg, uncertainty=uncertainty, scenario=sc)
        m = ev.margins
        fail = constraints.margin_failures(m) if constraints else []
        if constraints and constraints.mu_min is not None and (ev.mu_bar is None or ev.mu_bar < constraints.mu_min):
            fail.append("mu_bar")
        rows.append({
            "T": float(T_val), "IAE_d": iae_d_predicted(model, ref, float(T_val)), "mu_bar": ev.mu_bar,
            "PM_deg": m.pm_deg, "DM_s": m.dm_s, "GM_lower": m.gm_lower, "GM_upper": m.gm_upper, "Ms": m.ms,
            "noise_gain": m.noise_gain, "effort_noise_V": m.effort_noise_V, "TV": ev.sim.TV,
            "Kp": pid.Kp, "N": pid.N, "tau": pid.tau, "stable": m.stable, "feasible": not fail,
        })
    return rows
