"""bench/quality.py and bench/_common.py: the half rule, the true-process scoring, and the script's quick run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from bench._common import TrueProcess, half_rule, mavlink_frames
from bench.quality import ours_pid, reference_for, simulate_true

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(620)


def test_half_rule_reproduces_the_papers_example_2():
    # Paper, Example 2: 1/(s+1)^4 -> 0.67/(s^2 + 1.67 s + 0.67) e^{-1.5 s} (two printed digits: 1 % tolerance)
    m = half_rule(TrueProcess("ex2", "paper", 1.0, (1.0, 1.0, 1.0, 1.0)), 2)
    assert_allclose([m.b0, m.a1, m.a0, m.L], [0.67, 1.67, 0.67, 1.5], rtol=0.01)


@pytest.mark.parametrize("proc, order, want", [
    # Skogestad (2003) sec. 3: FOPTD of e^{-s}/((s+1)(0.5s+1)(0.2s+1)): T = 1 + 0.25, theta = 1 + 0.25 + 0.2
    (TrueProcess("a", "", 2.0, (1.0, 0.5, 0.2), 1.0), 1, {"T": 1.25, "L": 1.45, "K": 2.0}),
    # inverse-response zero (1 - 0.5 s) goes into the delay in full
    (TrueProcess("b", "", 1.0, (1.0, 1.0, 1.0), rhp_zeros=(0.5,)), 2, {"T1": 1.0, "T2": 1.5, "L": 1.0, "K": 1.0}),
    # integrator kept exactly, the largest lag kept, half of the next one added to it
    (TrueProcess("c", "", 1.0, (2.0, 0.4), 0.3, integrators=1), 2, {"T2": 2.2, "L": 0.5, "k": 1.0}),
])
def test_half_rule_cases(proc, order, want):
    m = half_rule(proc, order)
    assert_allclose(m.L, want["L"], rtol=1e-12)  # exact arithmetic of the rule
    if order == 1:
        assert_allclose([m.b0 / m.a0, 1.0 / m.a0], [want["K"], want["T"]], rtol=1e-12)
    elif "k" in want:
        assert m.a0 == 0.0
        assert_allclose([1.0 / m.a1, m.b0 / m.a1], [want["T2"], want["k"]], rtol=1e-12)
    else:
        poles = np.sort(np.roots([1.0, m.a1, m.a0]).real)
        assert_allclose(sorted(-1.0 / poles), sorted([want["T1"], want["T2"]]), rtol=1e-9)
        assert_allclose(m.b0 / m.a0, want["K"], rtol=1e-12)


def test_true_process_polynomials():
    p = TrueProcess("x", "", 1.5, (0.5,), 0.3, unstable=(1.0,), rhp_zeros=(2.0,))
    assert_allclose(p.num, [-3.0, 1.5])  # 1.5 (1 - 2 s)
    assert_allclose(p.den, [0.5, 0.5, -1.0])  # (0.5 s + 1)(s - 1) = 0.5 s^2 + 0.5 s - 1


def test_true_process_goes_through_tunings_margins_like_a_plant_model():
    # The bench relies on tuning.loop_margins reading only num, den and L: a FOPTD given both ways must agree.
    from identification import PlantModel
    from tuning import PID2DOF, loop_margins

    pid = PID2DOF(Kp=0.5, Ti=1.0)
    a = loop_margins(TrueProcess("f", "", 1.0, (1.0,), 1.0), pid)
    b = loop_margins(PlantModel.from_tf([1.0], [1.0, 1.0], 1.0), pid)
    assert_allclose([a.ms, a.pm_deg, a.dm_s, a.noise_gain], [b.ms, b.pm_deg, b.dm_s, b.noise_gain], rtol=1e-9)


def test_simulated_iae_d_of_a_damped_pi_is_ti_over_kp():
    # First principles: after a unit input disturbance step the integral state must cancel it, so the
    # integral of the error is Ti/Kp; for a response without sign change IAE_d equals it. 2 % tolerance
    # for the fixed-step simulation.
    from tuning import PID2DOF

    pid = PID2DOF(Kp=0.3, Ti=1.0)
    s = simulate_true(TrueProcess("f", "", 1.0, (1.0,), 1.0), pid, 10.0)
    assert_allclose(s["IAE_d"], pid.Ti / pid.Kp, rtol=0.02)


def test_ours_is_what_design_gives():
    from identification import PlantModel
    from tuning import design

    model = PlantModel.from_tf([0.6667], [1.0, 1.6667, 0.6667], 1.5)
    ref = reference_for(12.0, model)
    assert ours_pid(model, ref, 0.6) == design(model, ref, T=0.6).pid


def test_reference_for_matches_the_measured_settling():
    # The reference model chosen for a measured 2 % settling time ts settles (plus the delay) in ts: 1 %.
    import control

    from identification import PlantModel

    model = PlantModel.from_tf([1.0], [1.0, 2.0, 1.0], 0.5)
    ref = reference_for(8.0, model)
    t = np.linspace(0, 20, 200001)
    _, y = control.step_response(ref.tf(), t)
    settled = t[np.nonzero(np.abs(y - 1) > 0.02)[0][-1] + 1] + model.L
    assert_allclose(settled, 8.0, rtol=0.01)


def test_mavlink_frames_counts_packed_frames():
    from pymavlink.dialects.v20 import ardupilotmega as mav

    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [m.heartbeat_encode(2, 0, 0, 0, 0).pack(m), m.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(m),
              m.param_value_encode(b"HOV_RLL_KP", 30.0, 9, 24, 0).pack(m)]
    assert mavlink_frames(b"".join(frames)) == [0, 30, 22]


def test_quick_run_prints_the_tables_and_writes_json(tmp_path):
    out = tmp_path / "quality.json"
    run = subprocess.run([sys.executable, "-m", "bench.quality", "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    for header in ("ours (a) at equal IAE_d", "Automatic design", "Share of comparisons where ours wins"):
        assert header in run.stdout
    data = json.loads(out.read_text())
    names = {p["name"] for p in data["processes"]}
    assert names == {"hover rig", "ex2 1/(s+1)^4", "foptd T=1"}
    assert data["summary"]["ALL"]["pairs"] > 0
    assert out.with_suffix(".png").stat().st_size > 10_000
    # ude-opt beside the paper's design, the limit row and the targets.
    assert "limit = best PID optimized on the true process" in run.stdout and "Targets (issues 15 and 21)" in run.stdout
    ude = data["ude"]
    assert set(ude["targets"]) == {"win_share_vs_simc", "win_share_vs_amigo", "worst_loss_ratio", "ms_true_with_bound",
                                   "median_ratio_to_limit", "hover_beats_simc_and_lqr", "infeasible"}
    for q in ude["pairs"]:
        if q["uIAEd"] is not None:  # matched: the true process's Ms and noise gain within 1.03x the rule's (issue 21)
            assert q["uMs"] <= q["Ms"] * 1.03 and q["ung"] <= q["ng"] * 1.03
            assert q["seed"]  # the seed that won is named
        # The limit is the best PID found on the true process: never worse than a feasible point it started from.
        assert q["limIAEd"] <= q["IAEd"] * (1 + 1e-9)


def test_step_test_and_gap_weight():
    # The simulated open-loop step test of bench --from-data: the true response plus 0.5 % noise; the gap
    # weight |other/model - 1| is 0 where the two agree (the half-rule model of a FOPTD is the FOPTD itself).
    from bench.quality import gap_weight, step_test

    proc = TrueProcess("foptd", "balanced", 2.0, (1.0,), 1.0)
    data = step_test(proc)
    late = data.t > data.t[-1] * 0.8
    assert abs(float(np.mean(data.y[late])) - 2.0) < 0.01  # the static gain, noise averaged out
    assert float(np.std(data.y[late])) == pytest.approx(0.005 * 2.0, rel=0.2)
    w = gap_weight(half_rule(proc, 1), proc, "test")
    assert max(w.weight_table[1]) < 1e-9 and w.gain_max == 1.0
    # 1/(s+1)^4 to SOPTD: |P_true/P_model| = sqrt(1 + 2.25 w^2)/(1 + w^2)^1.5 <= 1 (lags dropped): gain_max 1
    ex2 = TrueProcess("ex2", "paper", 1.0, (1.0,) * 4, 0.0)
    assert gap_weight(half_rule(ex2, 2), ex2, "test").gain_max == 1.0
    # process=True (the half-rule table: its user has the process reduced): the process is the bound's reference,
    # declared the process; by default (from data: the other fit, one more estimate) there is none
    u = gap_weight(half_rule(ex2, 2), ex2, "test", process=True)
    assert u.reference == (tuple(ex2.num), tuple(ex2.den), ex2.L) and u.reference_is_process
    assert gap_weight(half_rule(ex2, 2), ex2, "test").reference is None


def test_from_data_identifies_as_a_user_does():
    # --from-data fits with structure auto: the step test of e^-s/(s+1) gives its FOPTD (static gain 1 within 2 %,
    # the 0.5 % noise; the delay within a tenth of the lag) and the identification's unmodelled bound.
    from bench.quality import fitted_model

    proc = TrueProcess("foptd T=1", "balanced", 1.0, (1.0,), 1.0)
    model, um, info = fitted_model(proc, 1)
    assert info["structure"] == "foptd" and "lowest BIC" in info["reason"]
    assert model.b0 / model.a0 == pytest.approx(1.0, rel=0.02) and model.L == pytest.approx(1.0, abs=0.1)
    assert um.source == "identification" and "unmodelled_tau" in info
