"""Tuning quality: the paper's design against ZN, AMIGO, SIMC and IMC, simulated on the TRUE process.

    python -m bench.quality [--quick] [--from-data] [--only NAMES] [--user-bounds {model,true}] [--no-plot] [--out ...]

Processes: the paper's Examples 1-3 and the hover rig (with the paper's own baselines) and a
batch after Astrom & Hagglund's test processes for PID rules (FOPTD from delay- to
lag-dominant, SOPTD, 1/(s+1)^n, four different lags, non-minimum phase, integrating,
unstable). Higher-order processes are reduced by Skogestad's half rule (bench/_common.py);
every rule and the paper's design see only the reduced model (ude-opt as a user runs it, below, also the
process reduced, as its unmodelled bound). Every controller is then scored on
the true process: margins with the exact delay (tuning.loop_margins: Ms, noise gain
max|C_y S|, PM, DM, GM), a set-point step then a unit disturbance step simulated with a
delay buffer (tuning.simulate_closed_loop on the true higher-order transfer function), and
mu_bar of Theorem 1 on the reduced model (the LMI needs the paper's model form).

Ours, per baseline, with the reference settling time set to the baseline's measured
set-point settling time on the true process (the paper's protocol):
  (a) T matched so that the simulated IAE_d on the true process equals the baseline's:
      compare robustness (Ms, mu_bar, PM, DM) and the noise gain;
  (b) T scaled (not the baseline's gain) to the smallest T whose Ms equals the baseline's:
      compare IAE_d and set-point IAE;
  (c) as (b), with our filters (lead ratio alpha/tau, then N) limited so that the noise gain
      max|C_y S| is at most the baseline's: the honest comparison of docs/architecture.md.
ude-opt as a user runs it (issue 21): one design on the model bounded by the rule as its user can
(``--user-bounds``, USER_BOUNDS: from data, as robust as the rule's gains at every corner of the model's uncertainty,
``match``, or the rule's Ms and noise gain on the model, ``model``; on the half-rule table, whose user has the
process they reduced, the rule's figures on it, ``true``, held on that process: it is the unmodelled bound's
reference, declared the process, gap_weight), the rule as a seed; a win needs the TRUE process's Ms
and noise gain within TRUE_BOUND_TOL of the rule's TRUE figures and an IAE_d lower by more than the 2 % tie,
whichever bounds were passed.
Also the automatic design (T="auto", the product's default constraints) at the median
settling time of the baselines. Nothing is tuned to the batch: the rules and constraints
are the package defaults. Where ours loses, the verdict column says so.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from bench._common import RESULTS, TrueProcess, half_rule, print_table, write_json

#: Relative difference below which two figures are a tie (simulation and matching accuracy).
TIE = 0.01
#: Matching tolerance of IAE_d (view a) and Ms (view b), relative.
MATCH_TOL = 0.01
#: ude-opt against a rule: a tie within 2 % of IAE_d is a tie (issue target), Ms and noise gain equal within 1 %.
TIE_UDE = 0.02
EQUAL_TOL = 0.01
#: Designs per comparison while the reduced model's bounds are rescaled to meet the rule's Ms and noise gain on the true process.
MATCH_TRIES = 6
#: The issue's targets, printed with the figures of the run.
TARGETS = {"win_share_vs_simc": 0.95, "win_share_vs_amigo": 0.95, "worst_loss": 1.1, "ms_true_max": 1.44,
           "median_ratio_to_limit": 1.05, "infeasible": 0}
#: The whole path's targets (issue 21, ``--from-data``): step test -> identify -> design beats SIMC and AMIGO at
#: equal Ms and noise gain on the true process on at least 90 % of the pairs, no loss worse than 1.2x.
FROM_DATA_TARGETS = {**TARGETS, "win_share_vs_simc": 0.90, "win_share_vs_amigo": 0.90, "worst_loss": 1.2}
#: A win needs the true process's Ms and noise gain within this factor of the bound the design was given (issue 21).
TRUE_BOUND_TOL = 1.03


def processes(quick: bool = False) -> list[tuple[TrueProcess, int, float, list]]:
    """``(process, reduced order, delta, paper baselines [(label, PID2DOF)])``."""
    from tuning import PID2DOF

    paper = [
        (TrueProcess("ex1 tank", "paper", 3.6215, (330.46,), 11.7, note="paper Example 1"), 1, 1.0,
         [("H-2PID", PID2DOF(Kp=3.067, Ti=37.0, Td=0.48, beta=0.16, gamma=0.11, N=0.1))]),
        (TrueProcess("ex2 1/(s+1)^4", "paper", 1.0, (1.0, 1.0, 1.0, 1.0), 0.0, note="paper Example 2"), 2, 1.0,
         [("AMIGO-paper", PID2DOF(Kp=1.12, Ti=2.40, Td=0.71, beta=0.0, gamma=0.0, N=0.01))]),
        (TrueProcess("ex3 unstable", "paper", 1.5, (0.5,), 0.3, unstable=(1.0,), note="paper Example 3"), 2, 3.0,
         [("LQR", PID2DOF(Kp=1.22, Ti=7.20, Td=0.47, beta=1.0, gamma=1.0, N=0.01))]),
        (TrueProcess("hover rig", "paper", 0.1, (), 0.12, integrators=2, note="paper Section VI"), 2, 1.0,
         [("LQR", PID2DOF(Kp=113.7, Ti=1.84, Td=0.32, beta=0.0, gamma=0.0, N=0.1))]),
    ]
    batch = [(TrueProcess(f"foptd T={T:g}", fam, 1.0, (T,), 1.0), 1, 1.0, [])
             for T, fam in ((0.1, "delay-dominant"), (0.3, "delay-dominant"), (1.0, "balanced"),
                            (3.0, "lag-dominant"), (10.0, "lag-dominant"))]
    batch += [(TrueProcess(f"soptd T={T:g}", fam, 1.0, (T, T), 1.0), 2, 1.0, [])
              for T, fam in ((0.1, "delay-dominant"), (1.0, "balanced"), (10.0, "lag-dominant"))]
    batch += [(TrueProcess(f"1/(s+1)^{n}", "higher-order", 1.0, (1.0,) * n), 2, 1.0, []) for n in (3, 8)]
    batch += [(TrueProcess(f"4 lags a={a:g}", "higher-order", 1.0, (1.0, a, a * a, a ** 3)), 2, 1.0, []) for a in (0.2, 0.5)]
    batch += [(TrueProcess(f"nmp a={a:g}", "non-minimum-phase", 1.0, (1.0, 1.0, 1.0), rhp_zeros=(a,)), 2, 1.0, [])
              for a in (0.5, 2.0)]
    batch += [(TrueProcess("e^-s/s", "integrating", 1.0, (), 1.0, integrators=1), 1, 1.0, []),
              (TrueProcess("e^-s/(s(s+1))", "integrating", 1.0, (1.0,), 1.0, integrators=1), 2, 1.0, []),
              (TrueProcess("e^-s/(s(10s+1))", "integrating", 1.0, (10.0,), 1.0, integrators=1), 2, 1.0, []),
              (TrueProcess("e^-0.2s/(s-1)", "unstable", 1.0, (), 0.2, unstable=(1.0,)), 1, 3.0, [])]
    if quick:
        keep = {"hover rig", "ex2 1/(s+1)^4", "foptd T=1"}
        return [p for p in paper + batch if p[0].name in keep]
    return paper + batch


# --- the model a user has, and what it leaves out ------------------------------------------------

def _response(plant, w):
    import numpy as np

    s = 1j * w
    return np.polyval(plant.num, s) / np.polyval(plant.den, s) * np.exp(-s * plant.L)


def gap_weight(model, other, source: str, *, process: bool = False):
    """The multiplicative weight ``|other/model - 1|`` on 600 frequencies over six decades about the model's scale,
    with ``gain_max`` the largest ``|other/model|`` there (at least 1) and ``phase_lag_max`` the most phase lag
    of ``other`` beyond ``model`` there (at least 0; none from 1.5 rad).

    With the half rule, ``other`` is the process reduced (what a user who reduced it has), and ``process=True``
    gives it as the bound's reference declared the process (``tuning.Unmodelled(reference=...,
    reference_is_process=True)``: the Ms and noise bounds, the rule's figures on it, are held on it); from data,
    the higher-order fit of the same record, one more estimate (``process=False``: the weight alone).
    """
    import numpy as np

    from tuning import Unmodelled
    from tuning.design import time_scale

    w = np.logspace(-3, 3, 600) / time_scale(model)
    ratio = _response(other, w) / _response(model, w)
    gap = np.abs(ratio - 1.0)
    # and the largest |other/model| (1 where the reduction dropped lags only) and the most phase lag of other
    # beyond model (0 where the delay took the lags: e^{-tau s} lags more than 1/(tau s + 1)): the design holds
    # that part of the disk, not the whole
    lag = max(0.0, -float(np.min(np.unwrap(np.angle(ratio)))))
    ref = (tuple(float(c) for c in other.num), tuple(float(c) for c in other.den), float(other.L)) if process else None
    return Unmodelled(weight_table=(tuple(float(v) for v in w), tuple(float(v) for v in gap)), source=source,
                      gain_max=max(1.0, float(np.max(np.abs(ratio)))), phase_lag_max=lag if lag < 1.5 else None,
                      reference=ref, reference_is_process=process)


def step_test(proc: TrueProcess, *, noise: float = 0.005, seed: int = 0):
    """A simulated open-loop unit step test of ``proc`` (noise ``noise`` of the final value on y), as StepData.

    The record is 40 times the process's time scale (lags, delay) after a step at 5 % of it, at 2000 samples. The
    step is applied at the first sample at or after 5 % of the record, where the logged ``u`` changes (the input is
    held between samples), and ``y`` is the process's exact step response at ``t - t_step - L`` (0 before,
    ``testkit.openloop.simulate_input``): the data have the process's true delay at any sample period (a
    delayed step on the sample grid and ``scipy.signal.lsim``'s linear interpolation between samples had shortened
    the Example 1 tank's 11.7 s to about 10.3 s at its 6.85 s sample). White noise of ``noise`` times ``|y|`` at the
    record's end, from ``numpy.random.default_rng(seed)`` (the draws as before).

    The sample period is not bounded by the delay (the tank's 11.7 s is 1.7 samples): the identification models the
    held input exactly, so a slow sample does not bias the delay (the tank's noise-free record gives 11.685 s), and a
    sample period of a tenth of the delay (8000 samples for the tank, 4800 for ``e^-s/(s(10s+1))``) changed the
    records and their noise draws: the rule on ``e^-s/(s(10s+1))``'s FOPTD (a pole at +2.6e-5 rad/s) then needed a
    closed-loop simulation of 1.3e7 s and the bench stopped.
    """
    import numpy as np

    from identification import StepData
    from testkit.openloop import simulate_input

    span = 40.0 * (sum(proc.lags) + proc.L + sum(proc.rhp_zeros) + (1.0 if proc.integrators else 0.0))
    n = 2000
    t = np.linspace(0.0, span, n)
    u = np.where(np.arange(n) >= int(np.searchsorted(t, 0.05 * span)), 1.0, 0.0)
    y = simulate_input(proc.num, proc.den, proc.L, t, u)  # exact for the held input, the delay at any sample
    scale = max(abs(float(y[-1])), 1e-9)
    y = y + np.random.default_rng(seed).normal(0.0, noise * scale, len(t))
    return StepData(t=t, u=u, y=y, r=None, axis="roll", source=f"simulated step test of {proc.name}")


def fitted_model(proc: TrueProcess, order: int, *, reference: bool = True):
    """``(model, unmodelled, info)`` a user gets from a step test: ``identification.fit_axis`` with the structure
    chosen by the data (``auto``, as ``mavtune identify --structure auto``), the delay searched up to 1/8 of the
    record.

    The unmodelled bound is the one the identification reports (``extra["unmodelled"]``), else the gap to the
    other rational structure's fit of the same record. ``order`` (the half rule's) is recorded, not imposed: a
    forced SOPTD of a higher-order step test can fit it as well (R^2) with an underdamped pair and a fraction of
    the delay, a model whose phase at a PID's crossover is far from the process's.
    """
    from identification import fit_axis
    from identification.box import conditional_box
    from tuning import Unmodelled

    data = step_test(proc)
    span = float(data.t[-1])
    opts = dict(delay_bounds=(0.0, span / 8.0), u_limit=None)
    main = fit_axis(data, "auto", **opts)
    box = conditional_box(data, main)  # what `mavtune identify` writes as box_ci and `design --robust` holds
    structure = main.extra.get("structure_choice", "?")
    info = {"structure": structure, "half_rule_order": order, "reason": main.extra.get("reason"),
            "fit_r2": main.fit_r2, "model": main.model.describe(), "warnings": list(main.warnings)[:3],
            "box": None if box is None else [list(box[0]), list(box[1])],
            "box_marginal": [list(main.b0_ci), [max(0.0, float(main.L_ci[0])), float(main.L_ci[1])]]}
    reported = main.extra.get("unmodelled")
    if isinstance(reported, dict):
        # what `mavtune design --model-file` reads: the weight, and the richer fit itself where it is significant
        um = Unmodelled.from_identification(reported, main.model, reference=reference)
        info["unmodelled_tau"] = reported.get("tau")
        info["reference"] = None if um.reference is None else [list(um.reference[0]), list(um.reference[1]),
                                                                um.reference[2]]
    else:
        other = fit_axis(data, "soptd" if structure == "foptd" else "foptd", **opts)
        info["other_fit_r2"] = other.fit_r2
        um = gap_weight(main.model, other.model, "gap to the other structure's fit")
    return main.model, um, info


def fitted_foptd(proc: TrueProcess):
    """The FOPTD (``identification.fit_axis(..., "foptd")``) of the same step test as :func:`fitted_model`: what
    a user of an FOPTD tuning rule fits."""
    from identification import fit_axis

    data = step_test(proc)
    return fit_axis(data, "foptd", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None).model


# --- scoring on the true process --------------------------------------------------------------

def _sim_step(L: float, t_end: float, pid) -> float:
    dt = t_end / 4000.0
    if L > 0:
        dt = min(dt, L / 20.0)
    # Filter time constants far below the step hardly matter (Tustin keeps them stable); resolving them
    # would make the delay line (L/dt states) and the run (t_end/dt steps) explode.
    tcs = [v for v in (pid.N * pid.Td if pid.Td > 0 else 0.0, pid.tau) if v > 0.05 * dt]
    if tcs:
        dt = min(dt, 2.0 * min(tcs))
    return max(dt, t_end / 50_000.0)


def simulate_true(proc: TrueProcess, pid, ts_hint: float) -> dict | None:
    """Set-point then unit disturbance step on the true process; windows doubled until settled.

    Returns the indices (``IAE``, ``IAE_d``, ``settling_s``, ``TV``, ``overshoot_pct``) or
    ``None`` if the response diverges.
    """
    import numpy as np

    from tuning import Scenario, indices, simulate_closed_loop

    d_time = max(5.0 * pid.Ti, 10.0 * proc.L, 3.0 * ts_hint, 1.0)
    for _ in range(5):
        t_end = 2.0 * d_time
        sc = Scenario(t_end=t_end, d_time=d_time, r_step=1.0, d_step=-1.0, dt_max=_sim_step(proc.L, t_end, pid))
        sim = simulate_closed_loop(proc, pid, scenario=sc)
        if not np.isfinite(sim.y).all():
            return None
        e = sim.r - sim.y
        n = len(e)
        k_d = int(np.searchsorted(sim.t, d_time))
        tail_sp = np.abs(e[k_d - max(2, k_d // 20):k_d]).max()
        tail_d = np.abs(e[n - max(2, (n - k_d) // 20):]).max()
        peak_d = max(np.abs(e[k_d:]).max(), 1e-12)
        if tail_sp < 0.01 and tail_d < 0.01 * peak_d:
            break
        d_time *= 2.0
    else:
        return None
    ix = indices(sim)
    return {"IAE": ix.IAE, "IAE_d": ix.IAE_d, "settling_s": ix.settling_s, "TV": ix.TV,
            "overshoot_pct": ix.overshoot_pct, "t_end": t_end}


def score(proc: TrueProcess, reduced, pid, delta: float, ts_hint: float, *, lmi: bool = True) -> dict:
    """Margins on the true process, simulated indices on it, mu_bar on the reduced model."""
    from tuning import InfeasibleError, LmiSolveError, loop_margins, mu_bar

    pid = pid.realised(0.01)
    m = loop_margins(proc, pid)
    out = {"pid": pid.to_dict(), "stable": m.stable, "Ms": m.ms if m.stable else math.inf, "noise_gain": m.noise_gain,
           "PM_deg": m.pm_deg, "DM_s": m.dm_s, "GM_lower": m.gm_lower, "GM_upper": m.gm_upper, "mu_bar": None}
    if not m.stable:
        out.update(IAE=math.nan, IAE_d=math.nan, settling_s=math.nan)
        return out
    sim = simulate_true(proc, pid, ts_hint)
    out.update(sim or {"IAE": math.nan, "IAE_d": math.nan, "settling_s": math.nan})
    if lmi:
        try:
            out["mu_bar"] = mu_bar(reduced, pid, delta).mu_bar
        except (InfeasibleError, LmiSolveError) as exc:
            out["mu_bar_error"] = str(exc)
    return out


#: 2 % settling of the reference models in units of the docs/architecture.md estimate's time scale:
#: first order ln(50)/a0m, critically damped second order x/wn with (1 + x) e^-x = 0.02.
_SETTLING_1 = math.log(50.0)
_SETTLING_2 = 5.834


def reference_for(measured_ts: float, reduced):
    """The reference model whose true 2 % settling (plus the model delay) equals ``measured_ts``.

    ``ReferenceModel.from_settling`` uses the estimate ``4/(zeta wn)`` (``4/a0m``), which for a
    critically damped model is 1.46 times too short; matching a baseline's *measured* settling
    time needs the exact figure, and the delay comes on top of ``G_m``.
    """
    from tuning import ReferenceModel

    span = max(measured_ts - reduced.L, 0.5 * measured_ts)
    exact = _SETTLING_1 if reduced.order == 1 else _SETTLING_2
    return ReferenceModel.from_settling(span * 4.0 / exact, order=reduced.order)


# --- our design --------------------------------------------------------------------------------

def ours_pid(reduced, ref, T: float, hf_cap: float | None = None):
    """What ``tuning.design(reduced, ref, T=T)`` picks (Table 1 gains and the noise rule).

    With ``hf_cap`` (the controller's high-frequency gain limit, V/rad-like units) the filters are
    set as ``design(..., N=, tau=)`` would take them from a user: the lead ratio ``alpha/tau`` is
    lowered first (down to 1, no lead), then ``N`` raised, until ``|Kp| (1 + 1/N) alpha/tau <= hf_cap``.
    """
    from tuning import SpecError
    from tuning.filters import noise_limited_filters
    from tuning.margins import DEFAULT_QUANTIZATION_DEG
    from tuning.table1 import table1_gains

    base = table1_gains(reduced, ref, T, N=0.1)
    q = math.radians(DEFAULT_QUANTIZATION_DEG)
    if hf_cap is None:
        return noise_limited_filters(base, quantization_rad=q)[0]
    kp = abs(base.Kp)
    N = 0.1

    def pid_hf(n: float) -> float:
        return kp * ((1.0 + 1.0 / n) if base.Td > 0 else 1.0)

    tau = base.tau
    if base.alpha > 0:
        tau = base.alpha / min(10.0, max(1.0, hf_cap / pid_hf(N)))
    lead = base.alpha / tau if base.alpha > 0 else 1.0
    if pid_hf(N) * lead > hf_cap * (1 + 1e-9):
        if base.Td <= 0 or kp >= hf_cap:
            raise SpecError(f"|Kp| = {kp:.4g} alone exceeds the high-frequency gain cap {hf_cap:.4g}")
        N = 1.0 / (hf_cap / kp - 1.0)
    return noise_limited_filters(base, quantization_rad=q, N=N, tau=tau)[0]


def _ms_of(proc, reduced, ref, T: float, hf_cap: float | None = None) -> float:
    from tuning import SpecError, loop_margins

    try:
        pid = ours_pid(reduced, ref, T, hf_cap)
    except SpecError:
        return math.nan  # Table 1 gives no valid gains at this T
    m = loop_margins(proc, pid.realised(0.01))
    return m.ms if m.stable else math.inf


def match_iae_d(proc, reduced, ref, target: float, delta: float, ts: float) -> dict:
    """View (a): T such that the simulated IAE_d on the true process equals ``target``."""
    from tuning import SpecError, T_from_iae_d

    T = T_from_iae_d(reduced, ref, target)
    best = None
    history = []
    for it in range(8):  # noqa: B007 - the count is reported after the loop
        try:
            pid = ours_pid(reduced, ref, T)
        except SpecError as exc:
            return {"matched": False, "why": f"no Table 1 gains at T={T:.4g}: {exc}", "T": T, "history": history}
        s = score(proc, reduced, pid, delta, ts, lmi=False)
        history.append({"T": T, "stable": s["stable"], "IAE_d": s["IAE_d"], "Ms": s["Ms"]})
        if not s["stable"] or not math.isfinite(s["IAE_d"]):
            if best is not None:
                break  # the target lies beyond the stability limit: keep the closest stable T
            T *= 1.5  # eq. (25) overshot into instability on the true process: back off
            continue
        if best is not None and s["IAE_d"] > history[-2]["IAE_d"] * 0.999 and s["IAE_d"] > target:
            break  # smaller T no longer lowers IAE_d (near the stability limit): the target is out of reach
        best = (T, pid, s)
        ratio = s["IAE_d"] / target
        if abs(ratio - 1.0) < MATCH_TOL:
            break
        T *= min(4.0, max(0.25, 1.0 / ratio))  # IAE_d is about proportional to T (eq. 25)
    if best is None:
        return {"matched": False, "why": "unstable on the true process at every T tried", "T": T, "history": history}
    T, pid, _ = best
    s = score(proc, reduced, pid, delta, ts)
    matched = abs(s["IAE_d"] / target - 1.0) < 3 * MATCH_TOL
    s.update(T=T, matched=matched, iterations=it + 1, history=history)
    if not matched:
        s["why"] = f"closest stable IAE_d {s['IAE_d']:.4g} for target {target:.4g}"
    return s


def match_ms(proc, reduced, ref, target: float, delta: float, ts: float, T_guess: float,
             hf_cap: float | None = None) -> dict:
    """View (b): the smallest T with Ms on the true process equal to ``target`` (T scaled, not the baseline).

    View (c) passes ``hf_cap``: the same, with our filters limited to the baseline's noise gain.
    """
    import numpy as np
    from scipy.optimize import brentq

    grid = np.geomspace(T_guess / 50.0, T_guess * 50.0, 17)
    ms = [_ms_of(proc, reduced, ref, float(T), hf_cap) for T in grid]
    ok = [i for i, v in enumerate(ms) if v <= target]
    if not ok:
        finite = [v for v in ms if math.isfinite(v)]
        return {"matched": False, "why": f"Ms >= {min(finite):.3g} at every T (target {target:.3g})" if finite
                else "no stable T", "T": None}
    i = ok[0]
    if i == 0:
        T = float(grid[0])
    else:
        def f(logT):
            v = _ms_of(proc, reduced, ref, math.exp(logT), hf_cap)
            return (v if math.isfinite(v) else 1e6) - target

        T = math.exp(brentq(f, math.log(grid[i - 1]), math.log(grid[i]), xtol=1e-6))
    s = score(proc, reduced, ours_pid(reduced, ref, T, hf_cap), delta, ts)
    s.update(T=T, matched=abs(s["Ms"] / target - 1.0) < 3 * MATCH_TOL, hf_cap=hf_cap)
    return s


def match_ms_and_noise(proc, reduced, ref, base: dict, delta: float, ts: float, T_guess: float) -> dict:
    """View (c): equal Ms and noise gain max|C_y S| at most the baseline's (filters capped, then T matched).

    The cap is on the high-frequency gain; where |S| > 1 lifts max|C_y S| above it, the cap is
    lowered by the excess and the match repeated (at most 3 times).
    """
    cap = base["noise_gain"]
    out = {"matched": False, "why": "no try"}
    for _ in range(3):
        out = match_ms(proc, reduced, ref, base["Ms"], delta, ts, T_guess, hf_cap=cap)
        if not out.get("matched"):
            return out
        excess = out["noise_gain"] / base["noise_gain"]
        if excess <= 1.0 + 3 * MATCH_TOL:
            return out
        cap /= excess
    out["matched"] = False
    out["why"] = f"noise gain {out['noise_gain']:.4g} above the baseline's {base['noise_gain']:.4g}"
    return out


# --- ude-opt and the limit row ---------------------------------------------------------------------

def _margin_floor(base: dict, reduced) -> dict:
    """The product's PM/DM/GM defaults, lowered to the baseline's own where it has less (so it is feasible)."""
    # 2 % inside the baseline's own margins, so that it is an interior feasible point.
    gl = base["GM_lower"]
    return {"pm_min_deg": min(30.0, 0.98 * base["PM_deg"]), "dm_min_s": min(reduced.L / 2.0, 0.98 * base["DM_s"]),
            "gm_min": max(1.0, min(2.0, base["GM_upper"] / 1.02, (1.0 / (1.02 * gl)) if gl > 0 else 2.0))}


def rule_on_model(reduced, base_pid) -> dict:
    """The rule's figures on the MODEL (what a user can compute from the model file and the rule's gains):
    ``Ms``, ``noise_gain``, ``PM_deg``, ``DM_s``, ``GM_lower``, ``GM_upper`` (``tuning.loop_margins``)."""
    from tuning import loop_margins

    m = loop_margins(reduced, base_pid.realised(0.01))
    return {"stable": m.stable, "Ms": m.ms if m.stable else math.inf, "noise_gain": m.noise_gain, "PM_deg": m.pm_deg,
            "DM_s": m.dm_s, "GM_lower": m.gm_lower, "GM_upper": m.gm_upper}


#: How the simulated user bounds ude-opt by the rule (issue 21): ``"match"`` (``design(..., as_robust_as=rule)``,
#: ``mavtune design --as-robust-as GAINS``: the rule's own Ms and noise gain on the model, over its unmodelled bound,
#: and at each other corner, the identification's richer fit among them, bound the design's there; the default with
#: ``--from-data``, whose user has the record, the model and the rule's gains), ``"model"`` (``--ms-max``/``--noise-max``
#: = the rule's figures on the model, what ``mavtune evaluate`` gives) or ``"true"`` (the rule's figures on the TRUE
#: process: the default of the half-rule table, whose user reduced the higher-order process they have; from data no
#: user has them, and that was the bench before issue 21's fix).
USER_BOUNDS = ("model", "true", "match")


def ude_as_user(proc, reduced, base: dict, delta: float, ts: float, base_pid, unmodelled, *,
                bounds_on: str = "match", box=None) -> dict:
    """ude-opt as a user runs it: one design on the model bounded by the rule (``bounds_on``, :data:`USER_BOUNDS`:
    as robust as the rule at every corner of the model's uncertainty, or the rule's Ms and noise gain on the model,
    or on the true process), the unmodelled-dynamics bound on, the rule as a seed; scored on the true process.
    The PM/DM/GM floors are the product's defaults lowered to the rule's own (on the true process with
    ``"true"``, else on the model).

    ``box``: from data, the identification's 95 % ``((b0_lo, b0_hi), (L_lo, L_hi))`` with the other parameters held
    (``identification.box.conditional_box``: ``mavtune identify``'s ``box_ci``, which ``mavtune design --model-file
    --robust`` holds), the bounds and the margin floors held at its corners too; None on the half-rule table.

    ``matched`` (a comparison at equal Ms and noise gain) needs the design feasible on the model without
    relaxation, and its Ms and noise gain on the TRUE process within TRUE_BOUND_TOL of the RULE'S TRUE Ms and
    noise gain (whichever ``bounds_on``).
    """
    from tuning import SpecError, design

    if bounds_on not in USER_BOUNDS:
        raise ValueError(f"bounds_on must be one of {USER_BOUNDS}, got {bounds_on!r}")
    q = math.radians(0.04)
    ref = reference_for(ts, reduced)
    bounds = base if bounds_on == "true" else rule_on_model(reduced, base_pid)
    floor = _margin_floor(bounds, reduced)
    if box is not None and bounds_on == "match":
        # the floors, held at every corner, lowered to the rule's own worst over them (the rule is feasible)
        from tuning.optimize import box_corners

        at = [rule_on_model(m, base_pid) for _, m in box_corners(reduced, box)[1:]] + [bounds]
        worst = {"PM_deg": max(0.0, min(m["PM_deg"] for m in at)), "DM_s": max(0.0, min(m["DM_s"] for m in at)),
                 "GM_upper": min(m["GM_upper"] for m in at), "GM_lower": max(m["GM_lower"] for m in at)}
        floor = _margin_floor(worst, reduced)
    try:
        d = design(reduced, ref, delta=delta, ms_max=max(bounds["Ms"], 1.02), noise_max_V=bounds["noise_gain"] * q,
                   relax=False, seeds=[("rule", base_pid)] if base_pid is not None else None, unmodelled=unmodelled,
                   as_robust_as=base_pid if bounds_on == "match" else None,
                   box=box if bounds_on == "match" else None, **floor)
    except SpecError as exc:
        return {"matched": False, "why": str(exc)[:120], "bounds_on": bounds_on}
    s = score(proc, reduced, d.pid, delta, ts, lmi=False)
    o = d.optimization
    ms_ok = s["stable"] and s["Ms"] <= base["Ms"] * TRUE_BOUND_TOL
    nz_ok = s["noise_gain"] <= base["noise_gain"] * TRUE_BOUND_TOL
    out = {**s, "feasible_reduced": o["feasible"], "relaxed": o["relaxed"], "structure": o["structure"], "seed": d.seed,
           "Ms_reduced": d.margins.ms, "bounds_on": bounds_on, "Ms_bound": bounds["Ms"],
           "noise_gain_bound": bounds["noise_gain"], "seed_infeasible": o.get("seed_infeasible"),
           "matched": bool(o["feasible"] and not o["relaxed"] and ms_ok and nz_ok)}
    if not out["matched"]:
        out["why"] = ("infeasible on the model" if not o["feasible"] else
                      f"true-process Ms {s['Ms']:.3g} (rule's {base['Ms']:.3g}), noise gain {s['noise_gain']:.3g} "
                      f"(rule's {base['noise_gain']:.3g})")
    return out


def limit_row(proc, reduced, ms_max: float, noise_gain: float, floor: dict, seeds: list, ts: float) -> dict:
    """The best PID (same structure and filters as ours) optimized on the TRUE process under the same bounds.

    The solver starts from every seed that is stable on the true process (the baseline, our designs);
    the limit is the best point found that meets the bounds there.
    """
    from tuning import loop_margins
    from tuning.optimize import optimize_feedback

    q = math.radians(0.04)
    good = [p.realised(0.01) for p in seeds if p is not None and loop_margins(proc, p.realised(0.01)).stable]
    if not good:
        return {"IAE_d": math.nan, "why": "no stabilizing seed"}
    try:
        res = optimize_feedback(proc, good, ms_max=max(ms_max, 1.02), noise_max_V=noise_gain * q, table1=False,
                                lead=reduced.structure.table1_row == 4, relax=False, **floor)
    except ValueError as exc:
        return {"IAE_d": math.nan, "why": str(exc)[:120]}
    s = score(proc, reduced, res.pid, 1.0, ts, lmi=False)
    s.update(feasible=res.feasible and not res.relaxed, relaxed=res.relaxed)
    return s


def ude_default(proc, reduced, ts: float, delta: float, unmodelled=None) -> dict:
    """The product's default design (ude-opt, Ms <= 1.4, 1 V per step) on the reduced model with the unmodelled
    bound on, scored on the true process; the same without the bound (its cost in IAE_d); and the limit row at
    the same bounds on the true process."""
    from tuning import SpecError, design

    ref = reference_for(ts, reduced)
    try:
        d = design(reduced, ref, delta=delta, unmodelled=unmodelled)
        plain = design(reduced, ref, delta=delta) if unmodelled is not None else d
    except SpecError as exc:
        return {"error": str(exc)[:120], "feasible": False}
    o = d.optimization
    s = score(proc, reduced, d.pid, delta, ts, lmi=False)
    sp = score(proc, reduced, plain.pid, delta, ts, lmi=False) if plain is not d else s
    s.update(feasible=o["feasible"], relaxed=o["relaxed"], structure=o["structure"], seed=d.seed,
             table1_iae_d_sampled=o["table1_iae_d_sampled"], free_iae_d_sampled=o["free_iae_d_sampled"],
             Ms_reduced=d.margins.ms, mu_bar_reduced=d.mu_bar,
             unbounded={"Ms": sp["Ms"], "IAE_d": sp["IAE_d"], "seed": plain.seed},
             bound_cost=s["IAE_d"] / sp["IAE_d"] if sp.get("IAE_d") else math.nan,
             ms_true_ok=s["Ms"] <= TARGETS["ms_true_max"])
    floor = {"pm_min_deg": 30.0, "dm_min_s": reduced.L / 2.0, "gm_min": 2.0}
    lim = limit_row(proc, reduced, 1.4, 1.0 / math.radians(0.04), floor, [d.pid], ts)
    s["limit"] = lim
    s["ratio_to_limit"] = s["IAE_d"] / lim["IAE_d"] if math.isfinite(lim.get("IAE_d", math.nan)) else math.nan
    s["limit_Ms_true_ok"] = s["Ms"] <= 1.4 * (1 + EQUAL_TOL)
    return s


def _v2(ours: float, base: float) -> str:
    """Win/tie/loss on IAE_d with the issue's 2 % tie."""
    if not (math.isfinite(ours) and math.isfinite(base)):
        return "loss" if math.isfinite(base) else "n/a"
    rel = (ours - base) / base
    return "tie" if abs(rel) <= TIE_UDE else ("win" if rel < 0 else "loss")


# --- comparison --------------------------------------------------------------------------------

def _unreached(ours: float | None, base: float | None, lower_is_better: bool) -> str:
    """The verdict where ours could not reach the baseline's target at all: a loss."""
    return "loss"


def _verdict(ours: float | None, base: float | None, lower_is_better: bool) -> str:
    if ours is None or base is None or not (math.isfinite(ours) and math.isfinite(base)):
        if ours is not None and base is None:
            return "win"  # ours has a certificate, the baseline none
        if ours is None and base is not None:
            return "loss"
        return "n/a"
    rel = (ours - base) / max(abs(base), 1e-300)
    if abs(rel) <= TIE:
        return "tie"
    better = rel < 0 if lower_is_better else rel > 0
    return "win" if better else "loss"


def compare_process(proc: TrueProcess, order: int, delta: float, paper_baselines: list, *,
                    from_data: bool = False, user_bounds: str | None = None, bound: str = "weight") -> dict:
    from tuning import NoFeasibleTError, Scenario, SpecError, design
    from tuning.classic import classic_tunings

    ident = None
    if from_data:
        reduced, unmodelled, ident = fitted_model(proc, order)
    else:
        reduced = half_rule(proc, order)
        unmodelled = gap_weight(reduced, proc, "half-rule gap", process=bound == "process")
    classics = classic_tunings(reduced)
    if from_data and any(not c.applicable for c in classics):
        # The rules are FOPTD rules: a model outside their class (an underdamped SOPTD fit) gets none, and dropping
        # the comparison would flatter ours. Their user fits the FOPTD of the same record and applies them to it.
        rule_model = fitted_foptd(proc)
        on_foptd = {c.method: c for c in classic_tunings(rule_model)}
        classics = [c if c.applicable else on_foptd.get(c.method, c) for c in classics]
        ident["rules_on"] = rule_model.describe()
    baselines = [(c.method.upper(), c.pid) for c in classics if c.applicable]
    not_applicable = {c.method.upper(): c.reason for c in classics if not c.applicable}
    baselines += paper_baselines
    ts_guess = 20.0 * max(reduced.L, 0.05)
    pairs = []
    for label, pid in baselines:
        base = score(proc, reduced, pid, delta, ts_guess)
        row = {"rule": label, "base": base}
        ts = base.get("settling_s", math.nan)
        if not base["stable"] or not math.isfinite(base["IAE_d"]):
            row["skip"] = "baseline unstable on the true process"
        elif not (isinstance(ts, float) and math.isfinite(ts) and ts > 0):
            row["skip"] = "baseline set-point response does not settle to 2 %"
        else:
            ref = reference_for(ts, reduced)
            row["ts"] = ts
            row["ref"] = ref.to_dict()
            a = match_iae_d(proc, reduced, ref, base["IAE_d"], delta, ts)
            b = match_ms(proc, reduced, ref, base["Ms"], delta, ts, a.get("T") or 1.0)
            c = match_ms_and_noise(proc, reduced, ref, base, delta, ts, b.get("T") or a.get("T") or 1.0)
            row.update(a=a, b=b, c=c)
            # Ours unable to reach the baseline's IAE_d (a), Ms (b) or Ms and noise gain (c) at all counts as a loss.
            va, vb, vc = (_verdict if o.get("matched") else _unreached for o in (a, b, c))
            row["verdict"] = {
                "a_Ms": va(a.get("Ms"), base["Ms"], True),
                "a_mu": va(a.get("mu_bar"), base["mu_bar"], False),
                "a_PM": va(a.get("PM_deg"), base["PM_deg"], False),
                "a_DM": va(a.get("DM_s"), base["DM_s"], False),
                "a_noise": va(a.get("noise_gain"), base["noise_gain"], True),
                "b_IAEd": vb(b.get("IAE_d"), base["IAE_d"], True),
                "b_IAE": vb(b.get("IAE"), base["IAE"], True),
                "b_noise": vb(b.get("noise_gain"), base["noise_gain"], True),
                "c_IAEd": vc(c.get("IAE_d"), base["IAE_d"], True),
                "c_IAE": vc(c.get("IAE"), base["IAE"], True),
            }
            row["unreached"] = [v for v, o in (("a", a), ("b", b), ("c", c)) if not o.get("matched")]
            u = ude_as_user(proc, reduced, base, delta, ts, pid, unmodelled, box=None if ident is None else ident["box"],
                            bounds_on=user_bounds or ("match" if from_data else "true"))
            floor = _margin_floor(base, reduced)

            seeds = [pid]
            if u.get("pid"):
                from tuning import PID2DOF

                seeds.append(PID2DOF(**u["pid"]))
            lim = limit_row(proc, reduced, base["Ms"], base["noise_gain"], floor, seeds, ts)
            # The limit is the best point found: never worse than a feasible seed on the true process.
            for cand in (base, u if u.get("matched") else None):
                if cand and math.isfinite(cand.get("IAE_d", math.nan)) and not (cand["IAE_d"] >= lim.get("IAE_d", math.inf)):
                    lim = {**cand, "from_seed": True}
            row.update(u=u, limit=lim)
            row["verdict"]["u_IAEd"] = _v2(u["IAE_d"], base["IAE_d"]) if u.get("matched") else "loss"
            li = lim.get("IAE_d", math.nan)
            row["ratio"] = {"base": base["IAE_d"] / li if li else math.nan,
                            "ude": u["IAE_d"] / li if u.get("matched") and li else math.nan}
        pairs.append(row)
    settled = [p["ts"] for p in pairs if "ts" in p]
    ts_auto = statistics.median(settled) if settled else ts_guess
    auto = {"ts": ts_auto, "ts_from": "median baseline settling" if settled else "20 L (no baseline applies)"}
    # The search runs on the reduced model (all mavtune knows); when no T is feasible there at this
    # settling time, a user would ask for a slower response: 2x and 4x are tried, and reported.
    errors = []
    for slow in (1.0, 2.0, 4.0):
        ts_try = slow * ts_auto
        ref = reference_for(ts_try, reduced)
        try:
            d = design(reduced, ref, method="paper", T="auto", delta=delta, tradeoff_points=0,
                       scenario=Scenario(t_end=4 * ts_try + 20 * reduced.L, d_time=2 * ts_try + 10 * reduced.L,
                                         dt_max=_sim_step(reduced.L, 4 * ts_try, PIDLIKE)))
        except (NoFeasibleTError, SpecError) as exc:
            errors.append(f"ts={ts_try:.3g} s: {str(exc)[:90]}")
            continue
        auto.update(score(proc, reduced, d.pid, delta, ts_try), T=d.T, binding=d.search.binding, ts=ts_try,
                    slowed=slow, ref=ref.to_dict())
        break
    else:
        auto.update(error="no feasible T on the reduced model at 1x, 2x, 4x the settling time")
    auto["errors"] = errors
    ude = ude_default(proc, reduced, ts_auto, delta, unmodelled)
    curve = tradeoff(proc, reduced, auto["ts"], auto.get("T"))
    return {"process": proc.describe(), "name": proc.name, "family": proc.family, "reduced": reduced.describe(),
            "identified": ident, "unmodelled": unmodelled.source,
            "reduced_model": reduced.to_dict(), "delta": delta, "pairs": pairs, "auto": auto, "ude_default": ude,
            "not_applicable": not_applicable, "curve": curve}


@dataclass(frozen=True)
class _PidLike:  # step-size hint for the auto design's scenario (no controller time constants yet)
    N: float = 0.1
    Td: float = 0.0
    tau: float = 0.0


PIDLIKE = _PidLike()


def tradeoff(proc, reduced, ts: float, T_auto: float | None, points: int = 7) -> list[dict]:
    """Our IAE_d-Ms curve on the true process at the settling ``ts``, T over a decade each side of T_auto."""
    import numpy as np

    from tuning import SpecError

    ref = reference_for(ts, reduced)
    T0 = T_auto or ts / 10.0
    rows = []
    for T in np.geomspace(T0 / 4.0, T0 * 4.0, points):
        try:
            pid = ours_pid(reduced, ref, float(T))
        except SpecError:
            continue
        s = score(proc, reduced, pid, 1.0, ts, lmi=False)
        if s["stable"] and math.isfinite(s["IAE_d"]):
            rows.append({"T": float(T), "Ms": s["Ms"], "IAE_d": s["IAE_d"], "noise_gain": s["noise_gain"]})
    return rows


# --- report --------------------------------------------------------------------------------------

def summary(results: list[dict]) -> dict:
    keys = ("a_Ms", "a_mu", "a_PM", "a_DM", "a_noise", "b_IAEd", "b_IAE", "b_noise", "c_IAEd", "c_IAE", "u_IAEd")
    out = {}
    for rule in sorted({p["rule"] for r in results for p in r["pairs"]} | {"ALL"}):
        pairs = [p for r in results for p in r["pairs"] if "verdict" in p and (rule == "ALL" or p["rule"] == rule)]
        row = {"rule": rule, "pairs": len(pairs)}
        for k in keys:
            vs = [p["verdict"][k] for p in pairs if p["verdict"][k] != "n/a"]
            row[k] = {"win": vs.count("win"), "tie": vs.count("tie"), "loss": vs.count("loss"), "n": len(vs),
                      "win_share": vs.count("win") / len(vs) if vs else None}
        out[rule] = row
    return out


def by_family(results: list[dict]) -> list[dict]:
    """Per process family: wins of ours over all baselines on (a) Ms, (a) mu_bar, (b) IAE_d, (c) IAE_d,
    and the processes where ours beats every baseline on (a) Ms."""
    rows = []
    for fam in dict.fromkeys(r["family"] for r in results):
        procs = [r for r in results if r["family"] == fam]
        pairs = [p for r in procs for p in r["pairs"] if "verdict" in p]
        row = {"family": fam, "processes": len(procs), "pairs": len(pairs)}
        for k in ("a_Ms", "a_mu", "b_IAEd", "c_IAEd"):
            vs = [p["verdict"][k] for p in pairs]
            row[k] = f"{vs.count('win')}/{len(vs)}" if vs else "-"
        row["all_a_Ms"] = f"{sum(1 for r in procs if r['pairs'] and all(p.get('verdict', {}).get('a_Ms') == 'win' for p in r['pairs']))}/{len(procs)}"
        rows.append(row)
    return rows


def ude_report(results: list[dict], targets: dict | None = None) -> dict:
    """ude-opt against the rules at equal Ms and no higher noise gain, ratios to the limit row, the targets
    (``targets``: :data:`TARGETS` by default, :data:`FROM_DATA_TARGETS` for ``--from-data``)."""
    TARGETS = globals()["TARGETS"] if targets is None else targets  # noqa: N806 (the module's table, or the run's)
    out = {"by_rule": {}, "pairs": [], "default": []}
    for r in results:
        for p in r["pairs"]:
            if "verdict" not in p:
                continue
            u, lim = p.get("u", {}), p.get("limit", {})
            loss = u["IAE_d"] / p["base"]["IAE_d"] if u.get("matched") and p["base"]["IAE_d"] else math.nan
            out["pairs"].append({"process": r["name"], "rule": p["rule"], "Ms": p["base"]["Ms"], "r_rule": loss,
                                 "seed": u.get("seed"), "uMs_any": u.get("Ms"),
                                 "ng": p["base"]["noise_gain"], "IAEd": p["base"]["IAE_d"],
                                 "uMs": u.get("Ms") if u.get("matched") else None,
                                 "ung": u.get("noise_gain") if u.get("matched") else None,
                                 "uIAEd": u.get("IAE_d") if u.get("matched") else None,
                                 "limIAEd": lim.get("IAE_d"), "rb": p["ratio"]["base"], "ru": p["ratio"]["ude"],
                                 "verdict": p["verdict"]["u_IAEd"] + ("" if u.get("matched") else f" ({u.get('why', '')[:50]})")})
    for rule in sorted({q["rule"] for q in out["pairs"]} | {"ALL"}):
        rows = [q for q in out["pairs"] if rule == "ALL" or q["rule"] == rule]
        vs = [q["verdict"].split()[0] for q in rows]
        rb = [q["rb"] for q in rows if q["rb"] is not None and math.isfinite(q["rb"])]
        ru = [q["ru"] for q in rows if q["ru"] is not None and math.isfinite(q["ru"])]
        rr = [q["r_rule"] for q in rows if math.isfinite(q["r_rule"])]
        out["by_rule"][rule] = {"n": len(vs), "win": vs.count("win"), "tie": vs.count("tie"), "loss": vs.count("loss"),
                                "worst_ratio_to_rule": max(rr, default=None), "unmatched": sum(1 for q in rows if q["uMs"] is None),
                                "win_share": vs.count("win") / len(vs) if vs else None,
                                "rule_ratio_median": statistics.median(rb) if rb else None, "rule_ratio_worst": max(rb, default=None),
                                "ude_ratio_median": statistics.median(ru) if ru else None, "ude_ratio_worst": max(ru, default=None)}
    for r in results:
        d = r.get("ude_default", {})
        pa = r["auto"]
        lim = d.get("limit", {}).get("IAE_d", math.nan)
        out["default"].append({"process": r["name"], "Ms": d.get("Ms"), "ng": d.get("noise_gain"), "IAEd": d.get("IAE_d"),
                               "limIAEd": lim, "ratio": d.get("ratio_to_limit"), "structure": d.get("structure"),
                               "feasible": d.get("feasible"), "relaxed": "; ".join(d.get("relaxed") or []) or d.get("error", ""),
                               "Ms0": (d.get("unbounded") or {}).get("Ms"), "IAEd0": (d.get("unbounded") or {}).get("IAE_d"),
                               "cost": d.get("bound_cost"), "seed": d.get("seed"), "ms_ok": d.get("ms_true_ok"),
                               "pMs": pa.get("Ms"), "pIAEd": pa.get("IAE_d"),
                               "pratio": pa.get("IAE_d", math.nan) / lim if lim and math.isfinite(lim) else None})
    ratios = [q["ratio"] for q in out["default"] if q["ratio"] is not None and math.isfinite(q["ratio"])]
    infeasible = sum(1 for q in out["default"] if not q["feasible"])
    relaxed = sum(1 for q in out["default"] if q["feasible"] and q["relaxed"])
    hover = [q for q in out["pairs"] if q["process"] == "hover rig"]
    simc, amigo = out["by_rule"].get("SIMC", {}), out["by_rule"].get("AMIGO", {})
    worst = max((q["r_rule"] for q in out["pairs"] if math.isfinite(q["r_rule"])), default=None)
    ms_true = [q["Ms"] for q in out["default"] if q["Ms"] is not None]
    costs = [q["cost"] for q in out["default"] if q["cost"] is not None and math.isfinite(q["cost"])]
    out["targets"] = {
        "win_share_vs_simc": {"value": simc.get("win_share"), "target": TARGETS["win_share_vs_simc"]},
        "win_share_vs_amigo": {"value": amigo.get("win_share"), "target": TARGETS["win_share_vs_amigo"]},
        "worst_loss_ratio": {"value": worst, "target": TARGETS["worst_loss"],
                             "unmatched": sum(1 for q in out["pairs"] if q["uMs"] is None)},
        "ms_true_with_bound": {"value": max(ms_true, default=None), "of": len(ms_true),
                               "over": sum(1 for v in ms_true if v > TARGETS["ms_true_max"]), "target": TARGETS["ms_true_max"],
                               "bound_cost_median": statistics.median(costs) if costs else None,
                               "bound_cost_worst": max(costs, default=None)},
        "median_ratio_to_limit": {"value": statistics.median(ratios) if ratios else None,
                                  "worst": max(ratios, default=None), "target": TARGETS["median_ratio_to_limit"]},
        "hover_beats_simc_and_lqr": {"value": {q["rule"]: q["verdict"] for q in hover}, "target": "win vs SIMC and LQR"},
        "infeasible": {"value": infeasible, "relaxed": relaxed, "of": len(out["default"]), "target": TARGETS["infeasible"]},
    }
    t = out["targets"]
    t["win_share_vs_simc"]["met"] = (simc.get("win_share") or 0) >= TARGETS["win_share_vs_simc"]
    t["win_share_vs_amigo"]["met"] = (amigo.get("win_share") or 0) >= TARGETS["win_share_vs_amigo"]
    t["worst_loss_ratio"]["met"] = worst is not None and worst <= TARGETS["worst_loss"] and not t["worst_loss_ratio"]["unmatched"]
    t["ms_true_with_bound"]["met"] = bool(ms_true) and max(ms_true) <= TARGETS["ms_true_max"] and len(ms_true) == len(out["default"])
    t["median_ratio_to_limit"]["met"] = bool(ratios) and statistics.median(ratios) <= TARGETS["median_ratio_to_limit"]
    t["hover_beats_simc_and_lqr"]["met"] = all(q["verdict"].startswith("win") for q in hover if q["rule"] in ("SIMC", "LQR")) and bool(hover)
    t["infeasible"]["met"] = infeasible == 0
    return out


def print_ude_report(rep: dict) -> None:
    print()
    print("ude-opt (default design mode) at equal Ms and no higher noise gain than each rule, on the TRUE process; "
          "limit = best PID optimized on the true process under the same bounds; r = IAE_d / limit's")
    print_table(rep["pairs"], [("process", "process", ""), ("rule", "rule", ""), ("Ms", "Ms", ".3g"), ("ng", "ng", ".3g"),
                               ("IAEd", "rule IAE_d", ".4g"), ("uMs", "|ude Ms", ".3g"), ("ung", "ude ng", ".3g"),
                               ("uIAEd", "ude IAE_d", ".4g"), ("limIAEd", "|limit IAE_d", ".4g"), ("rb", "r rule", ".3f"),
                               ("ru", "r ude", ".3f"), ("r_rule", "ude/rule", ".3f"), ("seed", "seed", ""),
                               ("verdict", "ude vs rule (2 % tie; a win needs true Ms, ng <= 1.03x the bound)", "")])
    print()
    print("ude-opt per rule: wins/ties/losses, IAE_d ratio to the limit (median / worst)")
    print_table([{"rule": k, **v} for k, v in rep["by_rule"].items()],
                [("rule", "rule", ""), ("n", "pairs", "d"), ("win", "win", "d"), ("tie", "tie", "d"), ("loss", "loss", "d"),
                 ("win_share", "win share", ".0%"), ("rule_ratio_median", "rule r med", ".3f"),
                 ("rule_ratio_worst", "rule r worst", ".3f"), ("ude_ratio_median", "ude r med", ".3f"),
                 ("ude_ratio_worst", "ude r worst", ".3f"), ("worst_ratio_to_rule", "ude/rule worst", ".3f"),
                 ("unmatched", "unmatched", "d")])
    print()
    print("Default designs (Ms <= 1.4, 1 V per 0.04 deg step, PM >= 30, DM >= L/2, GM 2) on the reduced model with the "
          "unmodelled-dynamics bound on (and without it), scored on the true process, against the limit at the same "
          "bounds; the paper's auto design for reference")
    print_table(rep["default"], [("process", "process", ""), ("Ms", "Ms", ".3g"), ("IAEd", "ude IAE_d", ".4g"),
                                 ("Ms0", "|Ms no bound", ".3g"), ("IAEd0", "IAE_d no bound", ".4g"),
                                 ("cost", "bound cost", ".3f"), ("seed", "seed", ""),
                                 ("limIAEd", "limit IAE_d", ".4g"), ("ratio", "ude/limit", ".3f"), ("structure", "structure", ""),
                                 ("pMs", "|paper Ms", ".3g"), ("pIAEd", "paper IAE_d", ".4g"), ("pratio", "paper/limit", ".3f"),
                                 ("relaxed", "relaxed / error", "")])
    print()
    print("Targets (issues 15 and 21), this run:")
    for k, v in rep["targets"].items():
        print(f"  {k:28s} {'MET' if v['met'] else 'NOT MET':8s} value={v['value']}  target={v['target']}"
              + (f"  worst={v['worst']:.3f}" if v.get("worst") else "") + (f"  relaxed={v['relaxed']}" if "relaxed" in v else ""))


def print_report(results: list[dict], summ: dict) -> None:
    rows = []
    for r in results:
        for p in r["pairs"]:
            b, a, m, c = p["base"], p.get("a", {}), p.get("b", {}), p.get("c", {})
            v = p.get("verdict", {})
            rows.append({
                "process": r["name"], "rule": p["rule"], "Ms": b["Ms"], "mu": b["mu_bar"], "PM": b["PM_deg"], "DM": b["DM_s"],
                "IAEd": b["IAE_d"], "IAE": b["IAE"], "ng": b["noise_gain"],
                "aMs": a.get("Ms"), "amu": a.get("mu_bar"), "aPM": a.get("PM_deg"), "aDM": a.get("DM_s"), "ang": a.get("noise_gain"),
                "bIAEd": m.get("IAE_d"), "bIAE": m.get("IAE"), "bng": m.get("noise_gain"),
                "cIAEd": c.get("IAE_d") if c.get("matched") else None, "cIAE": c.get("IAE") if c.get("matched") else None,
                "verdict": p.get("skip") or ("unreached:" + ",".join(p["unreached"]) + " " if p["unreached"] else "")
                + " ".join(f"{k}:{v[k][0].upper() if v[k] != 'n/a' else '-'}" for k in
                           ("a_Ms", "a_mu", "a_PM", "a_DM", "b_IAEd", "b_IAE", "c_IAEd", "c_IAE")),
            })
    print("Baseline on the true process | ours (a) at equal IAE_d | ours (b) at equal Ms | ours (c) at equal Ms and "
          "noise gain  (ng = noise gain max|C_y S|)")
    print_table(rows, [("process", "process", ""), ("rule", "rule", ""), ("Ms", "Ms", ".3g"), ("mu", "mu_bar", ".3g"),
                       ("PM", "PM", ".3g"), ("DM", "DM", ".3g"), ("IAEd", "IAE_d", ".3g"), ("IAE", "IAE", ".3g"),
                       ("ng", "ng", ".3g"), ("aMs", "|a Ms", ".3g"), ("amu", "a mu", ".3g"), ("aPM", "a PM", ".3g"),
                       ("aDM", "a DM", ".3g"), ("ang", "a ng", ".3g"), ("bIAEd", "|b IAE_d", ".3g"),
                       ("bIAE", "b IAE", ".3g"), ("bng", "b ng", ".3g"), ("cIAEd", "|c IAE_d", ".3g"),
                       ("cIAE", "c IAE", ".3g"), ("verdict", "verdict W/T/L", "")])
    print()
    print("Automatic design (T='auto', default constraints PM>=30 deg, DM>=L/2, GM>=2 on the reduced model), "
          "scored on the true process; ts slowed 2x/4x where nothing is feasible")
    print_table([{"process": r["name"], "reduced": r["reduced"], "ts": r["auto"]["ts"], "T": r["auto"].get("T"),
                  "Ms": r["auto"].get("Ms"), "mu": r["auto"].get("mu_bar"), "PM": r["auto"].get("PM_deg"),
                  "IAEd": r["auto"].get("IAE_d"), "IAE": r["auto"].get("IAE"), "ng": r["auto"].get("noise_gain"),
                  "note": r["auto"].get("error") or ", ".join(r["auto"].get("binding") or [])[:60]}
                 for r in results],
                [("process", "process", ""), ("reduced", "half-rule model", ""), ("ts", "ts", ".3g"), ("T", "T", ".3g"),
                 ("Ms", "Ms", ".3g"), ("mu", "mu_bar", ".3g"), ("PM", "PM", ".3g"), ("IAEd", "IAE_d", ".3g"),
                 ("IAE", "IAE", ".3g"), ("ng", "ng", ".3g"), ("note", "binding / error", "")])
    print()
    print("By process family: comparisons won by ours, and processes where ours beats every baseline at equal IAE_d (Ms)")
    print_table(by_family(results), [("family", "family", ""), ("processes", "processes", "d"), ("pairs", "pairs", "d"),
                                     ("a_Ms", "(a) lower Ms", ""), ("a_mu", "(a) higher mu", ""),
                                     ("b_IAEd", "(b) lower IAE_d", ""), ("c_IAEd", "(c) lower IAE_d", ""),
                                     ("all_a_Ms", "beats all (a) Ms", "")])
    print()
    print("Share of comparisons where ours wins (win/tie/loss; ties within 1 %)")
    srows = []
    for rule, row in summ.items():
        d = {"rule": rule, "pairs": row["pairs"]}
        for k in ("a_Ms", "a_mu", "a_PM", "a_DM", "a_noise", "b_IAEd", "b_IAE", "b_noise", "c_IAEd", "c_IAE"):
            c = row[k]
            d[k] = f"{c['win']}/{c['tie']}/{c['loss']}" + (f" ({100 * c['win_share']:.0f}%)" if c["win_share"] is not None else "")
        srows.append(d)
    print_table(srows, [("rule", "rule", ""), ("pairs", "pairs", "d"), ("a_Ms", "(a) lower Ms", ""),
                        ("a_mu", "(a) higher mu", ""), ("a_PM", "(a) higher PM", ""), ("a_DM", "(a) higher DM", ""),
                        ("a_noise", "(a) lower noise", ""), ("b_IAEd", "(b) lower IAE_d", ""),
                        ("b_IAE", "(b) lower IAE", ""), ("b_noise", "(b) lower noise", ""),
                        ("c_IAEd", "(c) lower IAE_d", ""), ("c_IAE", "(c) lower IAE", "")])


def plot_plane(results: list[dict], path: Path) -> None:
    """The IAE_d-Ms plane per process: our curve over T, the baselines, ours (a) and (b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    cols = min(5, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    colors = {"ZN": "tab:red", "AMIGO": "tab:green", "SIMC": "tab:orange", "IMC": "tab:purple"}
    for ax, r in zip(axes.flat, results):
        if r["curve"]:
            ax.plot([c["Ms"] for c in r["curve"]], [c["IAE_d"] for c in r["curve"]], "-", color="tab:blue", lw=1,
                    label="ours over T")
        if "Ms" in r["auto"] and math.isfinite(r["auto"].get("IAE_d", math.nan)):
            ax.plot(r["auto"]["Ms"], r["auto"]["IAE_d"], "*", color="tab:blue", ms=9, label="ours auto")
        for p in r["pairs"]:
            c = colors.get(p["rule"], "black")
            b = p["base"]
            if b["stable"] and math.isfinite(b["IAE_d"]):
                ax.plot(b["Ms"], b["IAE_d"], "o", color=c, label=p["rule"])
            for view, mk in (("a", "^"), ("b", "s"), ("c", "D")):
                o = p.get(view, {})
                if o.get("matched"):
                    ax.plot(o["Ms"], o["IAE_d"], mk, mfc="none", color=c)
        ax.set_title(r["name"], fontsize=8)
        ax.set_yscale("log")
        ax.tick_params(labelsize=6)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    handles, labels = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower right", fontsize=7)
    fig.supxlabel("Ms on the true process (hollow: ours at ^ equal IAE_d, square equal Ms, diamond equal Ms and noise gain)",
                  fontsize=8)
    fig.supylabel("IAE_d (unit disturbance step, simulated)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three processes only (smoke test)")
    parser.add_argument("--from-data", action="store_true",
                        help="design on what identification.fit_axis (structure auto) fits from a simulated open-loop step test "
                             "of the true process (noise 0.5 %%) instead of the half-rule reduction (unstable processes and "
                             "double integrators left out)")
    parser.add_argument("--only", default=None, metavar="NAMES",
                        help="comma-separated process names (as printed, e.g. 'ex2 1/(s+1)^4,foptd T=1'): only these")
    parser.add_argument("--user-bounds", choices=USER_BOUNDS, default=None,
                        help="how the simulated user bounds ude-opt by the rule: 'match' (default with --from-data: "
                             "design --as-robust-as the rule's gains, its own Ms and noise gain at every corner of the "
                             "model's uncertainty), 'model' (--ms-max/--noise-max = the rule's on the model) or 'true' "
                             "(default for the half-rule table, whose user reduced the process they have: the rule's "
                             "figures on it; from data no user has them). The win check is on the true process in every mode")
    parser.add_argument("--bound", choices=("weight", "process"), default="weight",
                        help="the half-rule table's unmodelled bound: 'weight' (default: the gap |process/model - 1| as a "
                             "multiplicative weight, the Ms and noise bounds held over it and on the model: the design "
                             "sees the reduction and a bound, as the issue's protocol has it) or 'process' (the process "
                             "reduced as the bound's reference, declared the process: the bounds held on it alone; "
                             "writes quality-process.json)")
    parser.add_argument("--no-plot", action="store_true", help="skip bench/results/quality.png")
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default bench/results/quality.json)")
    args = parser.parse_args(argv)
    if args.from_data and args.bound != "weight":
        parser.error("--bound: the half-rule table's option; from data the bound is the identification's")
    from identification import IdentificationError

    user_bounds = args.user_bounds or ("match" if args.from_data else "true")
    t0 = time.perf_counter()
    results = []
    skipped: dict[str, str] = {}
    only = None if args.only is None else {n.strip() for n in args.only.split(",") if n.strip()}
    known = {p[0].name for p in processes()}
    if only is not None and not only <= known:
        parser.error(f"--only: unknown process(es) {sorted(only - known)}; known: {sorted(known)}")
    for proc, order, delta, paper_b in processes(args.quick):
        if only is not None and proc.name not in only:
            continue
        if args.from_data and (proc.unstable or proc.integrators >= 2):
            skipped[proc.name] = ("left out: an unstable process has no open-loop step test" if proc.unstable else
                                  "left out: a double integrator's open-loop step test runs away (its output a parabola: "
                                  "0.5 % noise of the end value hides the start of the response, the input bias is "
                                  "not told from the step); it is identified closed loop")
            print(f"  {proc.name}: {skipped[proc.name]}", file=sys.stderr)
            continue
        t1 = time.perf_counter()
        try:
            results.append(compare_process(proc, order, delta, paper_b, from_data=args.from_data,
                                           user_bounds=user_bounds, bound=args.bound))
        except IdentificationError as exc:  # --from-data: the fit is the thing measured; its failure is a result
            skipped[proc.name] = f"identification failed: {exc}"
            print(f"  {proc.name}: {skipped[proc.name][:160]}", file=sys.stderr)
            continue
        print(f"  {proc.name}: {time.perf_counter() - t1:.1f} s", file=sys.stderr)
    summ = summary(results)
    print_report(results, summ)
    rep = ude_report(results, FROM_DATA_TARGETS if args.from_data else TARGETS)
    print_ude_report(rep)
    elapsed = time.perf_counter() - t0
    if skipped:
        print(f"\n{len(skipped)} process(es) not designed: " + "; ".join(f"{k}: {v[:100]}" for k, v in skipped.items()))
    data = {"processes": results, "from_data": args.from_data, "user_bounds": user_bounds, "bound": args.bound,
            "skipped": skipped, "summary": summ, "ude": rep,
            "by_family": by_family(results), "elapsed_s": elapsed, "quick": args.quick, "tie_tolerance": TIE,
            "match_tolerance": MATCH_TOL}
    out = write_json("quality-from-data" if args.from_data else ("quality" if args.bound == "weight" else "quality-process"),
                     data, args.out)
    print(f"written {out}  ({elapsed:.0f} s)")
    if not args.no_plot:
        png = (args.out.with_suffix(".png") if args.out else RESULTS / ("quality-from-data.png" if args.from_data else
                                                                           "quality.png" if args.bound == "weight" else
                                                                           "quality-process.png"))
        plot_plane(results, png)
        print(f"written {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
