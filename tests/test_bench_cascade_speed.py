"""bench/cascade_speed.py: the quick run prints its table and writes every figure."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(620)  # a wall ceiling for a starved machine: the quick run takes ~25 s idle


def test_quick_run(tmp_path):
    out = tmp_path / "cascade_speed.json"
    run = subprocess.run([sys.executable, "-m", "bench.cascade_speed", "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "gate_axis" in run.stdout and "prefix checks" in run.stdout
    data = json.loads(out.read_text())
    for key in ("ap_margins", "ap_margins_old_frd", "settles", "simulate_test", "map_design", "gate_axis", "design"):
        assert data[key]["median_s"] > 0 and data[key]["cpu_median_s"] >= 0, key
    # the fast margins are python-control's to 1e-9 on the mapped roll loop, and the gate checked prefixes
    assert data["margins_max_rel_diff"] < 1e-9
    gate = data["gate_axis"]
    assert gate["prefix_checks"] >= gate["writes"] > 0 and gate["safe"] and gate["refused"] == []
    assert data["margins"]["PM_deg"] >= 30 and data["margins"]["DM_s"] >= 0.005  # the gate's floor: pushed
