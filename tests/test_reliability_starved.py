"""A tune session whose client is starved of CPU never leaves a silent mix of gains.

``mavtune tune`` runs as a process against the SITL process, through the fault proxy; the vehicle is
judged afterwards as :mod:`testkit.fault_sessions` says.
"""

from __future__ import annotations

import pytest

from sitl.process import SitlProcess
from testkit.fault_sessions import FAST, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def starved_session(tmp_path_factory):
    """A roll tune whose client runs at a lower priority (nice 5: a third of a burner's CPU weight), pinned
    to one CPU with a burner pinned there too (bounded to 150 s, stopped by pid): the client gets about a
    quarter of that CPU, whatever else runs, while the rest of the machine is left to the suite."""
    import os
    import subprocess
    import sys

    log_dir = tmp_path_factory.mktemp("starved")
    burn = "import time\nend = time.monotonic() + 150\nwhile time.monotonic() < end:\n    pass\n"
    burners = []
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        try:
            cpu = {min(os.sched_getaffinity(0))}
            burners = [subprocess.Popen([sys.executable, "-c", burn], preexec_fn=lambda: os.sched_setaffinity(0, cpu))]
            run, out = tune(f"udpout:127.0.0.1:{sim.port}", log_dir, *FAST, timeout=260, nice=5, cpus=cpu)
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
