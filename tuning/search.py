"""Remark 5: the search in T, and the trade-off curve between disturbance rejection and robustness.

Rule (docs/tuning.md): the SMALLEST T (best disturbance rejection, eq. (25)) such that
the loop is stable with the true delay and ``PM >= pm_min``, ``DM >= dm_min``, lower
and upper gain margins at least ``gm_min`` (``gm_lower <= 1/gm_min``,
``gm_upper >= gm_min``), ``mu_bar >= mu_min`` (when given) and the effort noise within
its limit. A coarse log-spaced scan finds the first feasible grid point, then a
bisection on log T between it and the infeasible point below refines it; the LMI is
solved only where the margins already pass.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from identification.models import PlantModel
from tuning.errors import InfeasibleError, LmiSolveError, NoFeasibleTError, SpecError
from tuning.lmi import Uncertainty, mu_bar
from tuning.margins import Margins, loop_margins
from tuning.pid import PID2DOF

__all__ = ["Constraints", "SearchResult", "search_T", "margins_of_ms", "DEFAULT_PM_MIN_DEG", "DEFAULT_GM_MIN", "DEFAULT_DM_MIN_FRACTION",
           "DEFAULT_MS_MAX"]

DEFAULT_PM_MIN_DEG = 30.0
DEFAULT_GM_MIN = 2.0
#: Default bound on the maximum sensitivity of the ``ude-opt`` design.
DEFAULT_MS_MAX = 1.4
#: Default delay margin: this fraction of the model's delay (extra delay tolerated).
DEFAULT_DM_MIN_FRACTION = 0.5


@dataclass(frozen=True)
class Constraints:
    """Robustness constraints of a design (all with the true delay): one type for the design and the push gate.

    Parameters
    ----------
    pm_min_deg : float, optional
        Minimum phase margin, deg. Default 30.
    dm_min_s : float, optional
        Minimum delay margin, s. Default 0 (``design`` passes half the model delay).
    gm_min : float, optional
        Minimum gain margin factor both ways (>= 1). Default 2 (6 dB).
    mu_min : float or None, optional
        Minimum mu_bar of Theorem 1; ``None`` does not constrain it. Default ``None``.
    effort_noise_max_V : float or None, optional
        Largest effort jump per sensor step ``hf_gain * q``, V (the paper mode's noise rule);
        ``None`` does not constrain it.
    ms_max : float or None, optional
        Largest maximum sensitivity ``max|S|``; ``None`` does not constrain it (``ude-opt`` uses 1.4).
    noise_max_V : float or None, optional
        Largest noise gain ``max|C_y S|`` times the sensor step ``q``, V per step (the ``ude-opt``
        bound); ``None`` does not constrain it.

    Notes
    -----
    The gain margins are bounded both ways by one factor: ``GM_lower <= gm_lower_max = 1/gm_min``
    and ``GM_upper >= gm_upper_min = gm_min``.
    """

    pm_min_deg: float = DEFAULT_PM_MIN_DEG
    dm_min_s: float = 0.0
    gm_min: float = DEFAULT_GM_MIN
    mu_min: float | None = None
    effort_noise_max_V: float | None = None
    ms_max: float | None = None
    noise_max_V: float | None = None

    @property
    def gm_lower_max(self) -> float:
        """Largest allowed lower gain margin (a reduction factor), ``1/gm_min``."""
        return 1.0 / self.gm_min

    @property
    def gm_upper_min(self) -> float:
        """Smallest allowed upper gain margin (an increase factor), ``gm_min``."""
        return self.gm_min

    def __post_init__(self) -> None:
        for name in ("pm_min_deg", "dm_min_s", "gm_min"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise SpecError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.gm_min < 1.0:
            raise SpecError(f"gm_min must be >= 1 (a factor), got {self.gm_min}")
        if self.mu_min is not None and not (math.isfinite(self.mu_min) and self.mu_min > 0):
            raise SpecError(f"mu_min must be > 0, got {self.mu_min!r}")
        for name in ("ms_max", "noise_max_V", "effort_noise_max_V"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and v > 0 and not math.isnan(v)):
                raise SpecError(f"{name} must be > 0 (or None), got {v!r}")
        if self.ms_max is not None and self.ms_max <= 1.0:
            raise SpecError(f"ms_max must be > 1 (|S| >= 1 somewhere for any loop), got {self.ms_max}")

    def margin_failures(self, m: Margins, *, rtol: float = 1e-9) -> list[str]:
        """Names (with values) of the margin constraints ``m`` violates (beyond ``rtol``)."""
        out = []
        if not m.stable:
            return [f"closed loop unstable ({m.rhp_closed_loop_poles} closed-loop RHP poles)"]
        if m.pm_deg < self.pm_min_deg * (1 - rtol):
            out.append(f"PM ({_below(m.pm_deg, self.pm_min_deg)} < {self.pm_min_deg:g} deg)")
        if m.dm_s < self.dm_min_s * (1 - rtol):
            out.append(f"DM ({_below(m.dm_s, self.dm_min_s)} < {self.dm_min_s:.4g} s)")
        if m.gm_lower > self.gm_lower_max * (1 + rtol):
            out.append(f"GM_lower ({_below(m.gm_lower, self.gm_lower_max)} > 1/{self.gm_min:g})")
        if m.gm_upper < self.gm_upper_min * (1 - rtol):
            out.append(f"GM_upper ({_below(m.gm_upper, self.gm_upper_min)} < {self.gm_min:g})")
        if self.effort_noise_max_V is not None and m.effort_noise_V > self.effort_noise_max_V * (1 + rtol):
            out.append(f"effort_noise ({_below(m.effort_noise_V, self.effort_noise_max_V)} > {self.effort_noise_max_V:g} V)")
        if self.ms_max is not None and m.ms > self.ms_max * (1 + rtol):
            out.append(f"Ms ({_below(m.ms, self.ms_max)} > {self.ms_max:g})")
        if self.noise_max_V is not None:
            nv = m.noise_gain * math.radians(m.quantization_deg)
            if nv > self.noise_max_V * (1 + rtol):
                out.append(f"noise ({_below(nv, self.noise_max_V)} > {self.noise_max_V:g} V per sensor step)")
        return out

    def to_dict(self) -> dict:
        return asdict(self)


def margins_of_ms(ms_max: float) -> tuple[float, float]:
    """The phase margin (deg) and gain margin factor every loop with ``max|S| <= ms_max`` has.

    The Nyquist curve stays outside the circle of radius ``1/Ms`` about -1, so
    ``PM >= 2 asin(1/(2 Ms))`` and ``GM >= Ms/(Ms - 1)`` (Åström & Murray, *Feedback Systems*, §12.2):
    Ms 1.4 gives 41.8 deg and 3.5, Ms 2 gives 29.0 deg and 2.
    """
    if not (math.isfinite(ms_max) and ms_max > 1):
        raise SpecError(f"ms_max must be a finite number > 1, got {ms_max!r}")
    return math.degrees(2.0 * math.asin(1.0 / (2.0 * ms_max))), ms_max / (ms_max - 1.0)


def _below(value: float, limit: float) -> str:
    """``value`` with enough digits to differ from ``limit`` (no "2 < 2" rounding artefacts)."""
    for digits in range(3, 12):
        text = f"{value:.{digits}g}"
        if float(text) != float(f"{limit:.{digits}g}"):
            return text
    return repr(float(value))


@dataclass
class SearchResult:
    """Outcome of the search in T.

    Attributes
    ----------
    T : float
        Chosen T, s.
    binding : list of str
        Constraints violated just below T (what stops a smaller T).
    T_range : tuple of float
        Searched interval, s.
    history : list of dict
        Every T tried: ``T, feasible, failed``.
    lmi_solves : int
    tradeoff : list of dict
        Rows ``T, IAE_d, mu_bar, PM_deg, DM_s, GM_lower, GM_upper, Ms, noise_gain,
        effort_noise_V, TV, stable, feasible`` (filled by ``design``).
    constraints : Constraints
    """

    T: float
    binding: list[str]
    T_range: tuple[float, float]
    history: list[dict]
    lmi_solves: int
    constraints: Constraints
    tradeoff: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "T": self.T, "binding": self.binding, "T_range": list(self.T_range), "history": self.history,
            "lmi_solves": self.lmi_solves, "constraints": self.constraints.to_dict(), "tradeoff": self.tradeoff,
        }


def search_T(
    model: PlantModel,
    make_pid: Callable[[float], PID2DOF],
    constraints: Constraints,
    *,
    delta: float = 1.0,
    T_range: tuple[float, float],
    uncertainty: Uncertainty | None = None,
    grid_points: int = 8,
    max_iter: int = 10,
    quantization_deg: float = 0.04,
) -> SearchResult:
    """Smallest T in ``T_range`` meeting ``constraints`` (see the module docstring).

    Parameters
    ----------
    model : PlantModel
    make_pid : callable
        ``make_pid(T) -> PID2DOF``, the controller designed at T.
    constraints : Constraints
    delta : float, optional
        H-infinity level for mu_bar. Default 1.
    T_range : (float, float)
        Search interval (s), ``0 < low < high``.
    uncertainty : Uncertainty or None, optional
    grid_points : int, optional
        Coarse log-spaced scan points. Default 8.
    max_iter : int, optional
        Bisection steps on log T after the scan (each halves the bracket). Default 10.
    quantization_deg : float, optional

    Returns
    -------
    SearchResult

    Raises
    ------
    NoFeasibleTError
        If no scanned T meets the constraints (the message gives what fails at the largest T).
    """
    lo, hi = (float(v) for v in T_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise SpecError(f"T_range must satisfy 0 < low < high, got {T_range!r}")
    history: list[dict] = []
    solves = 0

    def failures(T: float) -> list[str]:
        nonlocal solves
        try:
            pid = make_pid(T)
        except SpecError as exc:
            return [f"gains ({exc})"]
        fail = constraints.margin_failures(loop_margins(model, pid, quantization_deg=quantization_deg))
        if not fail and constraints.mu_min is not None:
            solves += 1
            try:
                mu = mu_bar(model, pid, delta, uncertainty=uncertainty).mu_bar
                if mu < constraints.mu_min:
                    fail.append(f"mu_bar ({mu:.3g} < {constraints.mu_min:g})")
            except (InfeasibleError, LmiSolveError) as exc:
                fail.append(f"mu_bar (no certificate: {exc})")
        history.append({"T": T, "feasible": not fail, "failed": fail})
        return fail

    grid = np.geomspace(lo, hi, grid_points)
    first = None
    below_fail: list[str] = []
    for i, T in enumerate(grid):
        f = failures(float(T))
        if not f:
            first = i
            break
        below_fail = f
    if first is None:
        raise NoFeasibleTError(
            f"no T in [{lo:.3g}, {hi:.3g}] s meets the constraints; at T={hi:.3g} s: {'; '.join(below_fail)} "
            "(at large T the loop is set by the reference model: try a longer settling time or relax the constraints)"
        )
    if first == 0:
        return SearchResult(T=float(grid[0]), binding=["T_range (the smallest T searched already meets all constraints)"],
                            T_range=(lo, hi), history=history, lmi_solves=solves, constraints=constraints)
    bad, good = float(grid[first - 1]), float(grid[first])
    for _ in range(max_iter):
        mid = math.sqrt(bad * good)
        f = failures(mid)
        if f:
            bad, below_fail = mid, f
        else:
            good = mid
    return SearchResult(T=good, binding=below_fail, T_range=(lo, hi),
                        history=history, lmi_solves=solves, constraints=constraints)
