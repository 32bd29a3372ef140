"""bench/tune_time.py: real tunes of the SITL process (--speed 10 and max) through the counting relay (--quick, roll only)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(620)  # a wall ceiling for a starved machine: the quick run takes ~25 s idle


def test_quick_run_tunes_and_counts_messages(tmp_path):
    out = tmp_path / "tune_time.json"
    run = subprocess.run([sys.executable, "-m", "bench.tune_time", "--quick", "--axes", "roll", "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "vehicle s" in run.stdout and "msgs down" in run.stdout
    data = json.loads(out.read_text())
    assert [r["speed"] for r in data["runs"]] == ["10", "max"]
    for r in data["runs"]:
        assert r["ok"], r
        # every command the assistant sent reached the SITL: the relay's count equals the SITL's own
        assert r["messages_up"] == r["sitl_received"]
        # identified from the vehicle's log: LOG_DATA came, no 100 Hz PID_TUNING stream
        assert r["source"] == "log" and r["log_data_msgs"] > 0 and r["download_wall_s"] > 0
        assert r["by_type_down"].get("PID_TUNING", 0) == 0
        # bytes counted by the relay: at least one 90-byte block per LOG_DATA
        assert r["bytes_down"] > 90 * r["log_data_msgs"]
        assert r["vehicle_test_s"] <= r["vehicle_s"] <= r["sitl_vehicle_s"]
