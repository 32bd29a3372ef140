"""Tune sessions through the fault proxy: lossy, delayed and cut links never leave a silent mix of gains.

``mavtune tune`` runs as a process against the SITL process, through
:class:`testkit.faultproxy.FaultProxy`. Afterwards every ``HOV_*`` parameter is read
back *directly* from the SITL (a separate UDP peer, not through the proxy)
and checked against what the assistant says it did:

* state ``done``: each axis holds either all of its designed gains (kept) or
  all of its original ones (reverted/skipped), never some of each;
* ``aborted`` with ``restored``: every parameter is back at its original value;
* ``aborted`` without ``restored``: the error names every parameter that is
  not at its original value;

and the backup file restores every parameter with ``mavtune params restore``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl.process import SitlProcess
from testkit.fuzz import HOV_NAMES
from testkit.fault_sessions import PARAM_SET_ID, f32, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune
from testkit.faultproxy import FaultProxy, mavlink_msgid

pytestmark = pytest.mark.timeout(300)
SPEED = "10"  # vehicle seconds per wall second: a roll tune takes ~6 s of wall time


DESIGN_KEYS = ("Kp", "Ti", "Td", "T")


# The design is not what these sessions test (test_e2e_tune and the tuning tests cover it): the
# non-robust design of the identified model is a fraction of the robust one's CPU.
FAST = ("--axes", "roll", "--no-robust")


def _roll_tune(tmp_path_factory, name: str, faults: dict, speed: str = "2"):  # near real time: see lossy_session
    """One roll tune of a logging SITL (seed 0), through the fault proxy with ``faults``; yields while the SITL runs."""
    log_dir = tmp_path_factory.mktemp(name)
    with SitlProcess(["--speed", speed, "--log-dir", str(log_dir / "sitl")]) as sim:
        original = read_vehicle(sim.port)
        with FaultProxy(("127.0.0.1", sim.port), seed=20, lifetime=280, **faults) as proxy:
            run, out = tune(proxy.client_url, log_dir, *FAST)
            counters = proxy.counters()
        yield {"sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir, "counters": counters,
               "now": read_vehicle(sim.port)}


@pytest.fixture(scope="module")
def lossy_session(tmp_path_factory):
    """One roll tune at 20 % loss and 200 ms delay each way (+-20 ms jitter).

    Near real time (--speed 2): the 200 ms are wall time, so a fast simulator would see seconds of lag."""
    yield from _roll_tune(tmp_path_factory, "lossy", {"loss": 0.2, "delay": 0.2, "jitter": 0.02})


@pytest.fixture(scope="module")
def clean_session(tmp_path_factory):
    """The same tune over a clean link, at the lossy one's speed (same seed, same pace)."""
    yield from _roll_tune(tmp_path_factory, "clean", {})


def test_lossy_link_never_leaves_a_mix_and_the_backup_restores(lossy_session):
    s = lossy_session
    c = s["counters"]
    assert c["up"]["dropped_loss"] > 0 and c["down"]["dropped_loss"] > 0
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])


def test_tune_completes_at_20pct_loss_and_200ms_delay_with_the_clean_links_design(lossy_session, clean_session):
    """The test data come from the vehicle's own log, downloaded whole whatever the loss: the
    identified model matches the clean link's within 2 % (identification's own run-to-run scatter
    on the same seed is under 1 %; before, lost telemetry samples biased the fit and skipped the
    axis), and so does the design within 5 % (both designed for the identified model, --no-robust)."""
    run, out = lossy_session["run"], lossy_session["out"]
    assert run.returncode == 0 and out["state"] == "done", (out or {}).get("abort_reason", run.stderr[-800:])
    assert "data source: log" in run.stderr, run.stderr[-800:]
    decision = out["axes"]["roll"]["decision"]
    assert decision["decision"] in ("kept", "reverted"), decision
    clean = clean_session["out"]
    assert clean_session["run"].returncode == 0 and clean["state"] == "done", clean_session["run"].stderr[-800:]
    lossy_model, clean_model = out["axes"]["roll"]["model"], clean["axes"]["roll"]["model"]
    for key in ("b0", "L"):
        assert abs(lossy_model[key] / clean_model[key] - 1) < 0.02, (key, lossy_model[key], clean_model[key])
    lossy_design, clean_design = out["axes"]["roll"]["design"], clean["axes"]["roll"]["design"]
    for key in DESIGN_KEYS:
        assert abs(lossy_design[key] / clean_design[key] - 1) < 0.05, (key, lossy_design[key], clean_design[key])


# A 1 s cut (ridden out by the push's retries) runs in bench/reliability.py; CI time goes to the hard cases.
CUTS = {"cut-6s": 6.0, "cut-for-good": None}
# The restore's wall-clock budget: the 6 s cut must be ridden out inside it (the default 40 s);
# a link cut for good can only exhaust it, so 5 s of it tell as much as 40.
RESTORE_BUDGET = {"cut-6s": [], "cut-for-good": ["--restore-budget", "5"]}


@pytest.fixture(scope="module", params=list(CUTS))
def cut_session(request, tmp_path_factory):
    """One roll tune whose link is cut at the 4th PARAM_SET (mid-push), for 6 s or for good."""
    cut_s = CUTS[request.param]
    log_dir = tmp_path_factory.mktemp(request.param)
    # A logging SITL: the test data come from its downloaded log, which a starved client cannot lose
    # (from 100 Hz telemetry a loaded machine lost seconds and the axis was skipped: no push to cut).
    with SitlProcess(["--speed", SPEED, "--log-dir", str(log_dir / "sitl")]) as sim:
        original = read_vehicle(sim.port)
        with FaultProxy(("127.0.0.1", sim.port), seed=3, lifetime=280) as proxy:
            # Backup only reads: the 4th PARAM_SET of the session is the 4th gain of the push.
            started = proxy.cut_when(lambda p: mavlink_msgid(p) == PARAM_SET_ID, after=4, duration=cut_s)
            run, out = tune(proxy.client_url, log_dir, *FAST, *RESTORE_BUDGET[request.param], timeout=120)
        yield {"id": request.param, "sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "cut": started.is_set(), "now": read_vehicle(sim.port)}


def test_cut_mid_push_leaves_no_silent_mix(cut_session):
    s = cut_session
    run = s["run"]
    assert s["cut"], "the session never pushed: the cut did not happen"
    assert not run.hung and "Traceback" not in run.stderr, run.stderr[-2000:]
    problems = mix_problems(s["out"], run.stderr, s["original"], s["now"])
    assert not problems, (problems, run.stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    if s["id"] == "cut-6s":
        # The link is back long before the session's restore deadline: everything must be restored.
        assert s["out"]["state"] == "done" or s["out"]["restored"], s["out"]["abort_reason"]
    if s["id"] == "cut-for-good":
        assert run.returncode != 0 and not s["out"]["restored"]
        # the restore gave up at its budget (--restore-budget 5), not at the default 40 s, and says so
        assert "within the 5 s restore budget" in run.stderr, run.stderr[-1500:]
        changed = [n for n in HOV_NAMES if s["now"][n] != s["original"][n]]
        assert changed, "a push cut at its 4th parameter left nothing changed: the cut missed the push"


def test_cut_mid_push_backup_restores_everything(cut_session):
    s = cut_session
    assert s["cut"]
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])


def _identified_roll(faults: dict, log_dir: Path) -> dict:
    with SitlProcess(["--speed", "2", "--no-log", "--seed", "100"]) as sim:
        with FaultProxy(("127.0.0.1", sim.port), seed=100, lifetime=200, **faults) as proxy:
            run, out = tune(proxy.client_url, log_dir, *FAST, "--dry-run", timeout=180)
    assert out is not None and out["axes"]["roll"].get("model"), run.stderr[-1500:]
    return out["axes"]["roll"]["model"]


def test_reordered_telemetry_identifies_as_a_clean_link(tmp_path):
    """20 % of datagrams held 50 ms (overtaken by later ones): the identified roll model must
    match a clean link's. Late samples are inserted in time order, the disturbance looked up by
    time, and its ACK travels with its first step; before that, the same seeds gave L = 0.117-0.139 s
    against 0.1127 s clean (identification's own scatter on this seed: < 0.5 ms)."""
    (tmp_path / "clean").mkdir()
    (tmp_path / "reorder").mkdir()
    clean = _identified_roll({}, tmp_path / "clean")
    reordered = _identified_roll({"reorder": 0.2, "reorder_delay": 0.05}, tmp_path / "reorder")
    assert abs(reordered["L"] - clean["L"]) < 0.002, (clean, reordered)  # s
    assert abs(reordered["b0"] / clean["b0"] - 1) < 0.01, (clean, reordered)


# --- late echoes and a starved client: never a mix --------------------------------------------

PARAM_VALUE_ID = 22


@pytest.fixture(scope="module", params=["late", "late+cut"])
def late_session(request, tmp_path_factory):
    """A roll tune whose PARAM_VALUE echoes arrive 1.3 s late (the client waits 1 s per try), and
    the same with the link cut for 6 s at the 4th PARAM_SET (the restore meets the late echoes)."""
    log_dir = tmp_path_factory.mktemp(request.param.replace("+", "_"))
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        with FaultProxy(("127.0.0.1", sim.port), seed=5, lifetime=280) as proxy:
            proxy.set(direction="down", late_msgid=PARAM_VALUE_ID, late_delay=1.3)
            if request.param == "late+cut":
                proxy.cut_when(lambda p: mavlink_msgid(p) == PARAM_SET_ID, after=4, duration=6.0)
            run, out = tune(proxy.client_url, log_dir, *FAST, timeout=260)
            counters = proxy.counters()
        yield {"id": request.param, "sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "counters": counters, "now": read_vehicle(sim.port)}


def test_late_echoes_never_leave_a_mix(late_session):
    s = late_session
    assert s["counters"]["down"]["late"] > 0, "no PARAM_VALUE was delayed: the fault did not act"
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    # read back from the SITL: per axis every original or every designed value
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    if s["out"] is not None and s["out"]["state"] == "aborted":
        # the restore read everything back: what it reports is what the SITL holds
        actual = (s["out"].get("restore") or {}).get("actual") or {}
        for name, value in actual.items():
            if value is not None:
                assert f32(value) == s["now"][name], (name, value, s["now"][name])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])


@pytest.fixture(scope="module")
def starved_session(tmp_path_factory):
    """A roll tune while burner processes (2 per core, bounded to 150 s, stopped by pid) starve the client."""
    import os
    import subprocess
    import sys

    log_dir = tmp_path_factory.mktemp("starved")
    burn = "import time\nend = time.monotonic() + 150\nwhile time.monotonic() < end:\n    pass\n"
    burners = []
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        try:
            burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(2 * (os.cpu_count() or 2))]
            run, out = tune(f"udpout:127.0.0.1:{sim.port}", log_dir, *FAST, timeout=260)
        finally:
            for b in burners:
                b.kill()
            for b in burners:
                b.wait(10)
        yield {"sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "now": read_vehicle(sim.port)}


def test_a_starved_client_never_leaves_a_mix(starved_session):
    s = starved_session
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])
