"""mavtune vs PX4's own autotune (``mc_autotune_attitude_control``) on the real PX4 SIH: airborne time and each result.

Every run boots a fresh PX4 SIH (the defaults of airframe 10040) at the same speed factor, by default 1 (what a
user lives through: mavtune's compute in the air costs its wall seconds, at speed 5 five times as many):

1. PX4's autotune as PX4 documents it: take-off to the altitude mavtune uses (2.5 m), Hold,
   MAV_CMD_DO_AUTOTUNE_ENABLE (212, param1 1) repeated every second (its COMMAND_ACK carries the
   progress: 20 roll, 40 pitch, 60 yaw, 80 verification, 95 waiting for disarm), land, disarm; the
   gains it writes after the disarm are read back. Airborne = take-off command to disarm (vehicle s).
2. ``mavtune tune --connect ... --yes`` (a process, as a user runs it: one flight, in Hold while it downloads
   the ULog and computes, landed before the re-test's download; ``--land-between``: it lands after each
   test). Airborne = the sum of its flights, take-off command to disarm, with its phases.
3. The same as 2 with ``--ms-max`` and ``--noise-max`` = the autotune result's Ms and noise gain on the TRUE
   rate plant, per axis (``roll=...,pitch=...``): SIH's physics from the peer's README
   (``assistant.vehicles.px4.ident.SIH``: ``b0``, ``a0``, the motor lag ``SIH_T_TAU``, and one loop period of
   delay: a torque computed from a gyro sample acts from SIH's next step). mavtune holds them on the rate plant it
   identifies (``--no-robust``: on the plant, as the figures are; held over its 95 % box instead, run 7 came out
   1.3-1.5x more robust than the autotune on the physics, Ms 1.84/2.01 against 2.73/2.66); it is not given the
   true plant. Until this
   version the bounds were the autotune's figures on the plants of mavtune's first run, which differ from run
   to run in structure (a delay of 0.04 s, or 0.006 s and the 0.05 s lag): the autotune's pitch noise gain
   read 0.57 on one, 0.445 on the physics, and the "matched" design was 28 % noisier on the physics.
4. The same test (``Px4Plan()``: 10 deg attitude step and back, then the allocator's torque step,
   CT x1.25 on two rotors) flown with the default gains, the autotune's and each mavtune result,
   each in its own fresh-SIH flight (the set pushed and verified on the ground), measured with one
   measure: ``CascadePipeline.measure`` with one torque-step equivalent (taken from the default-gains test).

Ms/PM/GM and the noise gain of each result are ``tuning.cascade.margins`` / ``noise_gain`` of PX4's cascade at its
loop rate on the true rate plant (the losses are judged there: Ms and noise beyond 3 %), and Ms over the box on
the rate plant mavtune identified. Prints a table and the losses; writes bench/results/px4.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from assistant.link import Link, LinkTimeoutError
from assistant.params import ParamClient
from assistant.vehicles.px4.flight import Px4Flight
from assistant.vehicles.px4.parameters import CONTEXT, param_names
from assistant.vehicles.px4.peer import Px4Peer
from testkit.px4 import set_datalink_failsafe

ROOT = Path(__file__).resolve().parents[1]
AXES = ("roll", "pitch")
ALL_MC = sorted({n for a in ("roll", "pitch", "yaw") for n in param_names(a)})
_AUTOTUNE = 212  # MAV_CMD_DO_AUTOTUNE_ENABLE
_ACCEPTED, _IN_PROGRESS, _FAILED = 0, 5, 4
ALTITUDE_M = 2.5  # Px4Vehicle's take-off altitude: the same climb and descent for both


def run_autotune(speed: float, limit_s: float = 200.0) -> dict[str, Any]:
    """PX4's autotune on a fresh SIH; returns its airborne time, progress timeline and the gains it wrote."""
    with Px4Peer(speed) as peer, Link(peer.connect_url, lost_after=10.0) as link:
        link.wait_vehicle(15.0)
        params = ParamClient(link, timeout=1.0, retries=6)
        f = Px4Flight(link, speed_floor=max(0.3, speed / 10.0), params=params)
        f.request_streams(50.0)
        f.wait_ready()
        before = params.get_many(ALL_MC)
        context = params.get_many(list(CONTEXT))  # filters, loop rate: for the margins
        f.arm()
        f.takeoff(ALTITUDE_M)
        t_cmd = f.now()
        timeline: list[tuple[float, int, int]] = []  # (vehicle s after the command, result, progress)
        enc = link.encoder
        with link.subscribe("COMMAND_ACK", lambda m: m.command == _AUTOTUNE) as sub:
            while True:
                link.send(enc.command_long_encode(link.target_system, link.target_component, _AUTOTUNE, 0,
                                                  1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                t_next = f.now() + 1.0
                try:
                    ack = sub.get(f.wall(1.0))
                except LinkTimeoutError:
                    ack = None
                if ack is not None:
                    progress = int(getattr(ack, "progress", 0) or 0)
                    timeline.append((f.now() - t_cmd, int(ack.result), progress))
                    if ack.result == _FAILED:
                        raise RuntimeError(f"PX4 autotune failed: {timeline[-5:]}")
                    if ack.result == _ACCEPTED or (ack.result == _IN_PROGRESS and progress >= 95):
                        break
                if f.now() - t_cmd > limit_s:
                    raise RuntimeError(f"PX4 autotune not done after {limit_s:g} s: {timeline[-5:]}")
                f.telemetry.wait_until(t_next, f.wall(1.0))
        t_done = f.now()
        f.land()  # PX4 writes the gains right after this disarm
        t_end = f.now() + 10.0
        gains = params.get_many(ALL_MC)
        while all(gains[n] == before[n] for n in ("MC_ROLL_P", "MC_PITCH_P")) and f.now() < t_end:
            f.sleep(0.5)
            gains = params.get_many(ALL_MC)
        return {"airborne_s": f.flight_s, "tune_s": t_done - t_cmd, "gains": gains, "applied": gains != before,
                "timeline": timeline, "context": context}


def run_mavtune(speed: float, log_dir: Path, extra: list[str]) -> dict[str, Any]:
    """``mavtune tune`` (with ``extra``) on a fresh SIH; the kept axes' values and the JSON summary."""
    with Px4Peer(speed) as peer:
        set_datalink_failsafe(peer)  # the peer boots with NAV_DLL_ACT 0, which mavtune refuses to fly
        w0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "cli", "tune", "--connect", peer.connect_url, "--yes", "--json",
                               "--log-dir", str(log_dir), *extra], check=False, capture_output=True,
                              text=True, timeout=1800, cwd=str(ROOT))
        wall = time.monotonic() - w0
    try:
        out = json.loads(proc.stdout)
    except ValueError:
        raise RuntimeError(f"mavtune tune {' '.join(extra)} failed ({proc.returncode}): {proc.stderr[-1500:]}") from None
    if out["state"] != "done":  # an aborted session restored the defaults: that is its result
        print(f"mavtune {' '.join(extra)}: {out['state']}: {out.get('abort_reason')}", flush=True)
    gains: dict[str, float] = {}
    for axis in AXES:
        o = out["axes"][axis]
        if (o.get("decision") or {}).get("decision") == "kept":
            gains.update(o["design"]["px4"]["params"])
    return {"out": out, "gains": gains, "wall_s": wall}


def margins_on(models: dict[str, dict[str, float]], axis: str, values: dict[str, float],
               boxes: dict[str, Any] | None = None) -> dict[str, float]:
    """Ms, PM, GM and the noise gain of PX4's cascade with ``values`` on the identified rate plant of ``axis``
    (with its motor lag when identified; discrete, loop rate). ``noise``: ``tuning.cascade.noise_gain``,
    torque set-point per rad/s of gyro noise at its worst frequency. ``Ms_box``: the largest Ms over the plant and
    the corners of ``boxes[axis]`` (the identified box mavtune's refinement held its Ms on; the plant's Ms without one).
    """
    from assistant.vehicles.cascade_session import box_plants
    from assistant.vehicles.px4.firmware import PX4_FIRMWARE
    from tuning import cascade

    g = PX4_FIRMWARE.to_gains(axis, values)
    form = PX4_FIRMWARE.form(axis, values)
    m = cascade.margins(models[axis], g, form, discrete=True)
    box = (boxes or {}).get(axis)
    corners = box_plants(models[axis], box) if box is not None else ()
    ms_box = max([float(m.Ms), *(float(cascade.margins(q, g, form, discrete=True).Ms) for q in corners)])
    return {"Ms": float(m.Ms), "Ms_box": ms_box, "PM_deg": float(m.PM_deg), "GM": float(m.GM),
            "noise": cascade.noise_gain(models[axis], g, form)}


def true_plants(context: dict[str, float]) -> dict[str, dict[str, float]]:
    """SIH's rate plant per axis from its physics (``SIH``): ``b0``, ``a0``, the motor lag, one loop period of delay."""
    from assistant.vehicles.px4.ident import SIH

    loop_hz = float(context.get("IMU_INTEG_RATE", 250.0))
    return {a: {"b0": SIH.b0(a), "a0": SIH.a0(a), "L": 1.0 / loop_hz, "lag": SIH.t_tau} for a in AXES}


def rate_plants(out: dict[str, Any]) -> dict[str, dict[str, float]]:
    """The rate plant mavtune's cascade numerics used per axis (with the lag), else the FOPTD of its model."""
    models = {}
    for a in AXES:
        o = out["axes"][a]
        plant = ((o.get("design") or {}).get("px4") or {}).get("rate_plant")
        models[a] = ({k: float(plant[k]) for k in ("b0", "a0", "L", "lag") if k in plant} if plant else
                     {k: float(o["model"][k]) for k in ("b0", "a0", "L")})
    return models


def rate_boxes(out: dict[str, Any]) -> dict[str, Any]:
    """The identified box per axis that mavtune's refinement held its margins on (``rate_box``), where it had one."""
    boxes = {}
    for a in AXES:
        o = out["axes"][a]
        box = (((o.get("design") or {}).get("px4") or {}).get("rate_box")
               or ((o.get("model") or {}).get("extra") or {}).get("rate_box"))  # the identification's, when no design
        if box is not None:
            boxes[a] = (tuple(box[0]), tuple(box[1]))
    return boxes


def run_compare(speed: float, sets: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Each gain set in its own fresh-SIH flight through the same roll and pitch test; one measure for all.

    One ``CascadePipeline`` scores every record, so the torque-step equivalent is the one taken from the
    first set's (the defaults') test. A fresh SIH per set: a second arming in one PX4 process sometimes
    logged its first test too late to be read (seen twice at a load average of ~20).
    """
    from assistant.vehicles.cascade_session import CascadePipeline
    from assistant.vehicles.px4.firmware import PX4_FIRMWARE
    from assistant.vehicles.px4.flight import Px4Plan
    from assistant.vehicles.px4.profile import Px4Profile
    from assistant.vehicles.px4.vehicle import Px4Vehicle

    pipeline: CascadePipeline | None = None
    scores: dict[str, dict[str, Any]] = {}
    airborne: dict[str, float] = {}
    context: dict[str, float] = {}
    defaults: dict[str, float] = {}
    for name, values in sets.items():
        with Px4Peer(speed) as peer, tempfile.TemporaryDirectory() as tmp:
            set_datalink_failsafe(peer)
            link = Link(peer.connect_url, lost_after=10.0)
            vehicle = Px4Vehicle(link, Path(tmp) / "backup.json", profile=Px4Profile(), plan=Px4Plan(),
                                 land_between=True)
            if pipeline is None:
                pipeline = CascadePipeline(vehicle, PX4_FIRMWARE)
            vehicle.connect()
            try:
                assert vehicle.flight is not None
                original = vehicle.backup(("roll", "pitch", "yaw"))
                defaults = {k: v for vals in original.values() for k, v in vals.items()}
                context = dict(vehicle.context)  # the filters and loop rate the margins need
                for key, value in values.items():  # on the ground, each verified by its echo
                    vehicle.flight.params.set(key, value)
                records = vehicle.test(AXES)
                scores[name] = {a: pipeline.measure(a, r).to_dict() for a, r in records.items()}
                airborne[name] = vehicle.flight_s
            finally:
                vehicle.close()
        print(f"  flown: {name}", flush=True)
    assert pipeline is not None
    return {"scores": scores, "disturbance_eq": dict(pipeline.disturbance_eq), "airborne_s": airborne,
            "context": context, "defaults": defaults}


def _save(result: dict[str, Any]) -> Path:
    path = ROOT / "bench" / "results" / "px4.json"
    path.write_text(json.dumps(result, indent=1, default=float) + "\n")
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=1.0, help="SIH speed factor of every run (default 1)")
    ap.add_argument("--land-between", action="store_true",
                    help="mavtune lands after each test (default: it waits in Hold while it computes)")
    ap.add_argument("--reuse", action="store_true",
                    help="take the autotune and mavtune runs from an incomplete bench/results/px4.json, or only the "
                         "autotune run from a complete one (mavtune flown again), then fly the comparison")
    args = ap.parse_args()
    wall0 = time.monotonic()
    saved = json.loads((ROOT / "bench" / "results" / "px4.json").read_text()) if args.reuse else None
    if saved is not None and saved.get("complete") is not False:
        # a complete result: reuse its autotune run only (the gains it wrote, its airborne time), fly mavtune again
        saved = {"autotune": saved["autotune"], "reused_autotune_only": True}
    at = saved["autotune"] if saved is not None else run_autotune(args.speed)
    print(f"PX4 autotune: {at['tune_s']:.1f} s from the command to 'waiting for disarm', airborne {at['airborne_s']:.1f} s,"
          f" gains written: {at['applied']}", flush=True)
    flags = ["--land-between"] if args.land_between else []
    with tempfile.TemporaryDirectory() as tmp:
        mt = saved["mavtune"] if saved is not None and "mavtune" in saved else run_mavtune(args.speed, Path(tmp), flags)
        out = mt["out"]
        models = rate_plants(out)
        defaults = {**out["axes"]["roll"]["original"], **out["axes"]["pitch"]["original"], **at.get("context", {})}
        at_values = {**defaults, **at["gains"]}
        truth = true_plants({**defaults, **at.get("context", {})})
        # the autotune's robustness on the true plant, each axis its own (its pitch and roll differ); mavtune holds
        # the figures on what it identifies
        at_margins = {a: margins_on(truth, a, at_values) for a in AXES}
        ms_at = {a: m["Ms"] for a, m in at_margins.items()}
        noise_at = {a: m["noise"] for a, m in at_margins.items()}
        ms_text = ", ".join(f"{a} {ms_at[a]:.3f}" for a in AXES)
        noise_text = ", ".join(f"{a} {noise_at[a]:.3f}" for a in AXES)
        print(f"mavtune: {out['state']}, airborne {out['flight_s']:.1f} s {out.get('airborne_phases')}, tests "
              f"{out['vehicle_test_s']:.1f} s; the autotune's Ms on the true plant {ms_text}, noise gain "
              f"{noise_text}", flush=True)
        matched = ["--ms-max", ",".join(f"{a}={ms_at[a]:.4f}" for a in AXES),
                   "--noise-max", ",".join(f"{a}={noise_at[a]:.4f}" for a in AXES), "--no-robust"]
        mt_ms = (saved["mavtune_ms"] if saved is not None and "mavtune_ms" in saved else
                 run_mavtune(args.speed, Path(tmp), flags + matched))
    out_ms = mt_ms["out"]
    print(f"mavtune {' '.join(matched)}: {out_ms['state']}, airborne {out_ms['flight_s']:.1f} s "
          f"{out_ms.get('airborne_phases')}", flush=True)
    at_set = {k: v for k, v in at["gains"].items() if any(k in param_names(a) for a in AXES)}
    _save({"complete": False, "autotune": at, "mavtune": mt, "mavtune_ms": mt_ms})
    matched_name = "mavtune at autotune's Ms, noise"
    sets = {"default": {}, "autotune": at_set, "mavtune": mt["gains"], matched_name: mt_ms["gains"]}
    cmp_ = run_compare(args.speed, sets)
    airborne = {"default": None, "autotune": at["airborne_s"], "mavtune": out["flight_s"],
                matched_name: out_ms["flight_s"]}
    rows = []
    for axis in AXES:
        for name, values in sets.items():
            s = cmp_["scores"][name][axis]
            m = margins_on(truth, axis, {**defaults, **values})  # on the true plant: the losses are judged there
            ident = margins_on(models, axis, {**defaults, **values}, rate_boxes(out))  # as mavtune's model sees it
            rows.append({"axis": axis, "gains": name, "IAE": s["IAE"], "overshoot_pct": s["overshoot_pct"],
                         "IAE_d": s["IAE_d"], **{k: v for k, v in m.items() if k != "Ms_box"},
                         "Ms_box": ident["Ms_box"], "noise_model": ident["noise"], "airborne_s": airborne[name]})
    print(f"\n{'axis':6} {'gains':26} {'IAE step':>9} {'overshoot %':>11} {'IAE_d':>7} {'Ms':>6} {'Ms box':>6} {'PM deg':>7} "
          f"{'GM':>6} {'noise':>6} {'airborne s':>10}   (Ms, PM, GM, noise: the true plant; Ms box: the identified)")
    def cell(v: Any, spec: str) -> str:
        """``v`` formatted by ``spec``; '-' (right-aligned) where there is no figure (e.g. no phase crossing: GM None)."""
        width = "".join(c for c in spec.split(".")[0] if c.isdigit())
        return f"{v:{spec}}" if v is not None else f"{'-':>{width or 1}}"

    for r in rows:
        print(f"{r['axis']:6} {r['gains']:26} {cell(r['IAE'], '9.4g')} {cell(r['overshoot_pct'], '11.2f')} "
              f"{cell(r['IAE_d'], '7.4g')} {cell(r['Ms'], '6.3f')} {cell(r['Ms_box'], '6.3f')} {cell(r['PM_deg'], '7.1f')} "
              f"{cell(r['GM'], '6.2f')} {cell(r['noise'], '6.3f')} {cell(r['airborne_s'], '10.1f')}")
    losses = []
    for axis in AXES:
        ref = next(r for r in rows if r["axis"] == axis and r["gains"] == "autotune")
        for r in rows:
            if r["axis"] != axis or not r["gains"].startswith("mavtune"):
                continue
            for key, label in (("IAE", "step IAE"), ("IAE_d", "disturbance IAE_d"), ("overshoot_pct", "overshoot %"),
                               ("noise", "noise gain"), ("Ms", "Ms")):
                if r[key] is None or ref[key] is None:
                    continue  # no figure to compare (printed '-')
                if r[key] > ref[key] * (1.03 if key in ("noise", "Ms") else 1.0):  # the bounds' 3 %
                    losses.append(f"{axis} {r['gains']}: {label} {r[key]:.4g} vs the autotune's {ref[key]:.4g} "
                                  f"(+{100 * (r[key] / ref[key] - 1):.0f} %)")
    for name in ("mavtune", matched_name):
        if airborne[name] > at["airborne_s"]:
            losses.append(f"{name}: airborne {airborne[name]:.1f} s vs the autotune's {at['airborne_s']:.1f} s")
    print("\nlosses against PX4's autotune:" + ("".join(f"\n  {x}" for x in losses) if losses else " none"))
    decisions = {n: {a: (o.get("decision") or {}).get("decision", r["state"]) + ": "
                     + str((o.get("decision") or {}).get("reason", r.get("abort_reason"))) for a, o in r["axes"].items()
                     if a in AXES} for n, r in (("mavtune", out), ("mavtune_ms", out_ms))}
    result = {"speed": args.speed, "altitude_m": ALTITUDE_M, "land_between": args.land_between,
              "autotune": {k: at[k] for k in ("airborne_s", "tune_s", "gains", "applied", "timeline", "context") if k in at},
              "mavtune": {"airborne_s": out["flight_s"], "airborne_phases": out.get("airborne_phases"),
                          "tests_s": out["vehicle_test_s"], "gains": mt["gains"],
                          "wall_s": mt.get("wall_s"), "decisions": decisions["mavtune"]},
              "mavtune_ms": {"ms_max": ms_at, "noise_max": noise_at, "airborne_s": out_ms["flight_s"],
                             "airborne_phases": out_ms.get("airborne_phases"), "tests_s": out_ms["vehicle_test_s"],
                             "gains": mt_ms["gains"], "wall_s": mt_ms.get("wall_s"), "decisions": decisions["mavtune_ms"]},
              "models": models, "matched_models": rate_plants(out_ms), "true_plants": truth, "compare": rows, "disturbance_eq": cmp_["disturbance_eq"],
              "compare_airborne_s": cmp_["airborne_s"], "reused_runs": saved is not None,
              "reused_autotune_only": bool(saved is not None and saved.get("reused_autotune_only")), "losses": losses, "wall_s": time.monotonic() - wall0}
    for k, v in decisions.items():
        print(f"{k}: " + "; ".join(f"{a} {d}" for a, d in v.items()))
    print(f"wrote {_save(result)} ({result['wall_s']:.0f} s wall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
