"""bench/tune_time.py: one real 3-axis tune of the SITL process through the counting relay (--quick)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(300)


def test_quick_run_tunes_and_counts_messages(tmp_path):
    out = tmp_path / "tune_time.json"
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "tune_time.py"), "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=280, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "vehicle s" in run.stdout and "msgs down" in run.stdout
    data = json.loads(out.read_text())
    (r,) = data["runs"]
    assert r["ok"], r
    # every command the assistant sent reached the SITL: the relay's count equals the SITL's own
    assert r["messages_up"] == r["sitl_received"]
    # the step tests stream ATTITUDE and PID_TUNING (3 axes) at 100 Hz of vehicle time
    assert r["by_type_down"]["PID_TUNING"] >= 3 * 100 * r["vehicle_test_s"] * 0.9
    assert r["vehicle_test_s"] <= r["vehicle_s"] <= r["sitl_vehicle_s"]
