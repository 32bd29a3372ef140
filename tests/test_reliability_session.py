"""Tune sessions through the fault proxy: a lossy, delayed link never leaves a silent mix of gains.

``mavtune tune`` runs as a process against the SITL process, through the fault proxy; the vehicle is
judged afterwards as :mod:`testkit.fault_sessions` says.
"""

from __future__ import annotations

import pytest

from sitl.process import SitlProcess
from testkit.fault_sessions import FAST, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune
from testkit.faultproxy import FaultProxy

pytestmark = pytest.mark.timeout(300)
DESIGN_KEYS = ("Kp", "Ti", "Td", "T")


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


