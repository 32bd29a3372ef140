"""The ``ude-opt`` design: seeds, the constrained optimization, its independent check, the set-point fit.

See :mod:`tuning.optimize` for the problem and docs/tuning.md ("ude-opt") for the rules.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from identification.models import PlantModel
from tuning.assessment import evaluate
from tuning.errors import SpecError
from tuning.filters import noise_limited_filters
from tuning.margins import Margins, loop_margins, loop_stability
from tuning.optimize import (STABILITY_MS, box_corners, controller_response, crossover_scale, fit_setpoint,
                             optimize_feedback, plant_response, process_index, refined_peaks, single_threaded_blas)
from tuning.pid import PID2DOF
from tuning.problem import DesignProblem
from tuning.reference import ReferenceModel
from tuning.search import Constraints
from tuning.table1 import table1_gains

__all__ = ["design_ude_opt"]

#: A constraint within this relative distance of its bound is reported as binding.
_BINDING = 0.01
#: Re-solves with a tightened bound when the independent check finds one exceeded.
_RECHECKS = 2
#: Relative tolerance of the bounds the design reports met (the session's gate uses the same).
_REPORT_RTOL = 2e-3


def _seeds(model: PlantModel, ref: ReferenceModel, q_rad: float, noise_max_V: float | None,
           ms_max: float) -> list[tuple[str, PID2DOF]]:
    """The Table 1 starting controllers: the best Table 1 design of ``ref`` over a T grid (``table1``).

    The classic rules and the global stage enter in :func:`tuning.optimize.optimize_feedback`, at the bounds.

    When no Table 1 design of ``ref`` comes near ``ms_max`` (an unstable plant, where a local
    solver from a far seed stops at a relaxed bound), the grid is repeated with faster and
    slower reference models (``a0m`` x 1/4 ... 4): they shape the feedback of the row too.
    """
    out: list[tuple[str, PID2DOF]] = []
    others: list = []
    # Ms on the solver's kind of grid (refined peaks), not python-control's dense one: it only ranks the seeds
    # (up to 45 of them), and stability is still counted by Nyquist (_first_stable)
    scale = crossover_scale(model)
    w = np.logspace(math.log10(1e-3 / scale), math.log10(1e2 / scale), 400)
    P = plant_response(model, w)
    for k in (1.0, 0.5, 2.0, 0.25, 4.0):
        r = ref if k == 1.0 else ReferenceModel(a0m=ref.a0m * k, a1m=None if ref.a1m is None else ref.a1m * math.sqrt(k))
        ts = r.settling_estimate_s
        cands = []
        for T in np.geomspace(ts / 300.0, 2.0 * ts, 9):
            try:
                pid = noise_limited_filters(table1_gains(model, r, float(T), N=0.1), quantization_rad=q_rad,
                                            effort_noise_max_V=noise_max_V or 1e9)[0]
            except SpecError:
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                ms = float(refined_peaks(np.abs(1.0 / (1.0 + controller_response(pid, w) * P))[None, :])[1][0])
            if not math.isfinite(ms) and not loop_stability(model, pid)[0]:
                continue  # (an unstable loop's nan/inf must not enter the sort below)
            near = ms <= 1.0 + 1.3 * (ms_max - 1.0)  # phase 1 of the solver pulls these in
            cands.append(((not near, abs(pid.Ti / pid.Kp) if near else ms), pid))
        if k == 1.0:
            best = _first_stable(model, cands)
            out += [("table1", best[1])] if best else []
            if best and not best[0][0]:
                break
        else:
            others += cands
    best = _first_stable(model, others)
    if best:
        # The user's reference gave no seed near the bound: the best of the others too (the solver
        # runs from each and keeps the better), e.g. on an unstable plant.
        out.append(("table1-scaled-ref", best[1]))
    return out


def _first_stable(model: PlantModel, cands: list):
    """The best ``(key, pid)`` of ``cands`` whose loop is stable, or None.

    The Nyquist count is run in key order until one is stable (the sort is stable: ties keep their
    order), which picks what filtering the stable ones first and sorting them would, at a fraction
    of the counts.
    """
    for key, pid in sorted(cands, key=lambda c: c[0]):
        if loop_stability(model, pid)[0]:
            return key, pid
    return None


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


@single_threaded_blas
def design_ude_opt(problem: DesignProblem):
    """The ``ude-opt`` design of a :class:`tuning.DesignProblem` (called by :func:`tuning.solve`).

    Returns
    -------
    (Evaluation, float, list of str, dict)
        The evaluation of the chosen controller, the UDE T equivalent (s), notes, and the
        ``optimization`` record; :func:`tuning.solve` wraps them in a ``Design``.
    """
    from tuning.seeds import rule_families

    model, ref, c = problem.model, problem.ref, problem.constraints
    assert c is not None  # DesignProblem fills the defaults
    delta, r_step, u_max = problem.objective.delta, problem.objective.r_step, problem.objective.u_max
    mu_min, pm_min_deg, dm_min_s, gm_min = c.mu_min, c.pm_min_deg, c.dm_min_s, c.gm_min
    ms_max, noise_max_V = problem.ms_max, c.noise_max_V
    quantization_deg, scenario, relax = problem.quantization_deg, problem.scenario, problem.relax
    uncertainty, unmodelled = problem.uncertainty.lmi, problem.uncertainty.unmodelled
    box = problem.uncertainty.box
    base = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, mu_min=mu_min, ms_max=ms_max,
                       noise_max_V=noise_max_V)
    if box is not None:
        box = _check_box(model, box)
    q_rad = math.radians(quantization_deg)
    corners = box_corners(model, box, unmodelled)
    notes: list[str] = []
    on_process = process_index(corners, unmodelled) > 0
    if on_process:
        notes.append("the unmodelled bound's reference is the process: the Ms and noise bounds are held on it; the "
                     "model, the other corners and the weight's set keep stability and the PM/DM/GM floors")
    match = None if problem.as_robust_as is None else problem.as_robust_as.realised(0.01)
    factors: dict = {}  # corner -> (Ms, noise) bound over the nominal's (as_robust_as), else 1
    if match is not None:
        if not loop_stability(model, match)[0]:
            raise SpecError("as_robust_as: the controller's loop on the model is unstable")
        k_checks = _checks(corners, match, quantization_deg, unmodelled, judge=False)
        # its figures where the bounds are: on the process (reference_is_process), else the model's worst case
        k0 = k_checks["reference" if on_process else "nominal+weight" if "nominal+weight" in k_checks else "nominal"]
        if not (math.isfinite(k0.ms) and k0.noise_gain > 0 and all(math.isfinite(m.ms) for m in k_checks.values())):
            raise SpecError("as_robust_as: the controller has no finite Ms at every corner of the model's uncertainty")
        ms_max, noise_max_V = float(k0.ms), float(k0.noise_gain * q_rad)
        factors = {name: (m.ms / k0.ms, m.noise_gain / k0.noise_gain) for name, m in k_checks.items()}
        base = replace(base, ms_max=ms_max, noise_max_V=noise_max_V)
        notes.append(f"as robust as the given controller: Ms <= {ms_max:.4g}, noise <= {noise_max_V:.4g} V per sensor "
                     "step on the model, and at each other corner its own figures there ("
                     + ", ".join(f"{k} Ms {m.ms:.4g}" for k, m in k_checks.items() if k not in ("nominal", "nominal+weight"))
                     + ")")
    extra = []
    unstable_given: list[str] = []  # given seeds whose loop on the model is unstable (not started from)
    for i, sd in enumerate(problem.seeds.extra):
        name, p = sd if isinstance(sd, tuple) else (f"given{i + 1}" if len(problem.seeds.extra) > 1 else "given", sd)
        p = p.realised(0.01)
        if loop_stability(model, p)[0]:
            extra.append((name, p))
        else:
            unstable_given.append(name)
    seeds = _seeds(model, ref, q_rad, noise_max_V, ms_max) + extra
    families = {k: f for k, f in rule_families(model).items() if k in problem.seeds.rules}
    if not seeds:
        # No Table 1 row stabilizes: a rule's published tuning starts the solver (phase 1 pulls it in).
        seeds = [(k, f(1.0).realised(0.01)) for k, f in families.items() if loop_stability(model, f(1.0).realised(0.01))[0]]
    if not seeds:
        raise SpecError(f"no stabilizing starting controller for {model.describe()} (Table 1 over T and the classic rules)")
    target_ms, target_noise = ms_max, noise_max_V
    target_pm, target_dm, gm_margin = pm_min_deg, dm_min_s, 0.01
    tries: list[dict] = []
    passing: list[tuple] = []  # tries within the reported tolerance of every bound
    seen_seeds: list[dict] = []  # the seeds feasible at some try's targets (a tightened try can exclude a seed on its bound)
    for _attempt in range(_RECHECKS + 1 + (4 if mu_min is not None else 0)):
        res = optimize_feedback(model, seeds, ms_max=target_ms, noise_max_V=target_noise, pm_min_deg=target_pm,
                                dm_min_s=target_dm, gm_min=gm_min, quantization_deg=quantization_deg, box=box,
                                relax=relax, gm_margin=gm_margin, unmodelled=unmodelled, families=families,
                                global_stage=problem.seeds.global_stage, finalists=problem.seeds.finalists,
                                as_robust_as=match)
        res_targets = (target_ms, target_noise)  # what this solve was given (the loop may tighten them below)
        seen_seeds += [e for e in res.seeds if e["feasible"] and e["iae_d_sampled"] is not None]
        # The independent check against the user's bounds (or their relaxed levels), not the solver's
        # tightened targets: python-control margins on the 5000-point grid, Nyquist stability.
        user_ms, user_noise = _user_bounds(res.limits, target_ms, target_noise, ms_max, noise_max_V)
        lim = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, ms_max=user_ms,
                          noise_max_V=user_noise)
        checks = _checks(corners, res.pid, quantization_deg, unmodelled, factors)
        fails = {name: lim.margin_failures(m, rtol=5e-4) for name, m in checks.items()}
        tries.append({"ms_target": target_ms, "noise_target": target_noise, "iae_d": res.iae_d_surrogate,
                      "failures": {k: v for k, v in fails.items() if v}})
        if res.feasible and not any(lim.margin_failures(m, rtol=_REPORT_RTOL) for m in checks.values()):
            passing.append((res.iae_d_surrogate, len(passing), res, checks, target_ms, target_noise))
        close = not any(lim.margin_failures(m, rtol=_REPORT_RTOL / 2) for m in checks.values())
        if not res.feasible or not any(fails.values()) or close:
            # (within half the reported tolerance: a re-solve at tightened targets costs a solve and can
            # only end in a worse basin, e.g. a noise cap at the DC floor 1/|P(0)| of any integral controller)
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
    target_ms, target_noise = res_targets
    if passing and mu_min is None:
        # A re-solve at tightened targets can land in a worse basin: the best try that meets the bounds
        # within the reported tolerance is the design (with mu_min, the last try is the one certified).
        _, _, best_res, best_checks, best_ms, best_noise = min(passing, key=lambda t: (t[0], t[1]))
        if best_res is not res and (not res.feasible or any(
                lim.margin_failures(m, rtol=_REPORT_RTOL) for m in checks.values())
                or best_res.iae_d_surrogate < res.iae_d_surrogate):
            res, checks, target_ms, target_noise = best_res, best_checks, best_ms, best_noise
    # Never worse than a starting point: a seed the solver left better than its optimum (the independent
    # check tightened the targets away from it) is the design when it meets the bounds the design reports.
    if res.feasible:
        user_ms, user_noise = _user_bounds(res.limits, target_ms, target_noise, ms_max, noise_max_V)
    else:
        # (an infeasible result's limits are the last resort's: a seed is judged on the user's own bounds)
        user_ms, user_noise = ms_max, noise_max_V
    lim = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, ms_max=user_ms, noise_max_V=user_noise)
    for e in sorted((e for e in seen_seeds if not res.feasible or e["iae_d_sampled"] < res.iae_d_surrogate * (1 - 1e-6)),
                    key=lambda e: e["iae_d_sampled"]):
        cand = PID2DOF(**e["gains"])
        cand_checks = _checks(corners, cand, quantization_deg, unmodelled, factors)
        if not any(lim.margin_failures(m, rtol=5e-4) for m in cand_checks.values()):
            notes.append(f"the seed {e['name']} (IAE_d {e['iae_d_sampled']:.4g}, sampled) beat the optimum from "
                         f"{res.seed} ({res.iae_d_surrogate:.4g}): kept as it is")
            if not res.feasible:
                res = replace(res, relaxed=[], notes=[], limits=replace(
                    res.limits, ms_max=ms_max, noise_max_V=math.inf if noise_max_V is None else noise_max_V))
            res = replace(res, pid=cand, structure="seed", params={}, iae_d_surrogate=e["iae_d_sampled"],
                          seed=e["name"], feasible=True)
            checks = cand_checks
            break
    pid, sp = fit_setpoint(model, res.pid, ref, r_step=r_step, u_max=u_max)
    if u_max is not None and sp["u_peak"] > u_max * (1 + 1e-3):
        notes.append(f"peak effort {sp['u_peak']:.3g} for the {r_step:g} step exceeds u_max {u_max:g} even with "
                     "beta = gamma = 0 (the integral alone): command a smaller step or accept saturation")
    # The set-point weights leave the loop (PID_y F) unchanged: the last check's margins are the design's.
    raw = (_checks(corners, res.pid, quantization_deg, unmodelled, judge=False) if on_process
           else _unscaled(checks, factors))  # the figures as computed (the judged ones zero a stable corner's Ms)
    ev = evaluate(model, pid, delta=delta, scenario=scenario, quantization_deg=quantization_deg,
                  uncertainty=uncertainty, margins=raw["nominal"])
    user_ms, user_noise = _user_bounds(res.limits, target_ms, target_noise, ms_max, noise_max_V)
    reported = Constraints(pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, mu_min=mu_min,
                           ms_max=user_ms, noise_max_V=user_noise)
    failures = {name: reported.margin_failures(m, rtol=_REPORT_RTOL) for name, m in checks.items()}
    if mu_min is not None and (ev.mu_bar is None or ev.mu_bar < mu_min):
        failures.setdefault("nominal", []).append(f"mu_bar ({ev.mu_bar} < {mu_min:g})")
    feasible = res.feasible and not any(failures.values())
    slack = {name: m.ms / user_ms for name, m in checks.items()}
    binding_corner = max(slack, key=slack.__getitem__)
    f_ms, f_ng = factors.get(binding_corner, (1.0, 1.0))  # as_robust_as: that corner's own figures and bounds
    binding = _binding(raw[binding_corner],
                       replace(reported, ms_max=user_ms * f_ms, noise_max_V=None if user_noise is None else user_noise * f_ng))
    # A given seed (e.g. a rule's gains) that does not meet the bounds over the model's uncertainty (the box,
    # the unmodelled bound) is no yardstick: "never worse than the best feasible seed" does not cover it. Say so.
    seeds_infeasible = [{"name": name, "failures": {"nominal": ["unstable"]}} for name in unstable_given]
    notes += [f"the given seed {name} is unstable on the model: not started from" for name in unstable_given]
    for name, p in extra:
        p_checks = _checks(corners, p, quantization_deg, unmodelled, factors)
        p_fails = {k: v for k, v in ((k, reported.margin_failures(m, rtol=_REPORT_RTOL)) for k, m in p_checks.items()) if v}
        if p_fails:
            seeds_infeasible.append({"name": name, "failures": p_fails})
            notes.append(f"the given seed {name} does not meet the bounds on the model itself ("
                         + "; ".join(f"{k}: {', '.join(v)}" for k, v in p_fails.items())
                         + "): the design is not compared with it")
    if res.relaxed:
        notes.append("relaxed to find a design: " + "; ".join(res.relaxed))
    if not feasible:
        notes.append("INFEASIBLE: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in failures.items() if v))
    if res.structure == "free":
        notes.append(f"feedback gains freed within the 2-DOF structure: the Table 1 row reached IAE_d "
                     f"{res.table1_iae_d:.4g}, free gains {res.free_iae_d:.4g} (sampled-loop figures)")
    T_eq = abs(ref.a0m * pid.Ti / (model.b0 * pid.Kp))
    optimization = {
        "structure": res.structure, "params": res.params, "feasible": feasible, "relaxed": list(res.relaxed),
        "constraints": base.to_dict(), "met": reported.to_dict(), "binding": binding,
        "binding_corner": binding_corner, "robust": box is not None,
        "box": None if box is None else {"b0": list(box[0]), "L": list(box[1])},
        "corners": {name: _margin_dict(m) for name, m in raw.items()},
        "as_robust_as": None if match is None else {
            "gains": match.to_dict(), "bounds": {name: {"Ms": user_ms * f[0], "noise_V": (user_noise or math.inf) * f[1]}
                                                 for name, f in factors.items()}},
        "failures": {k: v for k, v in failures.items() if v},
        "Mt": checks["nominal"].mt, "iae_d_sampled": res.iae_d_surrogate,
        "seed": res.seed, "seeds": res.seeds, "seeds_infeasible": seeds_infeasible,
        "unmodelled": None if unmodelled is None else unmodelled.to_dict(),
        "table1_iae_d_sampled": res.table1_iae_d, "free_iae_d_sampled": res.free_iae_d,
        "setpoint_fit": sp, "u_max": u_max, "r_step": r_step, "evaluations": res.evaluations, "tries": tries,
        "T_equivalent": T_eq,
    }
    return ev, float(T_eq), notes + res.notes + ev.warnings, optimization


def _checks(corners, pid: PID2DOF, quantization_deg: float, unmodelled, factors: dict | None = None, *,
            judge: bool = True) -> dict:
    """The independent check: python-control margins at every corner (5000-point grid, Nyquist count).

    With a multiplicative weight, ``"nominal+weight"`` carries the nominal margins with the worst
    case of Ms and the noise gain over the weight's set (:func:`tuning.unmodelled.worst_case`).
    With ``factors`` (corner -> (Ms, noise) bound over the nominal's, from ``as_robust_as``), each corner's Ms
    and noise gain are divided by its factors: the nominal bounds then judge every corner
    (:func:`_unscaled` gives the figures back). When the unmodelled bound's reference is the process
    (``Unmodelled.reference_is_process``), every other corner is judged on its stability alone: its Ms and noise
    gain read 0 below :data:`tuning.optimize.STABILITY_MS` (its worst case over the set, ``inf`` beyond robust
    stability, reads as is). ``judge=False``: the figures as computed (neither).
    """
    out = {name: loop_margins(m, pid, quantization_deg=quantization_deg) for name, m in corners}
    if unmodelled is not None and unmodelled.has_weight:
        from tuning.unmodelled import worst_case

        wc = worst_case(corners[0][1], pid, unmodelled)
        out["nominal+weight"] = replace(out["nominal"], ms=wc["Ms_wc"], noise_gain=wc["noise_gain_wc"])
    if not judge:
        return out
    for name, (f_ms, f_ng) in (factors or {}).items():
        if name in out:
            out[name] = replace(out[name], ms=out[name].ms / f_ms, noise_gain=out[name].noise_gain / f_ng)
    if process_index(corners, unmodelled):
        for name, m in out.items():
            if name != "reference" and m.ms < STABILITY_MS:
                out[name] = replace(m, ms=0.0, noise_gain=0.0)
    return out


def _unscaled(checks: dict, factors: dict) -> dict:
    """The margins of :func:`_checks` with each corner's Ms and noise gain as computed (its factors undone)."""
    out = dict(checks)
    for name, (f_ms, f_ng) in factors.items():
        if name in out:
            out[name] = replace(out[name], ms=out[name].ms * f_ms, noise_gain=out[name].noise_gain * f_ng)
    return out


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
