"""mavtune vs ArduCopter's own AUTOTUNE on the real ArduCopter SITL: flight time, and each result's response.

Three SITL runs from the same default parameters (the firmware's ``start`` wipes the EEPROM):

1. AUTOTUNE: GUIDED take-off, LOITER with the sticks centred by RC override, AUTOTUNE
   (``AUTOTUNE_AXES`` 7: roll, pitch, yaw; ``--quick``: roll only) until it reports success,
   landed and disarmed in AUTOTUNE (which keeps the new gains); its gains are read back.
   Flight time = vehicle time in AUTOTUNE mode.
2. ``mavtune tune --connect tcp:... --yes`` (a process, as a user runs it). Flight time =
   vehicle time in step tests; also airborne time from take-off to landed.
3. The same test (10 deg attitude step and back, then a 10 % thrust loss on one motor for
   1.5 s, per axis) flown with the default gains, AUTOTUNE's and mavtune's, one flight,
   scored by the same indices (IAE of the step, IAE_d per unit of rate-controller output;
   the torque step's size in output units is taken once, from the default-gains test).

``--mavtune-only`` skips AUTOTUNE (runs 2 and 3 only, default against mavtune), for the airborne
time at speed-up 1, where AUTOTUNE alone flies for minutes; ``--axes`` picks mavtune's axes.
Either way the JSON keeps mavtune's armed time split over the phases (``airborne``, see
docs/ardupilot.md) and the tests' time per phase.

Prints a table and writes bench/results/ardupilot.json (``ardupilot-quick.json`` with ``--quick``,
``ardupilot-mavtune-<axes>-x<speed-up>.json`` with ``--mavtune-only``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from assistant.vehicles.arducopter.flight import COPTER_MODES, CopterFlight
from assistant.ardupilot_model import param_names
from assistant.vehicles.arducopter.sitl import ArduCopterSitl
from testkit.arducopter import set_gcs_failsafe
from assistant.link import Link

ROOT = Path(__file__).resolve().parents[1]

AXES = ("roll", "pitch", "yaw")


def _rc_centre(link: Link, throttle: int = 1500) -> None:
    enc = link.encoder
    link.send(enc.rc_channels_override_encode(link.target_system, link.target_component,
                                              1500, 1500, throttle, 1500, 0, 0, 0, 0))


def run_autotune(speedup: float, axes_mask: int, limit_s: float = 900.0) -> dict:
    """AUTOTUNE on a fresh SITL; returns its flight time (s in AUTOTUNE) and the gains it kept."""
    with ArduCopterSitl(speedup) as sitl:
        link = Link(sitl.connect_url, lost_after=5.0).open()
        try:
            link.wait_vehicle(15.0)
            f = CopterFlight(link, speed_floor=0.5)
            f.request_streams(10.0)
            f.params.set("AUTOTUNE_AXES", axes_mask)
            f.arm()
            f.takeoff(10.0)
            f.set_mode("LOITER")
            for _ in range(20):
                _rc_centre(link)
                f.telemetry.wait_until(f.now() + 0.1, f.wall(0.1))
            f.set_mode("AUTOTUNE")
            t_in = f.now()
            done = None
            seen = 0
            while done is None:
                _rc_centre(link)
                t = f.telemetry.wait_until(f.now() + 0.2, f.wall(0.2))
                for _, text in f.telemetry.texts[seen:]:
                    if "AutoTune: Success" in text or "AutoTune: Failed" in text:
                        done = text
                seen = len(f.telemetry.texts)
                if f.telemetry.mode != COPTER_MODES["AUTOTUNE"]:
                    raise RuntimeError(f"left AUTOTUNE at t={t:.1f} s: {f.telemetry.texts[-3:]}")
                if t - t_in > limit_s:
                    raise RuntimeError(f"AUTOTUNE not done after {limit_s:g} s")
            t_done = f.now()
            # land in AUTOTUNE (throttle low), disarm there: the firmware keeps the tuned gains
            t_end = t_done + 120.0
            while f.telemetry.armed and f.now() < t_end:
                _rc_centre(link, throttle=1000)
                f.telemetry.wait_until(f.now() + 0.2, f.wall(0.2))
                if f.telemetry.alt < 0.3:
                    try:
                        link.command_long(400, [0.0], timeout=0.5, retries=2)
                    except (RuntimeError, TimeoutError, ConnectionError):
                        pass  # not yet landed: keep descending
            gains = f.params.get_many(sorted({n for a in AXES for n in param_names(a)}))
            return {"flight_s": t_done - t_in, "result": done, "gains": gains, "disarmed": not f.telemetry.armed}
        finally:
            link.close()


def run_mavtune(speedup: float, log_dir: Path, axes: tuple[str, ...] = AXES, extra: tuple[str, ...] = ()) -> dict:
    with ArduCopterSitl(speedup) as sitl:
        set_gcs_failsafe(sitl.connect_url, speedup)  # the peer boots with FS_GCS_ENABLE 0: mavtune would refuse to fly
        proc = subprocess.run([sys.executable, "-m", "cli", "tune", "--connect", sitl.connect_url, "--yes",
                               "--json", "--axes", ",".join(axes), "--log-dir", str(log_dir), *extra], check=False,
                              capture_output=True, text=True, timeout=900, cwd=str(ROOT))
        if not proc.stdout.strip():
            raise RuntimeError(f"mavtune tune printed no JSON: {proc.stderr.strip()[-500:]}")
        out = json.loads(proc.stdout)
        sys.stderr.write(proc.stderr)  # its progress lines, with their wall-clock stamps
    gains = {}
    for o in out["axes"].values():
        if (o.get("decision") or {}).get("decision") == "kept":
            gains.update(o["design"]["arducopter"]["params"])
    return {"out": out, "gains": gains}


def run_compare(speedup: float, sets: dict[str, dict[str, float]], axes: tuple[str, ...]) -> dict:
    """Fly the same test with each gain set in one flight; score with one pipeline (one torque-step size)."""
    from assistant.vehicles.arducopter.pipeline import ArduCopterPipeline
    from assistant.vehicles.arducopter.profile import ArduCopterProfile
    from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle

    with ArduCopterSitl(speedup) as sitl:
        set_gcs_failsafe(sitl.connect_url, speedup)
        link = Link(sitl.connect_url, lost_after=5.0)
        with tempfile.TemporaryDirectory() as tmp:
            vehicle = ArduCopterVehicle(link, Path(tmp) / "backup.json", profile=ArduCopterProfile())
            pipeline = ArduCopterPipeline(vehicle)
            vehicle.connect()
            try:
                vehicle.backup(AXES)
                defaults = dict(vehicle.original)
                scores: dict[str, dict] = {}
                for name in ("default", *[k for k in sets if k != "default"]):
                    values = {**{k: v for k, v in defaults.items() if k.startswith("ATC_")}, **sets.get(name, {})}
                    for key, value in values.items():  # each verified by its echo
                        vehicle.flight.params.set(key, value)
                    records = vehicle.test(axes)
                    scores[name] = {a: pipeline.measure(a, r).to_dict() for a, r in records.items()}
            finally:
                vehicle.close()
    return {"scores": scores, "disturbance_eq": pipeline.disturbance_eq}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="AUTOTUNE roll only (about 105 s of flight)")
    ap.add_argument("--speedup", type=float, default=10.0)
    ap.add_argument("--mavtune-only", action="store_true", help="no AUTOTUNE run: mavtune and the flown comparison only")
    ap.add_argument("--land-between", action="store_true", help="mavtune lands while it computes (its --land-between)")
    ap.add_argument("--axes", default=None, help="mavtune's axes, comma-separated (default roll,pitch,yaw; --quick: roll)")
    args = ap.parse_args()
    wall0 = time.monotonic()
    mask = 1 if args.quick else 7
    axes = tuple(args.axes.split(",")) if args.axes else (("roll",) if args.quick else AXES)
    if not set(axes) <= set(AXES):
        ap.error(f"--axes: give some of {', '.join(AXES)}")
    load0 = os.getloadavg()
    at = None if args.mavtune_only else run_autotune(args.speedup, mask)
    if at is not None:
        print(f"AUTOTUNE: {at['result']} after {at['flight_s']:.1f} s in AUTOTUNE", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        mt = run_mavtune(args.speedup, Path(tmp), axes, ("--land-between",) if args.land_between else ())
    out = mt["out"]
    air = out.get("airborne") or {}
    print(f"mavtune: {out['state']}, {out['vehicle_test_s']:.1f} s of tests, {out['flight_s']:.1f} s airborne, "
          f"armed {air.get('armed_s', math.nan):.1f} s (x{args.speedup:g}); in-air compute "
          f"{air.get('compute_wall_s', math.nan):.2f} s wall = {air.get('compute_armed_s', math.nan):.1f} s armed", flush=True)
    print(f"\n{'phase':22} {'armed s':>8} {'wall s':>7} {'CPU s':>6}")
    for name, p in (air.get("phases") or {}).items():
        print(f"{name:22} {p['armed_s']:8.2f} {p['wall_s']:7.2f} {p.get('cpu_s', math.nan):6.2f}")
    sets = {"mavtune": mt["gains"]} if at is None else {"AUTOTUNE": at["gains"], "mavtune": mt["gains"]}
    cmp_ = run_compare(args.speedup, sets, axes)
    rows = []
    for axis in axes:
        for name in ("default", *sets):
            s = cmp_["scores"][name][axis]
            rows.append({"axis": axis, "gains": name, "IAE": s["IAE"], "overshoot_pct": s["overshoot_pct"],
                         "IAE_d": s["IAE_d"]})
    print(f"\n{'axis':6} {'gains':9} {'IAE step':>9} {'overshoot %':>11} {'IAE_d':>8}")
    for r in rows:
        d = "-" if r["IAE_d"] is None else f"{r['IAE_d']:.4g}"
        print(f"{r['axis']:6} {r['gains']:9} {r['IAE']:9.4g} {r['overshoot_pct']:11.2f} {d:>8}")
    ratio = None if at is None else out["vehicle_test_s"] / at["flight_s"]
    if at is not None:
        print(f"\nflight time: AUTOTUNE {at['flight_s']:.1f} s (axes mask {mask}); mavtune tests {out['vehicle_test_s']:.1f} s "
              f"({ratio:.2f} of AUTOTUNE's), airborne {out['flight_s']:.1f} s with take-off, compute at x{args.speedup:g} "
              f"and landing")
    load1 = os.getloadavg()
    print(f"load average (1 min) {load0[0]:.1f} at the start, {load1[0]:.1f} at the end (2 cores)")
    result = {"speedup": args.speedup, "quick": args.quick, "mavtune_only": args.mavtune_only, "axes": list(axes),
              "land_between": args.land_between,
              "autotune": None if at is None else {k: at[k] for k in ("flight_s", "result", "gains")},
              "mavtune": {"tests_s": out["vehicle_test_s"], "flight_s": out["flight_s"], "gains": mt["gains"],
                          "airborne": air, "tests_by_phase": out.get("tests_by_phase"),
                          "retested": out.get("retested", []),
                          "land_between": out.get("land_between"),
                          "decisions": {a: o["decision"] for a, o in out["axes"].items()}},
              "compare": rows, "disturbance_eq": cmp_["disturbance_eq"], "test_time_ratio": ratio,
              "load_avg_1min": [load0[0], load1[0]], "wall_s": time.monotonic() - wall0}
    name = ("ardupilot-quick.json" if args.quick else "ardupilot.json") if not args.mavtune_only else \
        f"ardupilot-mavtune-{'-'.join(axes)}-x{args.speedup:g}{'-land-between' if args.land_between else ''}.json"
    path = ROOT / "bench" / "results" / name
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {path} ({result['wall_s']:.0f} s wall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
