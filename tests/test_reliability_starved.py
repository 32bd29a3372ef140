"""A tune session whose client is starved of CPU never leaves a silent mix of gains.

``mavtune tune`` runs as a process against the SITL process, through the fault proxy; the vehicle is
judged afterwards as :mod:`testkit.fault_sessions` says.
"""

from __future__ import annotations

import pytest

from sitl.process import SitlProcess
from testkit.fault_sessions import FAST, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune

pytestmark = pytest.mark.timeout(300)


STARVE = (0.025, 0.075)  # run 25 ms of every 100 ms of wall clock: a quarter of a CPU at the very most


@pytest.fixture(scope="module")
def starved_session(tmp_path_factory):
    """A roll tune whose client is starved of CPU: stopped (SIGSTOP) three quarters of the wall clock, in
    75 ms pieces, whatever else runs. Unlike a burner beside it, this takes no CPU from the rest of the suite."""
    log_dir = tmp_path_factory.mktemp("starved")
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        run, out = tune(f"udpout:127.0.0.1:{sim.port}", log_dir, *FAST, timeout=260, starve=STARVE)
        yield {"sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "now": read_vehicle(sim.port)}


def test_a_starved_client_never_leaves_a_mix(starved_session):
    s = starved_session
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    assert s["run"].stops >= 0.5 * s["run"].wall_s / sum(STARVE), s["run"].stops  # starved all along (1 per 0.1 s)
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])
