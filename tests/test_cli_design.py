"""`mavtune design` / `mavtune evaluate` as a user runs them: the command's own entry point (``cli.main.main``)
in this process, and once as a child process (exit code, stdout holding exactly the JSON)."""

import json
import subprocess
import sys

import pytest

from testkit.cli_runs import run_main

HOVER = ["--num", "0.1", "--den", "1", "0", "0", "--delay", "0.12"]


def run(*args, stdin=None):
    return run_main(args, stdin=stdin)


def test_design_as_a_child_process_prints_one_json_object():
    proc = subprocess.run([sys.executable, "-m", "cli", "design", *HOVER, "--settling", "3", "--method", "paper", "--T", "0.26", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["T"] == pytest.approx(0.26)  # the whole stdout is the one object
    bad = subprocess.run([sys.executable, "-m", "cli", "design", "--num", "1e300", "--den", "1", "1"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_design_table3_row_T026_json():
    # Done-when: within 2 % of Table 3's T = 0.26 row (Kp 117.8, Ti 1.77, Td 0.55, beta 0.15, alpha 0.12).
    p = run("design", *HOVER, "--a0m", "1.733", "--a1m", "2.612", "--T", "0.26", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    for k, printed in (("Kp", 117.8), ("Ti", 1.77), ("Td", 0.55), ("beta", 0.15), ("alpha", 0.12)):
        assert d[k] == pytest.approx(printed, rel=0.02), k
    for k in ("Kp", "Ti", "Td", "beta", "gamma", "N", "alpha", "tau", "T", "a0m", "a1m", "IAE_d", "GM", "PM_deg",
              "DM_s", "mu_bar", "delta"):
        assert k in d
    assert d["IAE_d"] == pytest.approx(0.015, rel=1e-3)
    assert d["tau"] > 0  # a proper F(s) is always designed


def test_evaluate_prints_what_design_prints_for_its_gains():
    p = run("design", *HOVER, "--settling", "3", "--T", "0.5", "--json")
    d = json.loads(p.stdout)
    gains = ",".join(f"{k}={d[k]!r}" for k in ("Kp", "Ti", "Td", "beta", "gamma", "N", "alpha", "tau"))
    e = json.loads(run("evaluate", *HOVER, "--pid", gains, "--json").stdout)
    for k in ("GM", "GM_lower", "GM_upper", "PM_deg", "DM_s", "mu_bar", "Ms", "IAE", "ITAE", "RMSE", "TV"):
        assert e[k] == pytest.approx(d[k], rel=1e-6), k
    assert e["IAE_d"] == pytest.approx(d["IAE_d_sim"], rel=1e-6)


def test_evaluate_lqr_human_table():
    p = run("evaluate", *HOVER, "--pid", "Kp=113.7,Ti=1.84,Td=0.32,beta=0,gamma=0,N=0.1")
    assert p.returncode == 0, p.stderr
    assert "mu_bar=0.0063" in p.stdout and "PM=" in p.stdout and "GM lower=" in p.stdout


def test_design_auto_shows_choice_and_tradeoff():
    p = run("design", *HOVER, "--settling", "3", "--method", "paper", "--T", "auto", "--delta", "1")
    assert p.returncode == 0, p.stderr
    assert "binding just below" in p.stdout and "trade-off" in p.stdout


def test_design_auto_json_meets_its_constraints():
    d = json.loads(run("design", *HOVER, "--settling", "3", "--method", "paper", "--T", "auto", "--json").stdout)
    assert d["stable"] and d["PM_deg"] >= 30 and d["GM_upper"] >= 2 and d["GM_lower"] <= 0.5 and d["DM_s"] >= 0.06
    assert d["search"]["tradeoff"] and d["binding"]


def test_design_default_is_ude_opt_and_meets_its_constraints():
    # The default method: Ms <= 1.4 (0.1 % for the 5000-point grid), noise 1 V per 0.04 deg step, PM, DM, GMs.
    p = run("design", *HOVER, "--settling", "3", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["method"] == "ude-opt" and d["feasible"] and d["relaxed"] == []
    assert d["Ms"] <= 1.4 * 1.001 and d["noise_gain"] * 0.04 * 3.141592653589793 / 180 <= 1.001
    assert d["PM_deg"] >= 30 and d["DM_s"] >= 0.06 and d["GM_lower"] <= 0.5 and d["GM_upper"] >= 2
    assert d["mu_bar"] is not None and d["mu_bar"] > 0  # the certificate is still computed
    assert d["GM_lower_dB"] == pytest.approx(20 * __import__("math").log10(d["GM_lower"]), rel=1e-9)
    assert d["optimization"]["structure"] in ("table1", "free") and "Mt" in d


def test_design_robust_needs_intervals_and_uses_them(tmp_path):
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"b0": 0.1, "L": 0.12, "b0_ci": [0.09, 0.11], "L_ci": [0.11, 0.13]}))
    p = run("design", "--model-file", str(f), "--settling", "3", "--robust", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    o = d["optimization"]
    assert o["robust"] and o["box"] == {"b0": [0.09, 0.11], "L": [0.11, 0.13]}
    assert set(o["corners"]) == {"nominal", "b0_lo,L_lo", "b0_lo,L_hi", "b0_hi,L_lo", "b0_hi,L_hi"}
    assert o["binding_corner"] in o["corners"]
    assert max(c["Ms"] for c in o["corners"].values()) <= 1.4 * 1.001
    # mavtune identify's box (each interval with the model's other parameters held) is the one held where present
    f.write_text(json.dumps({"b0": 0.1, "L": 0.12, "b0_ci": [0.09, 0.11], "L_ci": [0.11, 0.13],
                             "extra": {"box_ci": {"b0": [0.095, 0.105], "L": [0.115, 0.125]}}}))
    p = run("design", "--model-file", str(f), "--settling", "3", "--robust", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["optimization"]["box"] == {"b0": [0.095, 0.105], "L": [0.115, 0.125]}
    f.write_text(json.dumps({"b0": 0.1, "L": 0.12}))
    p = run("design", "--model-file", str(f), "--settling", "3", "--robust")
    assert p.returncode != 0 and "b0_ci" in p.stderr


@pytest.mark.parametrize("args, words", [
    (["--settling", "1e9"], "settling time"),
    (["--settling", "1e4"], "settling time"),
    (["--settling", "3", "--method", "paper", "--T", "1e6"], "T = 1e+06"),
    (["--settling", "3", "--ms-max", "0.9"], "--ms-max"),
    (["--settling", "3", "--ms-max", "nan"], "--ms-max"),
    (["--settling", "3", "--method", "ude-opt", "--T", "0.3"], "--method paper"),
])
def test_unbounded_inputs_refused_up_front(args, words):
    # Each of these once ran out of memory or for minutes; now one line naming the range, fast.
    p = run("design", *HOVER, *args)
    assert p.returncode != 0
    assert words.lower() in p.stderr.strip().splitlines()[-1].lower(), p.stderr


def test_unstable_paper_design_prints_no_margins_and_warns():
    # The paper's T = 0.13 is unstable with the true delay (docs/tuning.md): no Ms, no PM, a warning.
    p = run("design", *HOVER, "--a0m", "1.733", "--a1m", "2.612", "--T", "0.13")
    assert p.returncode == 0, p.stderr
    assert "UNSTABLE" in p.stdout and "Ms=" not in p.stdout and "PM=" not in p.stdout
    p = run("design", *HOVER, "--a0m", "1.733", "--a1m", "2.612", "--T", "0.26")
    assert "low phase margin" in p.stdout and "high maximum sensitivity" in p.stdout
    assert "GM lower=" in p.stdout and "dB" in p.stdout


def test_model_file_axes_and_stdin(tmp_path):
    f = tmp_path / "model.json"
    f.write_text(json.dumps({"axes": {"roll": {"b0": 0.1, "L": 0.12}, "yaw": {"b0": 0.05, "L": 0.1, "a1": 0.2}}}))
    p = run("design", "--model-file", str(f), "--axis", "roll", "--settling", "3", "--T", "0.26", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["model"]["structure"] == "di"
    p = run("design", "--model-file", "-", "--settling", "3", "--T", "0.5", "--json", stdin=json.dumps({"b0": 0.1, "L": 0.12}))
    assert p.returncode == 0, p.stderr


@pytest.mark.parametrize(
    "args, words",
    [
        (["design", "--num", "0.1", "--den", "0", "0", "1", "--settling", "3"], "den"),  # wrong-order denominator
        (["design", "--num", "0.1", "--den", "1", "0", "0", "1", "--settling", "3"], "order"),
        (["design", *HOVER[:-1], "-0.12", "--settling", "3"], "delay"),
        (["design", "--num", "0.1", "--den", "1", "x", "0", "--settling", "3"], "not a number"),
        (["design", *HOVER, "--settling", "3", "--method", "paper", "--mu-min", "1"], "no T"),  # infeasible spec
        (["design", *HOVER], "settling"),
        (["design", *HOVER, "--settling", "3", "--T", "abc"], "--T"),
        (["evaluate", *HOVER, "--pid", "Kp=1,Ti=0"], "Ti"),
        (["evaluate", *HOVER, "--pid", "Kp=1,Foo=2,Ti=1"], "unknown gain"),
        (["design", "--model-file", "/nonexistent.json", "--settling", "3"], "cannot read"),
    ],
)
def test_bad_input_is_one_line(args, words):
    p = run(*args)
    assert p.returncode != 0
    err = p.stderr.strip().splitlines()
    assert err and "Traceback" not in p.stderr
    assert words.lower() in err[-1].lower()
    assert len([line for line in err if "error" in line]) == 1
    assert p.stdout == ""


def test_model_file_delay_includes_the_sample_hold(tmp_path):
    # An identified L excludes the zero-order hold; with extra.hold_delay the design uses
    # L + hold, i.e. the same gains as a model given with the summed delay (exact equality).
    ident = tmp_path / "ident.json"
    ident.write_text(json.dumps({"axes": {"roll": {"b0": 0.1, "L": 0.115, "extra": {"hold_delay": 0.005}}}}))
    with_hold = run("design", "--model-file", str(ident), "--axis", "roll", "--settling", "3", "--T", "0.5", "--json")
    summed = run("design", "--num", "0.1", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3", "--T", "0.5", "--json")
    assert with_hold.returncode == 0 and summed.returncode == 0, with_hold.stderr + summed.stderr
    a, b = json.loads(with_hold.stdout), json.loads(summed.stdout)
    for key in ("Kp", "Ti", "Td", "alpha", "tau", "PM_deg", "DM_s"):
        assert a[key] == pytest.approx(b[key], rel=1e-9), key
    assert "sample hold" in with_hold.stderr
