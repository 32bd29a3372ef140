"""``ude-opt`` seeds (the classic rules at their constraint-matched member, the global stage), the design
problem object, and the unmodelled-dynamics bound (issue 21)."""

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from identification.models import PlantModel
from tuning import (DesignProblem, PID2DOF, ReferenceModel, Seeds, SpecError, Unmodelled, design,
                    evaluate, loop_margins, solve)
from tuning.classic import classic_tunings
from tuning.optimize import controller_response
from tuning.unmodelled import LaggedPlant, perturbed, worst_case
from testkit.zygote import run as cli_run

Q_RAD = math.radians(0.04)


def dense(plant, pid, n: int = 200_000) -> dict:
    """Ms and noise gain max|C S| on a dense log grid by plain numpy (no tuning code but eq. (17)'s controller)."""
    w = np.logspace(-5, 4, n)
    s = 1j * w
    P = np.polyval(plant.num, s) / np.polyval(plant.den, s) * np.exp(-s * plant.L)
    C = controller_response(pid, w)
    S = 1 / (1 + C * P)
    return {"Ms": float(np.max(np.abs(S))), "noise_gain": float(np.max(np.abs(C * S)))}


def simc_pi(model: PlantModel, tc: float) -> PID2DOF:
    """SIMC's FOPTD PI (Skogestad 2003) with closed-loop time constant ``tc``: Kc = T/(K (tc + L)), tau_I = min(T, 4 (tc + L))."""
    K, T, L = model.b0 / model.a0, 1.0 / model.a0, model.L
    return PID2DOF(Kp=T / (K * (tc + L)), Ti=min(T, 4 * (tc + L)))


def test_issue_example_reaches_the_best_pid_under_the_same_bounds():
    # Issue 21: e^-s/(0.3 s + 1), Ms <= 1.4, noise cap = a SIMC PI's noise gain at Ms 1.4. Before: Kp 0.35,
    # Ti 3.9, IAE_d 10.2 (the Table 1 basin); SIMC's PI gives about 2.7 and the best PID about 2.5.
    model = PlantModel.from_tf([1 / 0.3], [1, 1 / 0.3], 1.0)
    tc = brentq(lambda t: loop_margins(model, simc_pi(model, t)).ms - 1.4, 0.05, 20.0)
    simc = simc_pi(model, tc)
    cap = loop_margins(model, simc).noise_gain * Q_RAD
    simc_iae = evaluate(model, simc).sim.IAE_d
    assert 2.6 < simc_iae < 2.8  # the issue's "about 2.7"
    d = design(model, ReferenceModel.from_settling(10.0, order=1), ms_max=1.4, noise_max_V=cap)
    o = d.optimization
    assert o["feasible"] and not o["relaxed"]
    # Within 5 % of the issue's best PID (2.5), and not worse than SIMC at the same bounds.
    assert d.evaluation.sim.IAE_d <= 1.05 * 2.5
    assert d.evaluation.sim.IAE_d <= simc_iae
    # The bounds hold on a dense grid (0.2 %: the design reports its bounds met within 2e-3).
    f = dense(model, d.pid)
    assert f["Ms"] <= 1.4 * 1.002 and f["noise_gain"] * Q_RAD <= cap * 1.002
    # The JSON names the seed that won, one of those tried.
    assert d.seed in {e["name"] for e in o["seeds"]} and d.to_dict()["seed"] == d.seed


@pytest.mark.parametrize("model, ts", [
    (PlantModel(b0=1 / 0.3, a0=1 / 0.3, L=1.0), 10.0),  # delay-dominant FOPTD
    (PlantModel(b0=1.0, a0=1.0, L=1.0), 10.0),  # balanced FOPTD
    (PlantModel(b0=0.01, a0=0.01, a1=0.2, L=1.0), 40.0),  # SOPTD 1/((10 s + 1)^2) e^-s
    (PlantModel(b0=1.0, a0=0.0, L=1.0), 20.0),  # integrating e^-s/s
])
def test_never_worse_than_a_feasible_rule(model, ts):
    # Bounds at each applicable rule's own Ms and noise gain (1 % above: the rule is feasible as published):
    # the design is at least as good as the rule, on the simulated IAE_d (2 %: the solver's sampled loop).
    ref = ReferenceModel.from_settling(ts, order=model.order)
    for c in classic_tunings(model):
        if not c.applicable:
            continue
        rule = c.pid.realised(0.01)
        m = loop_margins(model, rule)
        if not m.stable or m.ms > 2.0:
            continue
        floor = {"pm_min_deg": min(30.0, 0.98 * m.pm_deg), "dm_min_s": min(model.L / 2, 0.98 * m.dm_s),
                 "gm_min": max(1.0, min(2.0, m.gm_upper / 1.02, 1.0 / (1.02 * m.gm_lower) if m.gm_lower > 0 else 2.0))}
        d = design(model, ref, ms_max=max(1.0 + (m.ms - 1.0) * 1.01, 1.02), noise_max_V=m.noise_gain * Q_RAD * 1.01,
                   relax=False, **floor)
        assert d.optimization["feasible"], (c.method, d.notes)
        rule_iae = evaluate(model, rule).sim.IAE_d
        assert d.evaluation.sim.IAE_d <= rule_iae * 1.02, (c.method, d.seed, d.evaluation.sim.IAE_d, rule_iae)
        seeds = {e["name"]: e for e in d.optimization["seeds"]}
        assert c.method in seeds and seeds[c.method]["feasible"], c.method  # the rule entered as a seed


def test_rule_seeds_are_matched_to_the_bounds():
    # Ms 1.4 on e^-s/(s+1): ZN (Ms 2.3 as published) enters detuned (k < 1) to meet the bound on the model.
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    d = design(model, ReferenceModel.from_settling(10.0, order=1))
    seeds = {e["name"]: e for e in d.optimization["seeds"]}
    assert 0 < seeds["zn"]["k"] < 1
    zn = PID2DOF(**seeds["zn"]["gains"])
    assert loop_margins(model, zn).ms <= 1.4 * 1.002
    assert any(n.startswith("grid") for n in seeds)  # the global stage


def test_design_problem_is_what_design_builds():
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    ref = ReferenceModel.from_settling(10.0, order=1)
    a = design(model, ref, ms_max=1.5)
    from tuning.problem import default_constraints

    b = solve(DesignProblem(model, ref, constraints=default_constraints(model, ms_max=1.5)))
    assert a.pid == b.pid and a.seed == b.seed
    with pytest.raises(SpecError, match="constraints"):
        DesignProblem(model, ref, constraints={"ms_max": 1.4})
    with pytest.raises(SpecError, match="seed rules"):
        Seeds(rules=("pid-tuner",))
    # Without the rules and the global stage the solver starts from the Table 1 row only.
    c = solve(DesignProblem(model, ref, seeds=Seeds(rules=(), global_stage=False)))
    assert {e["name"] for e in c.optimization["seeds"]} <= {"table1", "table1-scaled-ref"}


def test_unmodelled_lag_holds_ms_on_the_lagged_process():
    # The half-rule FOPTD of 1/(s+1)^3 is e^{-1.5 s}/(1.5 s + 1): 1 s of lag went into the delay.
    model = PlantModel(b0=1 / 1.5, a0=1 / 1.5, L=1.5)
    ref = ReferenceModel.from_settling(15.0, order=1)
    tau = 1.0
    worst = perturbed(model, tau)
    plain = design(model, ref)
    held = design(model, ref, unmodelled=Unmodelled(lag_s=tau))
    # Without the bound the design's Ms on model/(tau s + 1) exceeds 1.4; with it, 1.4 holds on both.
    assert dense(worst, plain.pid)["Ms"] > 1.4 * 1.01
    assert dense(worst, held.pid)["Ms"] <= 1.4 * 1.002
    assert dense(model, held.pid)["Ms"] <= 1.4 * 1.002
    o = held.optimization
    assert o["feasible"] and "nominal+lag" in o["corners"] and o["unmodelled"]["lag_s"] == tau
    # What it costs: some disturbance rejection on the model, never a gain.
    assert held.evaluation.sim.IAE_d >= plain.evaluation.sim.IAE_d * 0.995


def test_unmodelled_weight_holds_the_worst_case_ms():
    # W(s) = 0.5 s/(0.5 s + 1) covers model/(0.5 s + 1) (|1/(tau s + 1) - 1| = |tau s/(tau s + 1)|).
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    u = Unmodelled(weight=([0.5, 0.0], [0.5, 1.0]))
    d = design(model, ReferenceModel.from_settling(10.0, order=1), unmodelled=u)
    assert d.optimization["feasible"]
    wc = worst_case(model, d.pid, u)
    assert wc["WT_max"] < 1 and wc["Ms_wc"] <= 1.4 * 1.002
    assert dense(perturbed(model, 0.5), d.pid)["Ms"] <= 1.4 * 1.002  # a member of the set
    with pytest.raises(SpecError, match="stable"):
        Unmodelled(weight=([1.0], [1.0, -1.0]))
    with pytest.raises(SpecError, match="lag_s"):
        Unmodelled(lag_s=-1.0)


def test_worst_return_over_the_lens_is_the_brute_force_minimum():
    """``min |1 + L z|`` over ``|z - 1| <= W, |z| <= g, arg z >= -phi`` against a dense sampling of that set (polar
    grid of the disk, points outside the other two dropped): equal within the grid's resolution (radius W/400,
    angle 2pi/1440, so within 0.01 W |L|); without the bounds it is ``|1 + L| - W |L|``; never above the disk."""
    from tuning.unmodelled import worst_return

    rng = np.random.default_rng(3)
    Ls = (rng.uniform(-2.0, 1.0, 40) + 1j * rng.uniform(-2.0, 1.0, 40))
    Ws = rng.uniform(0.05, 1.5, 40)
    r = np.linspace(0.0, 1.0, 401)[:, None]
    th = np.linspace(0.0, 2 * np.pi, 1441)[None, :]
    for g, ph in ((1.0, None), (1.2, None), (None, 0.1), (1.0, 0.0), (1.1, 0.3)):
        got = worst_return(Ls, Ws, g, ph)
        disk = worst_return(Ls, Ws)
        np.testing.assert_allclose(disk, np.maximum(np.abs(1 + Ls) - Ws * np.abs(Ls), 0.0), rtol=1e-12)
        assert np.all(got >= disk - 1e-12)
        for L, W, v in zip(Ls, Ws, got):
            z = (1.0 + W * r * np.exp(1j * th)).ravel()
            z = z[(np.abs(z) <= (g or np.inf)) & ((z * np.exp(1j * (ph or 0.0))).imag >= (-np.inf if ph is None else 0.0))]
            assert z.size, (L, W, g)
            brute = float(np.min(np.abs(1.0 + L * z)))
            assert brute - 0.01 * W * abs(L) <= v <= brute + 1e-9, (L, W, g, v, brute)


def test_gain_max_cuts_the_worst_case_and_is_checked():
    # model/(0.5 s + 1) is in the lens with gain_max 1 (a lag only attenuates): the lens's worst case still holds it
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    disk = Unmodelled(weight=([0.5, 0.0], [0.5, 1.0]))
    lens = Unmodelled(weight=([0.5, 0.0], [0.5, 1.0]), gain_max=1.0)
    d = design(model, ReferenceModel.from_settling(10.0, order=1), unmodelled=lens)
    assert d.optimization["feasible"] and d.optimization["unmodelled"]["gain_max"] == 1.0
    assert worst_case(model, d.pid, lens)["Ms_wc"] <= 1.4 * 1.002
    assert worst_case(model, d.pid, lens)["Ms_wc"] <= worst_case(model, d.pid, disk)["Ms_wc"]
    assert dense(perturbed(model, 0.5), d.pid)["Ms"] <= 1.4 * 1.002
    with pytest.raises(SpecError, match="gain_max"):
        Unmodelled(weight=([0.5, 0.0], [0.5, 1.0]), gain_max=0.0)
    with pytest.raises(SpecError, match="phase_lag_max"):
        Unmodelled(weight=([0.5, 0.0], [0.5, 1.0]), phase_lag_max=-0.1)


def test_pipeline_passes_one_problem():
    from assistant.pipeline import DefaultPipeline, DesignSettings
    from tuning import Constraints

    hover = PlantModel.double_integrator(0.1, 0.125)
    pipe = DefaultPipeline(DesignSettings(robust=False))
    d = pipe.design("roll", hover, Constraints(dm_min_s=0.06, ms_max=None, noise_max_V=1.0), None)
    assert d.method == "ude-opt" and d.optimization["met"]["ms_max"] == 1.4 and d.optimization["feasible"]


def test_cli_unmodelled_lag_json():
    out = cli_run(["design", "--num", "1", "--den", "1", "1", "--delay", "1",
                          "--settling", "10", "--unmodelled-lag", "0.5", "--json"],
                         timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["optimization"]["unmodelled"]["lag_s"] == 0.5 and "nominal+lag" in d["optimization"]["corners"]
    assert d["optimization"]["corners"]["nominal+lag"]["Ms"] <= 1.4 * 1.002
    assert d["seed"] in {e["name"] for e in d["optimization"]["seeds"]}
    bad = cli_run(["design", "--num", "1", "--den", "1", "1", "--delay", "1",
                          "--settling", "10", "--unmodelled-lag", "0.5", "--method", "paper", "--json"], timeout=120)
    assert bad.returncode != 0 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1
    assert "ude-opt" in bad.stderr


def test_reference_fit_is_a_corner_the_constraints_hold_on():
    # The FOPTD e^{-s}/(s + 1) with a richer fit that has one more lag of 0.4 s and 0.3 s less delay.
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    bound = {"lag_s": None, "weight": [[0.5, 0.0], [0.5, 1.0]], "gain_max": 1.0, "phase_lag_max": None,
             "significant": True, "reference_lag": 0.4, "reference_lags": 1, "reference_L": 0.7, "gain_ratio": 1.0}
    u = Unmodelled.from_identification(bound, model)
    num, den, L = u.reference
    assert np.allclose(np.polymul(model.den, [0.4, 1.0]), den) and L == 0.7 and np.allclose(num, model.num)
    assert Unmodelled.from_identification({**bound, "significant": False}, model).reference is None
    d = design(model, ReferenceModel.from_settling(10.0, order=1), unmodelled=u)
    o = d.optimization
    assert o["feasible"] and "reference" in o["corners"] and o["unmodelled"]["reference"][2] == 0.7
    plant = u.reference_plant()
    assert dense(plant, d.pid)["Ms"] <= 1.4 * 1.002
    with pytest.raises(SpecError, match="reference"):
        Unmodelled(reference=([1.0], [1.0, 1.0], -0.1))
    with pytest.raises(SpecError, match="reference"):
        Unmodelled(reference=([1.0], [1.0, 1.0]))


def test_as_robust_as_a_rule_on_every_corner():
    # A rule's gains bound the design at each corner of the box by their own figures there: the rule is a
    # feasible point, and the design is no less robust than it on any corner, at a lower IAE_d on the model.
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    box = ((0.9, 1.1), (0.9, 1.2))
    rule = next(c for c in classic_tunings(model) if c.method == "amigo").pid.realised(0.01)
    d = design(model, ReferenceModel.from_settling(10.0, order=1), box=box, as_robust_as=rule, seeds=[("rule", rule)])
    o = d.optimization
    assert o["feasible"] and not o["seeds_infeasible"], o["failures"]
    bounds = o["as_robust_as"]["bounds"]
    for b0 in box[0]:
        for L in box[1]:
            corner = PlantModel(b0=b0, a0=1.0, L=L)
            mine, its = dense(corner, d.pid), dense(corner, rule)
            assert mine["Ms"] <= its["Ms"] * 1.003, (b0, L)
            assert mine["noise_gain"] <= its["noise_gain"] * 1.003, (b0, L)
    assert set(bounds) == set(o["corners"])
    bc = o["binding_corner"]
    for text in o["binding"]:  # the binding corner's own figures against its own bounds
        if text.startswith("Ms ("):
            assert f"{o['corners'][bc]['Ms']:.4g}" in text and f"{bounds[bc]['Ms']:g}" in text, (bc, text)
    assert d.evaluation.sim.IAE_d <= evaluate(model, rule).sim.IAE_d
    with pytest.raises(SpecError, match="as_robust_as"):
        DesignProblem(model, ReferenceModel.from_settling(10.0, order=1), as_robust_as="Kp=1")


def test_a_given_seed_outside_the_bounds_is_named():
    model = PlantModel(b0=1.0, a0=1.0, L=1.0)
    wild = PID2DOF(Kp=1.5, Ti=1.0)  # Ms well above 1.4 on the model
    d = design(model, ReferenceModel.from_settling(10.0, order=1), seeds=[("wild", wild)])
    bad = {e["name"] for e in d.optimization["seeds_infeasible"]}
    assert "wild" in bad and any("wild" in n for n in d.notes)


def test_cli_as_robust_as_json():
    out = cli_run(["design", "--num", "1", "--den", "1", "1", "--delay", "1", "--settling", "10",
                   "--as-robust-as", "Kp=0.41,Ti=1.6", "--json"], timeout=120)
    assert out.returncode == 0, out.stderr
    o = json.loads(out.stdout)["optimization"]
    assert o["as_robust_as"]["gains"]["Kp"] == 0.41 and o["feasible"]
    assert o["corners"]["nominal"]["Ms"] <= o["as_robust_as"]["bounds"]["nominal"]["Ms"] * 1.002
    bad = cli_run(["design", "--num", "1", "--den", "1", "1", "--delay", "1", "--settling", "10",
                   "--as-robust-as", "Kp=0.41", "--json"], timeout=120)
    assert bad.returncode != 0 and "--as-robust-as: Ti is required" in bad.stderr


def _gap(model: PlantModel, proc: LaggedPlant, *, process: bool) -> Unmodelled:
    """The multiplicative weight of the exact gap ``|P/model - 1|`` (600 samples over six decades) with
    ``gain_max = max |P/model|``, and ``proc`` as its reference (declared the process with ``process``)."""
    w = np.logspace(-3, 3, 600) / model.L
    s = 1j * w
    ratio = (np.polyval(proc.num, s) / np.polyval(proc.den, s) * np.exp(-s * proc.L)
             / (np.polyval(model.num, s) / np.polyval(model.den, s) * np.exp(-s * model.L)))
    return Unmodelled(weight_table=(tuple(w), tuple(np.abs(ratio - 1.0))), gain_max=max(1.0, float(np.max(np.abs(ratio)))),
                      reference=(proc.num, proc.den, proc.L), reference_is_process=process)


@pytest.mark.parametrize("lags, zero, theta", [
    # Skogestad's half rule by hand: the two largest lags kept, the second plus half the third, the delay the
    # other half, the smaller lags and the inverse-response time (1/(s+1)^3: 1, 1.5, e^{-0.5 s})
    (3, 0.0, 0.5), (8, 0.0, 5.5), (3, 2.0, 2.5)])
def test_reference_declared_the_process_holds_the_bounds_on_it(lags, zero, theta):
    """``Unmodelled(reference_is_process=True)``: Ms <= 1.4 is held on the process itself (dense numpy check, the
    design's reported tolerance 0.2 %), not on the model nor over the weight's set, of which the process is one
    point. The design that holds it at every corner and over the set meets the process-only bounds too (a subset
    of them), so the process-only optimum of the objective (IAE_d on the model) is no worse, within the local
    solver's 1 %; the set's stability still holds (its worst-case Ms finite)."""
    proc = LaggedPlant(tuple(np.polymul([1.0], [-zero, 1.0]) if zero else [1.0]),
                       tuple(np.poly(np.full(lags, -1.0))), 0.0, "process")
    model = PlantModel.from_tf([1.0], np.polymul([1.0, 1.0], [1.5, 1.0]), theta)
    ref = ReferenceModel.from_settling(10.0 * theta, order=2)
    held, everywhere = (design(model, ref, noise_max_V=None, unmodelled=_gap(model, proc, process=p))
                        for p in (True, False))
    o = held.optimization
    assert o["feasible"] and everywhere.optimization["feasible"] and o["unmodelled"]["reference_is_process"]
    on_proc = dense(proc, held.pid)["Ms"]
    assert on_proc <= 1.4 * 1.002
    assert o["corners"]["reference"]["Ms"] == pytest.approx(on_proc, rel=5e-3)
    assert dense(proc, everywhere.pid)["Ms"] <= 1.4 * 1.002
    assert o["iae_d_sampled"] <= everywhere.optimization["iae_d_sampled"] * 1.01
    assert math.isfinite(worst_case(model, held.pid, _gap(model, proc, process=True))["Ms_wc"])


def test_reference_is_process_needs_a_reference():
    with pytest.raises(SpecError, match="reference_is_process needs"):
        Unmodelled(lag_s=0.5, reference_is_process=True)
    with pytest.raises(SpecError, match="True or False"):
        Unmodelled(reference=([1.0], [1.0, 1.0], 0.0), reference_is_process=1)
    u = Unmodelled(reference=([1.0], [1.0, 1.0], 0.0), reference_is_process=True)
    assert u.to_dict()["reference_is_process"] is True and Unmodelled().to_dict()["reference_is_process"] is False
