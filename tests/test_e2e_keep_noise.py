"""End to end (issue 21, item 3): a hover SITL with soft original gains; the keep decision judges the hold's
effort noise against its own prediction (the noise of the hold before through the design's C S), not against
a multiple of the soft loop's."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from assistant.link import Link
from assistant.params import ParamClient
from contract import hover_param_name
from sitl.process import SitlProcess
from testkit.zygote import run as cli_run

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[1]
#: Soft gains (a third of the SITL's default Kp 30, twice its Ti 4): stable on the hover (b0 0.1, L 0.12 s,
#: PM about 35 deg), and any useful design makes more effort noise than they do.
SOFT = {"KP": 10.0, "TI": 8.0, "TD": 0.8}
AXES = ("roll", "pitch")


def test_soft_original_gains_keep_a_design_whose_noise_is_as_predicted(tmp_path):
    # --speed 2: the re-test must not lose telemetry on a loaded machine (the decision would be "not measurable").
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        url = f"udpout:127.0.0.1:{sim.port}"
        with Link(url) as link:
            link.wait_vehicle(5.0)
            ParamClient(link).set_many({hover_param_name(a, k): v for a in AXES for k, v in SOFT.items()})
        run = cli_run(["tune", "--connect", url, "--axes", ",".join(AXES), "--yes",
                              "--json", "--no-report", "--log-dir", str(tmp_path)],
                             timeout=200, env=dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg"), cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout)
    assert out["state"] == "done", out.get("abort_reason")
    kept = 0
    for axis in AXES:
        o = out["axes"][axis]
        assert o["original"]["Kp"] == pytest.approx(SOFT["KP"]) and o["original"]["Ti"] == pytest.approx(SOFT["TI"])
        d = o["decision"]
        hold = d["checks"]["TV_hold"]
        # The noise is judged against the prediction (and the cap), not "x4 of before".
        assert hold["predicted"] is not None and hold["predicted"] > 0, d
        assert "prediction" in hold["basis"] or "noise cap" in hold["basis"], hold
        if d["decision"] != "kept":
            continue
        kept += 1
        before, after, pred = o["before"], o["after"], o["predicted"]
        # Set-point IAE improved, as predicted (25 %: the session's own tolerance on the prediction).
        assert after["IAE"] < before["IAE"], (axis, before["IAE"], after["IAE"])
        assert abs(after["IAE"] - pred["IAE"]) <= 0.25 * pred["IAE"], (axis, after["IAE"], pred["IAE"])
        # The hold's noise is within its prediction's tolerance (+50 %) and the noise cap.
        assert after["TV_hold"] <= hold["limit"] and hold["limit"] <= 1.5 * hold["predicted"] * (1 + 1e-9), hold
        assert hold.get("noise_V_measured") is None or hold["noise_V_measured"] <= 1.5 * hold["noise_max_V"], hold
    assert kept >= 1, {a: out["axes"][a]["decision"] for a in AXES}
