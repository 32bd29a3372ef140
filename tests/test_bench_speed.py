"""bench/speed.py: the quick run prints its table and writes every figure."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(200)


def test_quick_run(tmp_path):
    out = tmp_path / "speed.json"
    run = subprocess.run([sys.executable, "-m", "bench.speed", "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "SITL real-time factor, headless" in run.stdout
    data = json.loads(out.read_text())
    assert [d["axis"] for d in data["design"]] == ["roll/pitch", "yaw"]
    assert all(d["ude_opt_robust_s"] > 0 and d["solver_evaluations"] > 0 for d in data["design"])
    assert data["cli_design"]["wall_median_s"] > data["cli_design"]["python_startup_s"]
    assert data["identification"]["samples"] == 6001  # 60 s at 100 Hz, both ends
    for key in ("headless", "with_log", "streaming_100Hz"):
        assert data["sitl"][key]["rtf_median"] > 1.0
    for speed in ("1", "max"):
        assert data["params"][f"speed_{speed}"]["answered"] == data["params"][f"speed_{speed}"]["sent"]
