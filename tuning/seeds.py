"""Starting points of the ``ude-opt`` solver: the classic rules at the constraint-matched gain, and a global stage.

A local solver (SLSQP) ends in the basin of its start. Two sources of starts cover the
basins a Table 1 row alone misses (docs/tuning.md, "ude-opt: seeds"):

- **the rules** (ZN, AMIGO, SIMC, IMC of :mod:`tuning.classic`), each detuned along its own
  family to the fastest member that meets the bounds (SIMC's ``tau_c``, IMC's ``lambda``,
  the proportional gain of ZN and AMIGO): :func:`rule_families`, :func:`match_family`;
- **a global stage**: a coarse grid of (Ti, Td, N) in log space; for each, the largest
  proportional gain that keeps the pointwise Ms, noise and gain-margin bounds on the shared
  frequency grid, found for all grid points at once; the points ranked by the integrated error
  ``Ti/|Kp|`` (equal to IAE_d for a well-damped loop), checked in full (PM, DM, Nyquist) in
  that order: :func:`grid_seeds`.

Both work on the solver's own corner set and constraint vector (:mod:`tuning.optimize`), so a
seed called feasible here is a feasible point of the solver's problem.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

import numpy as np

from identification.models import PlantModel
from tuning.classic import imc_at, simc_at
from tuning.errors import SpecError
from tuning.pid import PID2DOF

__all__ = ["rule_families", "match_family", "grid_seeds", "RULE_FAMILY_RANGE"]

#: Detuning range of a rule's family: ``k`` in ``[RULE_FAMILY_RANGE, 1]``, 1 the rule as published.
RULE_FAMILY_RANGE = 1e-3
_MATCH_STEPS = 14


def rule_families(model: PlantModel) -> dict[str, Callable[[float], PID2DOF]]:
    """Per applicable rule, ``k -> PID2DOF`` for ``k`` in (0, 1]: the rule detuned by ``k`` (1: as published).

    SIMC: ``tau_c = theta / k``; IMC: ``lambda = lambda_0 / k``; ZN and AMIGO (no tuning knob):
    ``Kp`` times ``k``, ``Ti`` and ``Td`` as the rule gives them. Rules that do not apply to the
    model's class are left out (:func:`tuning.classic.classic_tunings` says why).
    """
    from tuning.classic import classic_tunings

    out: dict[str, Callable[[float], PID2DOF]] = {}
    for c in classic_tunings(model):
        if not c.applicable or c.pid is None:
            continue
        out[c.method] = _family(model, c.method, c.pid)
    return out


def _family(model: PlantModel, method: str, pid: PID2DOF) -> Callable[[float], PID2DOF]:
    if method == "simc":
        return lambda k: simc_at(model, 1.0 / k)
    if method == "imc":
        return lambda k: imc_at(model, 1.0 / k)
    return lambda k: replace(pid, Kp=pid.Kp * k)


def match_family(family: Callable[[float], PID2DOF], feasible: Callable[[PID2DOF], bool]) -> tuple[float, PID2DOF] | None:
    """The largest ``k`` in ``[RULE_FAMILY_RANGE, 1]`` whose member is ``feasible`` (bisection in log k), or None.

    ``k = 1`` is taken when it is feasible; otherwise the bracket is the largest feasible point of a
    coarse scan downwards and the infeasible one above it.
    """
    def ok(k: float) -> PID2DOF | None:
        try:
            p = family(k)
        except SpecError:
            return None
        return p if feasible(p) else None

    p1 = ok(1.0)
    if p1 is not None:
        return 1.0, p1
    hi, lo, p_lo = 1.0, None, None
    for k in np.geomspace(1.0, RULE_FAMILY_RANGE, 7)[1:]:
        p = ok(float(k))
        if p is not None:
            lo, p_lo = float(k), p
            break
        hi = float(k)
    if lo is None or p_lo is None:
        return None
    for _ in range(_MATCH_STEPS):
        mid = math.sqrt(lo * hi)
        p = ok(mid)
        if p is not None:
            lo, p_lo = mid, p
        else:
            hi = mid
    return lo, p_lo


def grid_seeds(cset, lim, scale: float, sign: float, kp_ref: float, full_check: Callable[[PID2DOF], bool], *,
               keep: int = 1, n_ti: int = 10, n_td: int = 7, n_kp: int = 25, refine: int = 8) -> list[PID2DOF]:
    """The global stage: up to ``keep`` feasible PIDs of least ``Ti/|Kp|`` over a (Ti, Td, N) grid (module doc).

    Parameters
    ----------
    cset : tuning.optimize._CornerSet
        The solver's corners on its shared frequency grid.
    lim : tuning.optimize.Limits
        The bounds at the current relaxation level.
    scale : float
        The loop's time scale, s (the grid spans ``Ti`` in [0.3, 300] and ``Td`` in [0.03, 3] of it).
    sign : float
        Sign of the plant's gain (of ``Kp``).
    kp_ref : float
        A stabilizing gain's magnitude: ``Kp`` is scanned over ``[1e-3, 1e2] kp_ref``.
    full_check : callable
        ``pid -> bool``: every constraint of the solver (PM, DM, Nyquist stability) at every corner.
    keep, n_ti, n_td, n_kp, refine : int, optional
        Seeds returned; grid sizes (``n_td`` includes Td = 0, a PI); bisection steps on the
        largest feasible ``Kp``. Defaults 1, 10, 7, 25, 8. (No lead F on the grid: the solver
        refines it from ``alpha = tau``.)

    Returns
    -------
    list of PID2DOF
    """
    sub = slice(None, None, 2)  # every other grid frequency: a coarse stage, the solver refines
    w = cset.w[sub]
    P = cset.P[:, sub]
    ti = np.geomspace(0.3 * scale, 300.0 * scale, n_ti)
    td = np.concatenate([[0.0], np.geomspace(0.03 * scale, 3.0 * scale, n_td - 1)])
    nn = np.array([0.1, 0.5])
    TI, TD, NN = (a.ravel() for a in np.meshgrid(ti, td, nn, indexing="ij"))
    keepc = (TD > 0) | (NN == nn[0])  # a PI has no N: one copy of it
    TI, TD, NN = TI[keepc], TD[keepc], NN[keepc]
    s = 1j * w
    # The controller over Kp: Kp * shape(jw), shape = 1 + 1/(Ti s) + Td s/(N Td s + 1).
    with np.errstate(divide="ignore", invalid="ignore"):
        shape = 1.0 + 1.0 / (TI[:, None] * s[None, :]) + np.where(
            TD[:, None] > 0, TD[:, None] * s[None, :] / (NN[:, None] * TD[:, None] * s[None, :] + 1.0), 0.0)
    hf_shape = np.where(TD > 0, 1.0 + 1.0 / NN, 1.0)
    ms_scale, noise_scale = np.ravel(cset.ms_scale), np.ravel(cset.noise_scale)  # each corner's bounds over the nominal's
    if ms_scale.size != P.shape[0]:
        ms_scale = np.broadcast_to(ms_scale, P.shape[0])
    if noise_scale.size != P.shape[0]:
        noise_scale = np.broadcast_to(noise_scale, P.shape[0])
    noise_on = math.isfinite(lim.noise_max_V)

    def ok(kp: np.ndarray) -> np.ndarray:
        """Pointwise Ms, noise and GM-segment bounds at every corner, per candidate (kp per candidate)."""
        C = sign * kp[:, None] * shape  # (cand, w)
        good = np.ones(len(kp), dtype=bool)
        for j in range(P.shape[0]):
            Lj = C * P[j][None, :]
            S = 1.0 / (1.0 + Lj)
            good &= np.max(np.abs(S), axis=1) <= lim.ms_max * ms_scale[j]
            if noise_on:
                good &= np.max(np.abs(C * S), axis=1) * lim.q_rad <= lim.noise_max_V * noise_scale[j]
            lo, hi = -lim.gm_min, -1.0 / lim.gm_min
            x, y = Lj.real, Lj.imag
            dx = np.where(x < lo, lo - x, np.where(x > hi, x - hi, 0.0))
            good &= np.min(np.hypot(dx, y), axis=1) >= lim.gm_margin
        if noise_on:
            good &= kp * hf_shape * lim.q_rad <= lim.noise_max_V * float(np.min(noise_scale))
        return good

    kps = kp_ref * np.geomspace(1e-3, 1e2, n_kp)
    feas = np.stack([ok(np.full(len(TI), k)) for k in kps], axis=1)  # (cand, kp)
    # The largest feasible Kp of the scan, then bisection between it and the next (infeasible) one.
    any_ok = feas.any(axis=1)
    last = np.where(any_ok, n_kp - 1 - np.argmax(feas[:, ::-1], axis=1), -1)
    idx = np.nonzero(any_ok)[0]
    if not len(idx):
        return []
    lo = np.log(kps[last[idx]])
    hi = np.log(np.where(last[idx] + 1 < n_kp, kps[np.minimum(last[idx] + 1, n_kp - 1)], kps[-1] * 10.0))
    shape, hf_shape, TI, TD, NN = shape[idx], hf_shape[idx], TI[idx], TD[idx], NN[idx]  # ok() reads these
    for _ in range(refine):
        mid = 0.5 * (lo + hi)
        g = ok(np.exp(mid))
        lo, hi = np.where(g, mid, lo), np.where(g, hi, mid)
    kp = np.exp(lo)
    order = np.argsort(TI / kp)
    out: list[PID2DOF] = []
    for i in order[:8 * keep]:
        try:
            p = PID2DOF(Kp=float(sign * kp[i]), Ti=float(TI[i]), Td=float(TD[i]), beta=1.0, gamma=0.0,
                        N=float(NN[i]) if TD[i] > 0 else 0.1)
        except SpecError:
            continue
        if full_check(p):
            out.append(p)
            if len(out) >= keep:
                break
    return out
