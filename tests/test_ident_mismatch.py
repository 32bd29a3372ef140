"""Identification under model mismatch: step tests of processes of higher order than the structure.

The truth table of issue 21 (``bench/identification_mismatch.py`` prints it with timings): open-loop and
closed-loop step tests, 0.5 % noise, of the higher-order and non-minimum-phase processes of ``bench/quality.py``
and the paper's Examples 1 and 2. FOPTD and SOPTD fits must reach an R^2 within 0.5 % of the direct least-squares
fit of the same structure (``scipy.optimize.least_squares`` on the simulated response, ``testkit.openloop``),
have a positive gain and report no unrecorded input change (the records have none). The unmodelled-lag bound is
checked against the true process, and real loads in the same records must still be found.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from bench.identification_mismatch import R2_TOL, mismatch_processes, record, run_case
from identification import fit_axis
from testkit.openloop import step_test

PROCS = {p.name: p for p in mismatch_processes()}
#: The suite's part of bench/identification_mismatch.py's table (which runs all eight, ~2 min of CPU): the
#: paper's two examples and the stronger inverse response, with every known limit.
SUITE = ("ex1 tank", "ex2 1/(s+1)^4", "nmp a=2")
assert set(SUITE) <= set(PROCS), sorted(PROCS)
EX2 = np.poly([-1.0] * 4)  # the paper's Example 2, 1/(s+1)^4


#: Cases that do not pass yet (bench/identification_mismatch.py measured them; docs/identification.md, Limits):
#: strict xfails with the reason, so a fix shows. None today: the SOPTD of the first-order Example 1 (its integral form
#: came out with a negative gain) is the FOPTD's SOPTD limit refined by output error, and the SOPTD of the inverse
#: response (1-2s)/(s+1)^3, whose b0 has a standard error over 50 % while its static gain has one of 5-7 %, is
#: reported with its interval and a warning (test_first_order_soptd_is_the_foptd_limit,
#: test_inverse_response_soptd_is_reported_with_its_wide_b0).
KNOWN: dict[tuple[str, str, str], str] = {}
CASES = [pytest.param(name, mode, structure, marks=pytest.mark.xfail(strict=True, reason=KNOWN[(name, mode, structure)]))
         if (name, mode, structure) in KNOWN else (name, mode, structure)
         for name in sorted(SUITE) for mode in ("open", "closed") for structure in ("foptd", "soptd")]


@pytest.mark.parametrize("name, mode, structure", CASES)
def test_mismatch_truth_table(name, mode, structure, _rows={}):  # noqa: B006 (a cache: each record fitted once)
    if (name, mode) not in _rows:
        _rows[(name, mode)] = {r["structure"]: r for r in run_case(PROCS[name], mode)}
    for row in [_rows[(name, mode)][structure]]:
        what = f"{name} {mode}-loop {row['structure']}: {row.get('model', row['error'])}"
        assert not row["error"], what
        assert row["r2"] >= row["ref_r2"] - R2_TOL, f"{what}: R^2 {row['r2']:.5f}, least squares {row['ref_r2']:.5f}"
        assert row["gain"] > 0, what
        assert not row["disturbances"], f"{what}: unrecorded input changes reported: {row['disturbances']}"


def test_issue_example2_auto_is_not_an_integrator():
    """The issue's case: 160 s at 50 Hz, a unit step at 8 s, 0.5 % noise, --structure auto --delay-max 10."""
    data = step_test([1.0], EX2, t_end=160.0, dt=0.02, t_step=8.0, seed=1)
    fit = fit_axis(data, "auto", delay_bounds=(0.0, 10.0), u_limit=None)
    assert fit.extra["structure_choice"] != "di", fit.extra["reason"]
    assert fit.model.b0 > 0 and fit.model.a0 > 0
    assert abs(fit.model.b0 / fit.model.a0 - 1.0) < 0.02  # static gain 1, the record settles (2 %: the noise)
    assert not fit.disturbances
    assert fit.fit_r2 > 0.998 - R2_TOL  # the issue's least-squares FOPTD reaches 0.998, SOPTD 0.9994


def test_unmodelled_lag_bounds_the_true_process():
    """The FOPTD of 1/(s+1)^4 leaves out lags. The bound tau_u covers the richer fit over the whole band, and the
    true process's |G_true/(k G) - 1| over its lower half (up to w_max/2, a PID's crossover region at Ms 1.4),
    within 0.01 (the fits' error at low frequency, where both are small); near w_max (the model's phase
    crossover) the step test no longer shows the tail: 0.44 true for 0.31 (documented in docs/identification.md).
    tau_u is of the size of the lags left out (between 0.05 s and the 3 s they sum to beyond the kept one)."""
    data = step_test([1.0], EX2, t_end=160.0, dt=0.02, t_step=8.0, seed=1)
    fit = fit_axis(data, "foptd", delay_bounds=(0.0, 10.0), u_limit=None)
    um = fit.to_dict()["unmodelled"]
    assert um["kind"] == "lag" and um["significant"], um
    tau = um["tau"]
    assert 0.05 < tau < 3.0, um
    w = np.geomspace(um["band"][0], um["band"][1] / 2.0, 100)
    _, g_true = signal.freqs([1.0], EX2, worN=w)
    _, g = signal.freqs(fit.model.num, fit.model.den, worN=w)
    rel = np.abs(g_true / (um["gain_ratio"] * g * np.exp(-1j * w * fit.model.L)) - 1.0)
    bound = np.abs(tau * 1j * w / (tau * 1j * w + 1.0))
    assert np.all(rel <= bound + 0.01), float(np.max(rel - bound))
    # the contract over the whole band: the bound covers the richer fit the JSON names
    w = np.geomspace(*um["band"], 200)
    gap = np.abs(np.exp(-1j * w * (um["reference_L"] - fit.model.L)) / (um["reference_lag"] * 1j * w + 1.0) ** um["reference_lags"] - 1.0)
    assert np.all(gap <= np.abs(tau * 1j * w / (tau * 1j * w + 1.0)) + 1e-9)


def test_no_unmodelled_lag_where_the_structure_is_right():
    """A true FOPTD ``e^{-s}/(2 s + 1)`` fitted as FOPTD: nothing left out beyond the noise (tau_u < 5 % of T)."""
    data = step_test([1.0], [2.0, 1.0], 1.0, t_end=120.0, dt=0.02, t_step=6.0, seed=3)
    fit = fit_axis(data, "foptd", delay_bounds=(0.0, 7.5), u_limit=None)
    assert fit.unmodelled is not None
    assert fit.unmodelled["tau"] is not None and fit.unmodelled["tau"] < 0.1, fit.unmodelled
    np.testing.assert_allclose([fit.model.b0 / fit.model.a0, 1.0 / fit.model.a0, fit.model.L], [1.0, 2.0, 1.0], rtol=0.03)


@pytest.mark.parametrize("structure", ["foptd", "soptd"])
def test_a_real_load_is_still_found(structure):
    """An unrecorded input step of 0.3 (30 % of the test step) at 60 s in an open-loop step test of 1/(s+1)^3
    (the step at 6 s): found within 0.3 s and 10 %, and nothing else (a load in the step's response zone is a
    limit, docs/identification.md)."""
    t_load = 60.0
    proc = PROCS["1/(s+1)^3"]
    data, delay_max = record(proc, "open", seed=2)
    from testkit.openloop import simulate_input

    load = np.where(data.t >= t_load - 1e-9, 0.3, 0.0)
    y = data.y + simulate_input(proc.num, proc.den, proc.L, data.t, load)
    data = type(data)(t=data.t, u=data.u, y=y, axis=data.axis, source="open-loop step with a load")
    fit = fit_axis(data, structure, delay_bounds=(0.0, delay_max), u_limit=None)
    assert len(fit.disturbances) == 1, fit.disturbances
    d = fit.disturbances[0]
    # a step's time is where the output shows it: the model's delay after the change of the input
    assert abs(d.t - fit.model.L - t_load) < 0.3 and abs(d.size - 0.3) < 0.03, (d, fit.model)
    assert fit.model.b0 > 0


@pytest.mark.parametrize("name", ["1/(s+1)^3", "ex2 1/(s+1)^4"])
def test_auto_ranks_by_the_simulated_error_and_refines(name):
    """``bench.quality --from-data``'s step test (2000 samples, 0.5 % noise, the delay searched up to 1/8 of the
    record): the direct least-squares SOPTD simulates it better than the FOPTD, so ``auto`` picks the SOPTD (its
    integral-form BIC picked the FOPTD), and the output-error refinement reaches at least the least-squares fit's
    R^2: that fit's model (two equal real poles) is one of the refined SOPTD's, on the same simulated cost
    (1e-5: the optimizers' tolerance). Unrefined, the SOPTD of 1/(s+1)^3 stopped at 0.99923 (delay 0.03 s)."""
    from bench.quality import step_test as from_data_step_test
    from testkit.openloop import ls_reference

    data = from_data_step_test(PROCS[name])
    delay_max = float(data.t[-1]) / 8.0
    ref_f = ls_reference(data, "foptd", delay_max=delay_max)
    ref_s = ls_reference(data, "soptd", delay_max=delay_max, start=ref_f)
    assert ref_s["r2"] > ref_f["r2"]  # the premise
    fit = fit_axis(data, "auto", delay_bounds=(0.0, delay_max), u_limit=None)
    assert fit.extra["structure_choice"] == "soptd", fit.extra["reason"]
    assert "output_error_refinement" in fit.extra
    assert fit.fit_r2 >= ref_s["r2"] - 1e-5, (fit.fit_r2, ref_s["r2"], fit.extra["output_error_refinement"])
    assert fit.model.b0 > 0 and fit.model.a0 > 0 and not fit.disturbances


@pytest.mark.parametrize("mode", ["open", "closed"])
def test_first_order_soptd_is_the_foptd_limit(mode):
    """The SOPTD of the paper's Example 1 tank ``3.6215/(330.46 s + 1) e^{-11.7 s}``: its integral form comes out with
    a negative gain (the second pole is free; refused before), so the fit is the FOPTD with a fast real second pole,
    refined by output error. The slow pole and the static gain are the tank's within 1 % (the record's 0.5 % noise and
    a sample of 1.7 s: the FOPTD fits 331 s and 3.622), the fast pole and the delay trade off (their sum is the
    tank's delay within a sample, 1.71 s), and the warning says the data show little of a second lag. ``b0`` (which
    goes as 1/T2) is not determined: any T2 from 0.05 to 2.5 s fits the open-loop record within a tenth of the noise's
    variance (the delay taking up the rest), so its standard error is over 50 %, while the static gain's is under 1 %."""
    data, delay_max = record(PROCS["ex1 tank"], mode)
    fit = fit_axis(data, "soptd", delay_bounds=(0.0, delay_max), u_limit=None)
    m = fit.model
    poles = np.roots(m.den)
    assert np.all(np.isreal(poles)) and np.all(poles.real < 0), m.describe()
    t1, t2 = sorted(-1.0 / poles.real, reverse=True)
    assert abs(t1 / 330.46 - 1.0) < 0.01 and abs(m.b0 / m.a0 / 3.6215 - 1.0) < 0.01, m.describe()
    assert t2 < 0.1 * t1 and abs(m.L + t2 - 11.7) < data.dt, (m.describe(), t2)
    assert m.b0 > 0 and fit.b0_ci[1] > m.b0 and not fit.disturbances
    assert "soptd_from_foptd" in fit.extra and any(w.startswith("soptd: the integral form's fit failed") for w in fit.warnings)
    assert fit.extra["b0_se"] > 0.5 * m.b0 and fit.extra["static_gain_se"] < 0.01 * fit.extra["static_gain"], fit.extra


@pytest.mark.parametrize("mode", ["open", "closed"])
def test_inverse_response_soptd_is_reported_with_its_wide_b0(mode):
    """The SOPTD of ``(1 - 2s)/(s+1)^3``: ``b0`` (the high-frequency coefficient, which no SOPTD of an inverse response
    can match) has a standard error over 50 %, its static gain ``b0/a0`` one of under 10 % (the delta method on the
    Newey-West covariance: b0 and a0 trade off). It is reported, not refused: the wide interval and the warning are
    where the user sees them, and a robust design's (b0, L) box takes b0's interval from the static gain's (identification.box_b0_interval), and
    refuses a b0 interval that reaches 0 with no such gain."""
    from assistant.pipeline import identified_box
    from identification import NotIdentifiableError

    data, delay_max = record(PROCS["nmp a=2"], mode)
    fit = fit_axis(data, "soptd", delay_bounds=(0.0, delay_max), u_limit=None)
    m = fit.model
    assert m.b0 > 0 and m.a0 > 0 and m.a1 > 0
    assert fit.extra["b0_se"] > 0.5 * m.b0
    gain, gain_se = fit.extra["static_gain"], fit.extra["static_gain_se"]
    assert gain == pytest.approx(m.b0 / m.a0) and gain_se < 0.1 * gain
    warning = [w for w in fit.warnings if w.startswith("poorly determined: b0 (the SOPTD's high-frequency gain)")]
    assert len(warning) == 1, fit.warnings
    if fit.b0_ci[0] <= 0.0:
        assert "interval reaches 0" in warning[0]
    # The robust box holds a0 and a1: its b0 interval is the static gain's as a fraction of b0 (the sign of the
    # gain is known, to 10 %), which excludes 0 where b0's own may not; a box on b0's own would be refused
    (b_lo, b_hi), _ = identified_box(m, fit)
    rel = 1.959964 * gain_se / gain
    assert (b_lo, b_hi) == (pytest.approx(max(fit.b0_ci[0], m.b0 * (1 - rel))), pytest.approx(min(fit.b0_ci[1], m.b0 * (1 + rel))))
    assert b_lo > 0.0
    with pytest.raises(NotIdentifiableError, match="does not exclude 0"):
        identified_box(m, replace(fit, b0_ci=(-0.1 * m.b0, 2 * m.b0), extra={}))
