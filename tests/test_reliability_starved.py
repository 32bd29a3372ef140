"""A tune session whose client is starved of CPU never leaves a silent mix of gains.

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

import pytest

from sitl.process import SitlProcess
from testkit.fault_sessions import mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune

pytestmark = pytest.mark.timeout(300)
# The design is not what these sessions test (test_e2e_tune and the tuning tests cover it): the
# non-robust design of the identified model is a fraction of the robust one's CPU.
FAST = ("--axes", "roll", "--no-robust")


@pytest.fixture(scope="module")
def starved_session(tmp_path_factory):
    """A roll tune whose client runs at a lower priority (nice 5: a third of a burner's CPU weight) beside
    one burner process per core (bounded to 150 s, stopped by pid): the burners take the client's CPU,
    and the tests running beside this one (the suite's other worker) see two burners, not four."""
    import os
    import subprocess
    import sys

    log_dir = tmp_path_factory.mktemp("starved")
    burn = "import time\nend = time.monotonic() + 150\nwhile time.monotonic() < end:\n    pass\n"
    burners = []
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        try:
            burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(os.cpu_count() or 2)]
            run, out = tune(f"udpout:127.0.0.1:{sim.port}", log_dir, *FAST, timeout=260, nice=5)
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
