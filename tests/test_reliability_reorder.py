"""Tune sessions through the fault proxy: reordered telemetry identifies as a clean link does.

``mavtune tune`` runs as a process against the SITL process, through the fault proxy; the vehicle is
judged afterwards as :mod:`testkit.fault_sessions` says.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl.process import SitlProcess
from testkit.fault_sessions import FAST, tune
from testkit.faultproxy import FaultProxy

pytestmark = pytest.mark.timeout(300)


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
    # 3 ms: the bug shifted L by 4.3-26 ms; two runs of the SITL differ by up to 2.01 ms beside two CPU burners
    # (the seeds fix the noise, not the host's scheduling of the real-time link)
    assert abs(reordered["L"] - clean["L"]) < 0.003, (clean, reordered)  # s
    assert abs(reordered["b0"] / clean["b0"] - 1) < 0.01, (clean, reordered)


