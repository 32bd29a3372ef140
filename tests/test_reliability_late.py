"""Tune sessions through the fault proxy: late PARAM_VALUE echoes (and a cut among them) never leave a silent mix.

``mavtune tune`` runs as a process against the SITL process, through the fault proxy; the vehicle is
judged afterwards as :mod:`testkit.fault_sessions` says.
"""

from __future__ import annotations

import pytest

from sitl.process import SitlProcess
from testkit.fault_sessions import FAST, PARAM_SET_ID, f32, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune
from testkit.faultproxy import FaultProxy, mavlink_msgid

pytestmark = pytest.mark.timeout(300)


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


