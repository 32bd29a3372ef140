"""The ``ude-opt`` design: seeds, the constrained optimization, its independent check, the set-point fit.

See :mod:`tuning.optimize` for the problem and docs/tuning.md ("ude-opt") for the rules.
"""

from __future__ import annotations

import math

import numpy as np

from identification.models import PlantModel
from tuning.assessment import evaluate
from tuning.errors import SpecError
from tuning.filters import noise_limited_filters
from tuning.margins import Margins, loop_margins
from tuning.optimize import box_corners, fit_setpoint, optimize_feedback
from tuning.pid import PID2DOF
from tuning.reference import ReferenceModel
from tuning.search import Constraints
from tuning.table1 import table1_gains

__all__ = ["design_ude_opt"]

#: A constraint within this relative distance of its bound is reported as binding.
_BINDING = 0.01
#: Re-solves with a tightened bound when the independent check finds one exceeded.
_RECHECKS = 2


def _seeds(model: PlantModel, ref: ReferenceModel, q_rad: float, noise_max_V: float | None,
           ms_max: float) -> list[PID2DOF]:
    """Stabilizing starting controllers: the best Table 1 design over a T grid, and SIMC where it applies.

    When no Table 1 design of ``ref`` comes near ``ms_max`` (an unstable plant, where a local
    solver from a far seed stops at a relaxed bound), the grid is repeated with faster and
    slower reference models (``a0m`` x 1/4 ... 4): they shape the feedback of the row too.
    """
    from tuning.classic import classic_tunings

    out: list[PID2DOF] = []
    others = []
    for k in (1.0, 0.5, 2.0, 0.25, 4.0):
        r = ref if k == 1.0 else ReferenceModel(a0m=ref.a0m * k, a1m=None if ref.a1m is None else ref.a1m * math.sqrt(k))
        ts = r.settling_estimate_s
        scored = []
        for T in np.geomspace(ts / 300.0, 2.0 * ts, 9):
            try:
                pid = noise_limited_filters(table1_gains(model, r, float(T), N=0.1), quantization_rad=q_rad,
                                            effort_noise_max_V=noise_max_V or 1e9)[0]
            except SpecError:
                continue
            m = loop_margins(model, pid)
            if m.stable:
                near = m.ms <= 1.0 + 1.3 * (ms_max - 1.0)  # phase 1 of the solver pulls these in
                scored.append((not near, abs(pid.Ti / pid.Kp) if near else m.ms, pid))
        scored.sort(key=lambda s: (s[0], s[1]))
        if k == 1.0:
            out += [pid for _, _, pid in scored[:1]]
            if scored and not scored[0][0]:
                break
        else:
            others += scored
    if others:
        # The user's reference gave no seed near the bound: the best of the others too (the solver
        # runs from each and keeps the better), e.g. on an unstable plant.
        others.sort(key=lambda s: (s[0], s[1]))
        out.append(others[0][2])
    for simc_pid in (c.pid for c in classic_tunings(model, ["simc"]) if c.applicable):
        assert simc_pid is not None  # an applicable tuning carries its PID
        if loop_margins(model, simc_pid).stable:
            out.append(simc_pid)
    return out


def _binding(m: Margins, c: Constraints) -> list[str]:
    """Constraints within 1 % of their bound at the design (what stops a faster loop)."""
    out = []
    if c.ms_max is not None and m.ms >= c.ms_max * (1 - _BINDING):
        out.append(f"Ms ({m.ms:.4g}, limit {c.ms_max:g})")
    if c.noise_max_V is not None:
        nv = m.noise_gain * math.radians(m.quantization_deg)
        if nv >= c.noise_max_V * (1 - _BINDING):
            out.append(f"noise ({nv:.4g} V per sensor step, limit {c.noise_max_V:g})")
    if m.pm_deg <= c.pm_min_deg * (1 + _BINDING):
        out.append(f"PM ({m.pm_deg:.4g} deg, limit {c.pm_min_deg:g})")
    if c.dm_min_s > 0 and m.dm_s <= c.dm_min_s * (1 + _BINDING):
        out.append(f"DM ({m.dm_s:.4g} s, limit {c.dm_min_s:.4g})")
    if m.gm_lower >= c.gm_lower_max * (1 - _BINDING):
        out.append(f"GM_lower ({m.gm_lower:.4g}, limit {c.gm_lower_max:.4g})")
    if m.gm_upper <= c.gm_upper_min * (1 + _BINDING):
        out.append(f"GM_upper ({m.gm_upper:.4g}, limit {c.gm_upper_min:g})")
    return out


def _margin_dict(m: Margins) -> dict:
    return {"stable": m.stable, "Ms": m.ms, "PM_deg": m.pm_deg, "DM_s": m.dm_s, "GM_lower": m.gm_lower,
            "GM_upper": m.gm_upper, "noise_gain": m.noise_gain,
            "noise_V": m.noise_gain * math.radians(m.quantization_deg)}


def design_ude_opt(
    model: PlantModel,
    ref: ReferenceModel,
    *,
    delta: float,
    mu_min: float | None,
    pm_min_deg: float,
    dm_min_s: float,
    gm_min: float,
    ms_max: float,
    noise_max_V: float | None,
    quantization_deg: float,
    box,
    r_step: float,
    u_max: float | None,
    scenario,
    uncertainty,
    relax: bool = True,
    seeds=None,
):
    """The ``ude-opt`` design (called by :func:`tuning.design`; arguments as there).

    Returns
    -------
    (Evaluation, float, list of str, dict)
        The evaluation of the chosen controller, the UDE T equivalent (s), notes, and the
        ``optimization`` record; :func:`tuning.design` wraps them in a ``Design``.
    """
    base = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, mu_min=mu_min, ms_max=ms_max,
                       noise_max_V=noise_max_V)
    if box is not None:
        box = _check_box(model, box)
    if u_max is not None and not (math.isfinite(u_max) and u_max > 0):
        raise SpecError(f"u_max must be a finite effort > 0, got {u_max!r}")
    q_rad = math.radians(quantization_deg)
    extra = [p.realised(0.01) for p in (seeds or []) if loop_margins(model, p.realised(0.01)).stable]
    seeds = _seeds(model, ref, q_rad, noise_max_V, ms_max) + extra
    if not seeds:
        raise SpecError(f"no stabilizing starting controller for {model.describe()} (Table 1 over T and SIMC)")
    notes: list[str] = []
    target_ms, target_noise = ms_max, noise_max_V
    target_pm, target_dm, gm_margin = pm_min_deg, dm_min_s, 0.01
    corners = box_corners(model, box)
    tries = []
    for _attempt in range(_RECHECKS + 1 + (4 if mu_min is not None else 0)):
        res = optimize_feedback(model, seeds, ms_max=target_ms, noise_max_V=target_noise, pm_min_deg=target_pm,
                                dm_min_s=target_dm, gm_min=gm_min, quantization_deg=quantization_deg, box=box,
                                relax=relax, gm_margin=gm_margin)
        # The independent check against the user's bounds (or their relaxed levels), not the solver's
        # tightened targets: python-control margins on the 5000-point grid, Nyquist stability.
        user_ms, user_noise = _user_bounds(res.limits, target_ms, target_noise, ms_max, noise_max_V)
        lim = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, ms_max=user_ms,
                          noise_max_V=user_noise)
        checks = {name: loop_margins(m, res.pid, quantization_deg=quantization_deg) for name, m in corners}
        fails = {name: lim.margin_failures(m, rtol=5e-4) for name, m in checks.items()}
        tries.append({"ms_target": target_ms, "noise_target": target_noise, "iae_d": res.iae_d_surrogate,
                      "failures": {k: v for k, v in fails.items() if v}})
        if not res.feasible or not any(fails.values()):
            if mu_min is None or not res.feasible:
                break
            from tuning.lmi import mu_bar as _mu
            from tuning.errors import InfeasibleError, LmiSolveError

            try:
                mu = _mu(model, res.pid, delta, uncertainty=uncertainty).mu_bar
            except (InfeasibleError, LmiSolveError):
                mu = 0.0
            if mu >= mu_min:
                break
            notes.append(f"mu_bar {mu:.3g} below mu_min {mu_min:g} at Ms {target_ms:.3g}: Ms bound tightened")
            target_ms = 1.0 + (target_ms - 1.0) * 0.85
            continue
        # Tighten what the dense check found exceeded by the excess, and solve again.
        worst_ms = max(m.ms for m in checks.values())
        if worst_ms > user_ms * (1 + 5e-4):
            target_ms = 1.0 + (target_ms - 1.0) * (user_ms - 1.0) / (worst_ms - 1.0) * 0.999
        if target_noise is not None and user_noise is not None:
            worst_n = max(m.noise_gain * q_rad for m in checks.values())
            if worst_n > user_noise * (1 + 5e-4):
                target_noise = target_noise * user_noise / worst_n * 0.999
        # Margins the grid missed (interpolated crossovers, a phase crossing between grid points): a safety
        # distance from the bound for the next solve.
        worst_pm = min(m.pm_deg for m in checks.values())
        if worst_pm < pm_min_deg:
            target_pm = target_pm + (pm_min_deg - worst_pm) + 0.1
        worst_dm = min(m.dm_s for m in checks.values())
        if dm_min_s > 0 and worst_dm < dm_min_s:
            target_dm = target_dm * dm_min_s / max(worst_dm, 1e-9 * dm_min_s) * 1.001
        if any(m.gm_upper < gm_min * (1 - 5e-4) or m.gm_lower > (1 / gm_min) * (1 + 5e-4) for m in checks.values()):
            gm_margin *= 4.0
    pid, sp = fit_setpoint(model, res.pid, ref, r_step=r_step, u_max=u_max)
    if u_max is not None and sp["u_peak"] > u_max * (1 + 1e-3):
        notes.append(f"peak effort {sp['u_peak']:.3g} for the {r_step:g} step exceeds u_max {u_max:g} even with "
                     "beta = gamma = 0 (the integral alone): command a smaller step or accept saturation")
    ev = evaluate(model, pid, delta=delta, scenario=scenario, quantization_deg=quantization_deg,
                  uncertainty=uncertainty)
    checks = {name: loop_margins(m, pid, quantization_deg=quantization_deg) for name, m in corners}
    user_ms, user_noise = _user_bounds(res.limits, target_ms, target_noise, ms_max, noise_max_V)
    reported = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, mu_min=mu_min,
                           ms_max=user_ms, noise_max_V=user_noise)
    failures = {name: reported.margin_failures(m, rtol=2e-3) for name, m in checks.items()}
    if mu_min is not None and (ev.mu_bar is None or ev.mu_bar < mu_min):
        failures.setdefault("nominal", []).append(f"mu_bar ({ev.mu_bar} < {mu_min:g})")
    feasible = res.feasible and not any(failures.values())
    slack = {name: m.ms / user_ms for name, m in checks.items()}
    binding_corner = max(slack, key=slack.__getitem__)
    binding = _binding(checks[binding_corner], reported)
    if res.relaxed:
        notes.append("relaxed to find a design: " + "; ".join(res.relaxed))
    if not feasible:
        notes.append("INFEASIBLE: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in failures.items() if v))
    if res.structure == "free":
        notes.append(f"feedback gains freed within the 2-DOF structure: the Table 1 row reached IAE_d "
                     f"{res.table1_iae_d:.4g}, free gains {res.free_iae_d:.4g} (sampled-loop figures)")
    T_eq = abs(ref.a0m * pid.Ti / (model.b0 * pid.Kp))
    w_ms = ev.margins
    optimization = {
        "structure": res.structure, "params": res.params, "feasible": feasible, "relaxed": list(res.relaxed),
        "constraints": base.to_dict(), "met": reported.to_dict(), "binding": binding,
        "binding_corner": binding_corner, "robust": box is not None,
        "box": None if box is None else {"b0": list(box[0]), "L": list(box[1])},
        "corners": {name: _margin_dict(m) for name, m in checks.items()},
        "failures": {k: v for k, v in failures.items() if v},
        "Mt": res.corners["nominal"]["Mt"], "iae_d_sampled": res.iae_d_surrogate,
        "table1_iae_d_sampled": res.table1_iae_d, "free_iae_d_sampled": res.free_iae_d,
        "setpoint_fit": sp, "u_max": u_max, "r_step": r_step, "evaluations": res.evaluations, "tries": tries,
        "T_equivalent": T_eq,
    }
    del w_ms
    return ev, float(T_eq), notes + res.notes + ev.warnings, optimization


def _user_bounds(limits, target_ms: float, target_noise, ms_max: float, noise_max_V):
    """The user's Ms and noise bounds at the relaxation level the solver used (not its tightened targets)."""
    relaxed_ms = limits.ms_max > target_ms * (1 + 1e-12)
    ms = limits.ms_max if relaxed_ms else ms_max
    if noise_max_V is None or math.isinf(limits.noise_max_V):
        return ms, None
    return ms, noise_max_V * limits.noise_max_V / target_noise


def _check_box(model: PlantModel, box):
    try:
        (b_lo, b_hi), (l_lo, l_hi) = box
        b_lo, b_hi, l_lo, l_hi = (float(v) for v in (b_lo, b_hi, l_lo, l_hi))
    except (TypeError, ValueError):
        raise SpecError(f"box must be ((b0_lo, b0_hi), (L_lo, L_hi)), got {box!r}") from None
    if not all(math.isfinite(v) for v in (b_lo, b_hi, l_lo, l_hi)):
        raise SpecError(f"box must be finite, got {box!r}")
    if not (b_lo <= model.b0 <= b_hi) or b_lo * b_hi <= 0:
        raise SpecError(f"box b0 interval [{b_lo:g}, {b_hi:g}] must contain b0 = {model.b0:g} and not 0")
    if not (0 <= l_lo <= model.L <= l_hi):
        raise SpecError(f"box L interval [{l_lo:g}, {l_hi:g}] must contain L = {model.L:g} and be >= 0")
    return (b_lo, b_hi), (l_lo, l_hi)
