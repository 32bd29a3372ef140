"""The ``ude-opt`` design: its claims re-checked independently, optimality against a feasible point, robust mode."""

import math
from dataclasses import replace

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from identification.models import PlantModel
from tuning import PID2DOF, ReferenceModel, design, evaluate, simulate_closed_loop
from tuning.classic import classic_tunings
from tuning.margins import loop_margins, loop_ms, loop_stability
from tuning.optimize import controller_response

HOVER = PlantModel.double_integrator(0.1, 0.125)  # 0.12 s + the 5 ms sample hold, as `tune` designs it
Q_RAD = math.radians(0.04)


def dense_figures(model: PlantModel, pid, n: int = 200_000) -> dict:
    """Ms, noise gain, PM, DM and gain margins on a dense log grid, by plain numpy (no tuning code)."""
    w = np.logspace(-4, 4, n)
    s = 1j * w
    P = np.polyval(model.num, s) / np.polyval(model.den, s) * np.exp(-s * model.L)
    K = pid.Kp * (1 + 1 / (pid.Ti * s) + (pid.Td * s / (pid.N * pid.Td * s + 1) if pid.Td > 0 else 0))
    if pid.tau > 0:
        K = K * (pid.alpha * s + 1) / (pid.tau * s + 1)
    assert np.allclose(K, controller_response(pid, w))  # the solver's controller is eq. (17) with (38)
    L = K * P
    S = 1 / (1 + L)
    mag = np.abs(L)
    cross = np.nonzero(np.diff(np.sign(mag - 1)))[0]
    pm = [math.degrees(np.angle(-L[i])) for i in cross]
    dm = [math.radians(p) / w[i] for p, i in zip(pm, cross)]
    ph = np.nonzero(np.diff(np.sign(L.imag)) != 0)[0]
    ks = [1 / abs(L[i]) for i in ph if L[i].real < 0]
    return {"Ms": float(np.max(np.abs(S))), "noise_gain": float(np.max(np.abs(K * S))), "PM": min(pm), "DM": min(dm),
            "GM_lower": max([k for k in ks if k < 1], default=0.0), "GM_upper": min([k for k in ks if k > 1], default=math.inf)}


def settles(model, pid) -> bool:
    """Stability by the delay-buffer simulation: the disturbance response decays (independent of the Nyquist count)."""
    sim = simulate_closed_loop(model, pid, t_end=60 * max(pid.Ti, model.L), d_time=30 * max(pid.Ti, model.L))
    e = np.abs(sim.r - sim.y)
    n = len(e)
    return bool(np.isfinite(e).all() and e[-n // 20:].max() < 1e-3 * max(e[n // 2:].max(), 1e-12))


@pytest.mark.parametrize("model, ts", [
    (HOVER, 3.0),
    (PlantModel(b0=0.06, a0=0.0, a1=0.3, L=0.125), 3.0),  # yaw-like
    (PlantModel(b0=1.0, a0=1.0, L=1.0), 10.0),  # FOPTD, Table 1 row 2
])
def test_design_meets_every_constraint_it_claims(model, ts):
    d = design(model, ReferenceModel.from_settling(ts, order=model.order))
    o = d.optimization
    assert d.method == "ude-opt" and o["feasible"] and o["relaxed"] == []
    f = dense_figures(model, d.pid)
    # Tolerances: 0.2 % for the peaks (the design's own check runs on a 5000-point grid, this one on 200 000).
    assert f["Ms"] <= 1.4 * 1.002
    assert f["noise_gain"] * Q_RAD <= 1.0 * 1.002
    assert f["PM"] >= 30.0 and f["DM"] >= model.L / 2 * 0.999
    assert f["GM_lower"] <= 0.5 and f["GM_upper"] >= 2.0
    assert settles(model, d.pid)
    assert d.mu_bar is not None and d.mu_bar > 0  # Theorem 1's certificate still computed
    assert d.margins.ms == pytest.approx(f["Ms"], rel=2e-3) and d.margins.mt >= 1.0


@pytest.mark.parametrize("model", [
    PlantModel(b0=1.0, a0=1.0, L=1.0),  # balanced FOPTD
    PlantModel(b0=0.1, a0=0.1, L=1.0),  # lag-dominant FOPTD e^-s/(10 s + 1)
    PlantModel(b0=1.0, a0=1.0, a1=2.0, L=0.5),  # SOPTD e^-0.5s/(s + 1)^2
])
def test_not_worse_than_simc_at_equal_ms(model):
    # SIMC's controller meets the constraints set from its own figures (Ms, noise gain, margins), so it
    # is a feasible point of the problem: an optimum with a higher IAE_d means the optimizer is broken.
    simc = next(c for c in classic_tunings(model, ["simc"]) if c.applicable).pid
    m = loop_margins(model, simc)
    d = design(model, ReferenceModel.from_settling(20 * model.L, order=model.order), ms_max=m.ms,
               noise_max_V=m.noise_gain * Q_RAD, pm_min_deg=min(30.0, m.pm_deg), dm_min_s=min(model.L / 2, m.dm_s),
               gm_min=min(2.0, m.gm_upper, 1 / m.gm_lower if m.gm_lower > 0 else 2.0))
    ours, theirs = d.evaluation.sim.IAE_d, evaluate(model, simc).sim.IAE_d
    assert d.margins.ms <= m.ms * 1.002
    # 0.5 %: the two simulations' discretisation; SIMC is feasible, so worse would be a broken optimizer.
    assert ours <= theirs * 1.005, f"SIMC is a feasible point, yet the optimum is worse: {ours:.4g} > {theirs:.4g}"


def test_robust_mode_holds_ms_at_the_four_corners():
    box = ((0.085, 0.115), (0.11, 0.14))
    d = design(HOVER, ReferenceModel.from_settling(3.0), box=box)
    o = d.optimization
    assert o["robust"] and o["feasible"]
    for b0 in box[0]:
        for L in box[1]:
            corner = PlantModel.double_integrator(b0, L)
            assert dense_figures(corner, d.pid)["Ms"] <= 1.4 * 1.002, (b0, L)
            assert settles(corner, d.pid)
    assert o["binding_corner"] in o["corners"] and o["binding_corner"] != "nominal"
    nominal = design(HOVER, ReferenceModel.from_settling(3.0))
    # Holding Ms at the corners costs disturbance rejection (a smaller feasible set can only cost).
    assert d.evaluation.sim.IAE_d >= nominal.evaluation.sim.IAE_d * 0.995


def test_relaxation_is_stated_never_silent():
    # A noise cap no controller with integral action can meet: |C S| -> 1/|P(0)| = 1/K as w -> 0, so on
    # e^-s/(s+1) (K = 1) a cap of half of 1/K per sensor step is below every such loop's noise gain.
    # (On the hover's double integrator |C S| -> 0 at w -> 0: a slow enough loop meets any cap.)
    cap = 0.5 * Q_RAD
    d = design(PlantModel(b0=1.0, a0=1.0, L=1.0), ReferenceModel.from_settling(10.0, order=1), noise_max_V=cap)
    o = d.optimization
    assert o["relaxed"] and "noise cap" in o["relaxed"][0]
    assert any("relaxed" in n for n in d.notes)
    assert o["met"]["noise_max_V"] > cap


def test_paper_method_is_unchanged():
    # --method paper keeps the exact reproduction (Table 3's T = 0.26 row).
    d = design(HOVER.with_delay(0.12), ReferenceModel(1.733, 2.612), T=0.26)
    assert d.method == "paper"
    assert (d.pid.Kp, d.pid.Ti, d.pid.Td) == pytest.approx((117.79, 1.767, 0.548), rel=1e-3)


def test_setpoint_follows_the_reference_and_peak_effort_is_bounded():
    ref = ReferenceModel.from_settling(3.0)
    free = design(HOVER, ref, r_step=math.radians(5))
    capped = design(HOVER, ref, r_step=math.radians(5), u_max=3.0)
    assert free.pid.Kp == capped.pid.Kp  # the feedback part is the same; only beta, gamma change
    assert capped.optimization["setpoint_fit"]["u_peak"] <= 3.0 * 1.01
    assert free.optimization["setpoint_fit"]["fit_rms"] < 0.05  # rad per rad of step


def test_design_does_not_depend_on_the_blas_thread_count():
    # SLSQP's subproblems go through BLAS; a threaded reduction rounds differently and, on this flat
    # optimum, moved the gains by up to 3 % between a 1- and a 2-thread BLAS. The design pins BLAS to
    # one thread, so the caller's setting (and the machine's core count) must not change it at all.
    box = ((0.09, 0.11), (0.108, 0.132))
    with threadpool_limits(limits=2, user_api="blas"):
        two = design(HOVER, ReferenceModel.from_settling(3.0), box=box)
    with threadpool_limits(limits=1, user_api="blas"):
        one = design(HOVER, ReferenceModel.from_settling(3.0), box=box)
    assert two.pid == one.pid  # exact: the same arithmetic in the same order


@pytest.mark.parametrize("beta, gamma", [(0.0, 0.0), (0.37, 1.9), (5.0, 0.2)])
def test_loop_margins_do_not_depend_on_the_setpoint_weights(beta, gamma):
    # ude-opt reports the margins of its last check, made before beta and gamma were fitted: valid
    # because the loop (PID_y F) has no beta or gamma in it. Exact equality, field by field.
    pid = design(HOVER, ReferenceModel.from_settling(3.0)).pid
    assert loop_margins(HOVER, replace(pid, beta=beta, gamma=gamma)) == loop_margins(HOVER, pid)


@pytest.mark.parametrize("model, kp", [
    (HOVER, 30.0), (HOVER, 400.0),  # a stable hover loop and one with far too much gain
    (PlantModel(b0=1.5, a0=-1.0, L=0.3), 1.0),  # open-loop unstable plant
    (PlantModel(b0=1.0, a0=1.0, a1=2.0, L=0.5), 0.8),
])
def test_screening_functions_give_exactly_the_margins_figures(model, kp):
    # The seeds are screened with loop_stability / loop_ms instead of the full loop_margins: the
    # same grid and the same Nyquist count, so the figures must be equal, not merely close.
    pid = PID2DOF(Kp=kp, Ti=2.0, Td=0.4, N=0.1)
    m = loop_margins(model, pid)
    assert loop_stability(model, pid) == (m.stable, m.ms)
    assert loop_ms(model, pid) == m.ms


@pytest.mark.parametrize("model, ts", [(HOVER, 3.0), (PlantModel(b0=1.0, a0=-1.0, L=0.2), 4.0),
                                       (PlantModel(b0=1.0, a0=1.0, L=1.0), 10.0)])
def test_seed_screening_picks_what_checking_every_candidate_would(model, ts):
    # _seeds runs the Nyquist count lazily, in key order; the eager rule it replaces: keep the stable
    # candidates, sort by (not near the Ms bound, Ti/Kp if near else Ms), take the first.
    from tuning.filters import noise_limited_filters
    from tuning.table1 import table1_gains
    from tuning.udeopt import _seeds

    ref = ReferenceModel.from_settling(ts, order=model.order)
    got = _seeds(model, ref, Q_RAD, 1.0, 1.4)

    def best(r):
        scored = []
        for T in np.geomspace(r.settling_estimate_s / 300.0, 2.0 * r.settling_estimate_s, 9):
            try:
                pid = noise_limited_filters(table1_gains(model, r, float(T), N=0.1), quantization_rad=Q_RAD,
                                            effort_noise_max_V=1.0)[0]
            except ValueError:
                continue
            m = loop_margins(model, pid)
            if m.stable:
                near = m.ms <= 1.0 + 1.3 * 0.4
                scored.append((not near, abs(pid.Ti / pid.Kp) if near else m.ms, pid))
        return sorted(scored, key=lambda s: (s[0], s[1]))

    first = best(ref)
    assert first and got[0] == ("table1", first[0][2])
    if first[0][0]:  # not near the bound: the best of the faster/slower references is the second seed
        others = sorted((s for k in (0.5, 2.0, 0.25, 4.0) for s in best(
            ReferenceModel(a0m=ref.a0m * k, a1m=None if ref.a1m is None else ref.a1m * math.sqrt(k)))),
            key=lambda s: (s[0], s[1]))
        assert got[1] == ("table1-scaled-ref", others[0][2])
