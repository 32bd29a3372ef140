"""bench/speed.py: the quick run prints its table and writes every figure."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(620)  # a wall ceiling for a starved machine: the quick run takes ~25 s idle


def test_quick_run(tmp_path):
    out = tmp_path / "speed.json"
    run = subprocess.run([sys.executable, "-m", "bench.speed", "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "SITL real-time factor, headless" in run.stdout
    data = json.loads(out.read_text())
    assert [d["axis"] for d in data["design"]] == ["roll/pitch", "yaw"]
    assert all(d["ude_opt_robust_s"] > 0 and d["ude_opt_robust_cpu_s"] > 0 and d["solver_evaluations"] > 0
               for d in data["design"])
    cli = data["cli_design"]
    # timed separately, the command's median and one import differ by the design's ~0.3 s, less than a loaded
    # machine's spread (5.18 s against 5.21 s seen idle): only the orders of magnitude are checked here
    assert cli["wall_median_s"] > cli["python_startup_s"] > 0 and cli["libraries_import_s"] > cli["python_startup_s"]
    assert all(cli["split"][k] > 0 for k in ("libraries_s", "project_s", "compute_s"))
    # python-control is imported by the command (margins), and it imports matplotlib.pyplot
    assert {"control", "matplotlib.pyplot"} <= set(cli["import_times_s"])
    assert "`mavtune design` split" in run.stdout
    assert data["identification"]["samples"] == 6001  # 60 s at 100 Hz, both ends
    for key in ("headless", "with_log", "streaming_100Hz"):
        assert data["sitl"][key]["rtf_median"] > 1.0
    for speed in ("1", "max"):
        assert data["params"][f"speed_{speed}"]["answered"] == data["params"][f"speed_{speed}"]["sent"]
