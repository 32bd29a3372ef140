"""Tune sessions through the fault proxy: a link cut mid-push (for 6 s, or for good) never leaves a silent mix.

``mavtune tune`` runs as a process against the SITL process, through the fault proxy; the vehicle is
judged afterwards as :mod:`testkit.fault_sessions` says.
"""

from __future__ import annotations

import pytest

from sitl.process import SitlProcess
from testkit.fuzz import HOV_NAMES
from testkit.fault_sessions import FAST, PARAM_SET_ID, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune
from testkit.faultproxy import FaultProxy, mavlink_msgid

pytestmark = pytest.mark.timeout(300)
SPEED = "10"  # vehicle seconds per wall second: a roll tune takes ~6 s of wall time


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

