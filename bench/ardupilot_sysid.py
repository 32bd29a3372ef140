"""The SYSID-mode disturbance test against the SIM_ENGINE_MUL torque step on the ArduCopter SITL (roll).

Run from the repository root: ``python -m bench.ardupilot_sysid [--flights N] [--t-rec S]``. Each flight (speed-up
10) flies four gain sets (default, soft, medium, tuned), each with the attitude step and the torque
step, then the SYSID mixer chirp; prints IAE_d from both (rad·s per unit output) and their ratio, and
stores ``bench/results/ardupilot_sysid.json`` (``ardupilot_sysid-trecS.json`` for a sweep length ``S``
other than ``SysidPlan``'s).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from assistant.vehicles.arducopter.flight import SysidPlan
from assistant.vehicles.arducopter.sitl import ArduCopterSitl
from testkit.arducopter import TUNED_ROLL, set_gcs_failsafe, sysid_vs_engine

SETS = {"default": {}, "soft": {"ATC_RAT_RLL_P": 0.1, "ATC_RAT_RLL_I": 0.1},
        "medium": {"ATC_RAT_RLL_P": 0.17, "ATC_RAT_RLL_I": 0.17, "ATC_ANG_RLL_P": 6.0}, "tuned": TUNED_ROLL}
OUT = Path(__file__).resolve().parent / "results" / "ardupilot_sysid.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=2)
    ap.add_argument("--t-rec", type=float, default=None, help="the sweep's length, s (default: SysidPlan's)")
    args = ap.parse_args()
    rows = []
    t0 = time.monotonic()
    for i in range(args.flights):
        with ArduCopterSitl(10.0) as sitl, tempfile.TemporaryDirectory() as tmp:
            set_gcs_failsafe(sitl.connect_url, 10.0)
            for name, (engine, est) in sysid_vs_engine(sitl.connect_url, SETS, Path(tmp), args.t_rec).items():
                rows.append({"flight": i, "gains": name, "IAE_d_engine": engine, "IAE_d_sysid": est.IAE_d,
                             "ratio": est.IAE_d / engine, "sysid": est.to_dict()})
                print(f"flight {i} {name:8s} IAE_d engine {engine:.3f}  sysid {est.IAE_d:.3f}  ratio "
                      f"{est.IAE_d / engine:.2f}  (b0 {est.b0:.0f} vs step {est.b0_step:.0f}, fit rms {est.fit_rms:.3f}, "
                      f"injection seen x{est.magnitude_ratio:.2f})", flush=True)
    default_t_rec = SysidPlan().t_rec
    t_rec = default_t_rec if args.t_rec is None else args.t_rec
    out = OUT if t_rec == default_t_rec else OUT.with_name(f"ardupilot_sysid-trec{t_rec:g}.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"t_rec_s": t_rec, "rows": rows, "wall_s": time.monotonic() - t0}, indent=1))
    print(f"stored {out}")


if __name__ == "__main__":
    main()
