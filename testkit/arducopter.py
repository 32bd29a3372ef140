"""Helpers for tests and benches that tune the real ArduCopter SITL: what a user does before a tune.

The bundled firmware boots with ``FS_GCS_ENABLE`` 0 (GCS failsafe off), which ``mavtune tune``
refuses to fly; a user sets it first with ``mavtune params set``, and so do the tests.
``FS_GCS_TIMEOUT`` is in vehicle seconds while mavtune's GCS heartbeat comes once a *wall* second:
at a SITL speed-up of 5 the firmware's 5 s would be one wall second, and a busy machine's late
heartbeat would land the vehicle mid-tune (seen). So the timeout is scaled by the speed-up, as PX4's
SITL start script scales ``COM_DL_LOSS_T``: 5 s of wall clock, as on a real vehicle.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

__all__ = ["LAND", "GCS_TIMEOUT_WALL_S", "set_gcs_failsafe"]

ROOT = Path(__file__).resolve().parents[1]
LAND = 5  # FS_GCS_ENABLE 5: land when the GCS link is lost
GCS_TIMEOUT_WALL_S = 5.0  # the firmware's default FS_GCS_TIMEOUT, in wall seconds


def set_gcs_failsafe(url: str, speedup: float, value: int = LAND, timeout: float = 60.0) -> float:
    """``mavtune params set FS_GCS_ENABLE=value FS_GCS_TIMEOUT=5*speedup --connect url``, as a user runs it.

    Returns the ``FS_GCS_TIMEOUT`` set (vehicle s); AssertionError if the command fails.
    """
    gcs_timeout = min(120.0, GCS_TIMEOUT_WALL_S * float(speedup))  # the parameter's documented maximum
    proc = subprocess.run([sys.executable, "-m", "cli", "params", "set", f"FS_GCS_ENABLE={value}",
                           f"FS_GCS_TIMEOUT={gcs_timeout:g}", "--connect", url, "--json"],
                          check=False, capture_output=True, text=True, timeout=timeout, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-1000:]
    out = json.loads(proc.stdout)
    assert out["params"]["FS_GCS_ENABLE"] == value and out["params"]["FS_GCS_TIMEOUT"] == gcs_timeout, out
    return gcs_timeout
