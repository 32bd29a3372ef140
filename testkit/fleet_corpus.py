"""Generate a fleet of flight logs with planted faults, for ``mavtune fleet`` (tests and ``bench/fleet.py``).

``python -m testkit.fleet_corpus OUT [--seed N] [--hover-vehicles 20 --hover-logs 9] [--arducopter-flights 3]``
writes into ``OUT`` logs named ``<vehicle>_<YYYYMMDD-HHMMSS>.<ext>`` and ``manifest.json`` (the planted truth).

- **Hover SITL** (``.mcap``): the bundled simulator's :class:`sitl.vehicle.Vehicle` driven in process through
  the calls its MAVLink server makes (as ``sitl.example`` does), logged by its own :class:`sitl.mcaplog.McapLog`:
  the file is what ``python -m sitl`` writes for the same commands. Per vehicle the physics differ
  (``kf`` ±3 %: b0 spread; ``motor_tau`` ±10 %: L spread); each log is a flight with the operator's gains
  set at the start (``/params``), a 5 deg roll and a -5 deg pitch step and a -2 V disturbance step on each.
  One log per vehicle is an ordinary hover with no step (nothing to identify). Planted: one vehicle's b0
  drifts down 2.5 % per flight after its third (a weakening motor/prop), one vehicle's delay grows by
  20 ms (two control steps, a new filter) from its fourth flight.
- **ArduCopter SITL** (``.BIN``): the real firmware (the peer in ``$MAVTUNE_ARDUCOPTER``), flown with
  :class:`assistant.vehicles.arducopter.flight.CopterFlight`: GUIDED take-off, 10 deg roll and pitch steps, land;
  ``LOG_BITMASK`` 137181 (ATTITUDE_FAST). Planted: one vehicle with motor 1 (roll) at 75 % thrust for the
  whole flight (``SIM_ENGINE_FAIL``/``SIM_ENGINE_MUL``). Real flights are slow (a minute of vehicle time each),
  so they are flown once into ``--arducopter-cache`` and reused by every seed.
- **PX4** (``.ulg``): the real logs of ``--px4-data`` (a PX4 SIH step flight and a real flight without steps)
  and variants of them: the same file rewritten by pyulog with the gyro topics given extra white noise
  (0.002 rad/s per sample, seeded), so that each variant is a different file with the same dynamics.
- **Corrupt** files: truncated MCAP and DataFlash, random bytes named ``.ulg``, an empty ``.BIN``, text named ``.tlog``.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import shutil
import sys
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

__all__ = ["HoverVehicle", "make_hover_fleet", "record_hover", "fly_arducopter", "make_px4_variants", "make_corrupt", "make_corpus"]

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
_START = datetime(2026, 3, 1, 9, 0, 0, tzinfo=timezone.utc)


def _stamp(day: int, vehicle: int) -> str:
    return (_START + timedelta(days=3 * day, minutes=7 * vehicle)).strftime("%Y%m%d-%H%M%S")


@dataclass
class HoverVehicle:
    """One simulated hover rig: its physics, gains and planted fault (``"b0 drift"``, ``"L drift"`` or ``None``)."""

    name: str
    kf: float
    motor_tau: float
    gains: dict[str, dict[str, float]]
    fault: str | None = None
    flights: list[dict[str, Any]] = field(default_factory=list)


_DEFAULT = {"KP": 30.0, "TI": 4.0, "TD": 0.8, "BETA": 1.0, "GAMMA": 0.0, "N": 0.05, "ALPHA": 0.0, "TAU": 0.0}


def make_hover_fleet(n: int, rng: random.Random) -> list[HoverVehicle]:
    """``n`` vehicles with b0/L spread; vehicle 2 gets the b0 drift and vehicle 5 the L drift (when they exist)."""
    fleet = []
    for i in range(n):
        kp = rng.choice([30.0, 34.0, 38.0])  # operators run a few gain sets
        gains = {ax: {**_DEFAULT, "KP": kp * (2.0 if ax == "YAW" else 1.0)} for ax in ("RLL", "PIT", "YAW")}
        v = HoverVehicle(name=f"hover{i:02d}", kf=0.1 * (1.0 + 0.03 * rng.gauss(0, 1)),
                         motor_tau=0.055 * (1.0 + 0.10 * rng.gauss(0, 1)), gains=gains)
        fleet.append(v)
    if n > 2:
        fleet[2].fault = "b0 drift"
    if n > 5:
        fleet[5].fault = "L drift"
    return fleet


def record_hover(path: Path, vehicle: HoverVehicle, flight: int, seed: int, *, steps: bool = True) -> dict[str, Any]:
    """One hover flight of ``vehicle`` into ``path``; returns its true constants."""
    from sitl.mcaplog import McapLog
    from sitl.physics import HoverConstants
    from sitl.vehicle import Vehicle

    kf, transport = vehicle.kf, 5
    if vehicle.fault == "b0 drift" and flight >= 3:
        kf *= (1.0 - 0.025) ** (flight - 2)
    if vehicle.fault == "L drift" and flight >= 4:
        transport += 2
    c = replace(HoverConstants(), kf=kf, motor_tau=vehicle.motor_tau, transport_steps=transport)
    v = Vehicle(seed=seed, constants=c)
    duration = 11.0
    n = int(round(duration / v.dt))
    with McapLog(path) as log:
        log.event(0.0, "fleet_corpus", f"vehicle {vehicle.name} flight {flight} seed {seed}")
        for ax, g in vehicle.gains.items():  # the operator's gains, set as a GCS would (PARAM_SET -> /params)
            for suffix, value in g.items():
                name = f"HOV_{ax}_{suffix}"
                previous = v.params.get(name)
                ok, _stored = v.set_param(name, value)
                log.param(v.time, name, value, previous, ok)
        v.arm(True)
        log.event(v.time, "fleet_corpus", "armed")
        schedule: dict[int, Any] = {}
        if steps:
            schedule = {100: lambda: v.set_setpoint(math.radians(5), 0.0, 0.0),
                        150: lambda: v.set_setpoint(math.radians(5), math.radians(-5), 0.0),
                        600: lambda: (v.set_disturbance(0, -2.0), log.disturbance(v.time, 1, -2.0)),
                        650: lambda: (v.set_disturbance(1, -2.0), log.disturbance(v.time, 2, -2.0))}
        for k in range(n):
            if k in schedule:
                schedule[k]()
            s = v.physics.state
            truth = (s.roll, s.pitch, s.yaw)
            sample = v.step()
            log.step(sample, v.setpoint, truth=truth)
    return {"b0_roll": c.b0_roll, "b0_pitch": c.b0_pitch, "motor_tau": c.motor_tau, "transport_steps": transport, "steps": steps}


def fly_arducopter(path: Path, *, weak_motor: float | None = None, speedup: float = 10.0) -> dict[str, Any]:
    """One real ArduCopter SITL flight (roll and pitch steps) into ``path`` (its DataFlash log)."""
    from assistant.vehicles.arducopter.flight import DISTURB_MOTORS, CopterFlight, StepPlan
    from assistant.vehicles.arducopter.sitl import ArduCopterSitl
    from assistant.link import Link

    with ArduCopterSitl(speedup) as sitl:
        link = Link(sitl.connect_url, lost_after=5.0).open()
        try:
            link.wait_vehicle(15.0)
            f = CopterFlight(link, speed_floor=0.5)
            f.request_streams(10.0)
            f.params.set("LOG_BITMASK", 137181)  # ATTITUDE_FAST: ANG, RATE, PIDx at 400 Hz
            f.params.set("SIM_ESC_TELEM", 0)
            if weak_motor is not None:
                f.params.set("SIM_ENGINE_MUL", weak_motor)
                f.params.set("SIM_ENGINE_FAIL", sum(1 << (m - 1) for m in DISTURB_MOTORS["roll"]))
            f.arm()
            f.takeoff(10.0)
            f.run_tests(("roll", "pitch"), StepPlan(disturbance=0.0, hold=2.0, back=1.5))
            f.land()
        finally:
            link.close()
        logs = sorted(sitl.log_dir.glob("*.BIN"), key=lambda p: p.stat().st_size)
        if not logs:
            raise RuntimeError(f"no DataFlash log in {sitl.log_dir}")
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(logs[-1], path)
    return {"weak_motor": weak_motor}


def make_px4_variants(sources: dict[str, Path], out: Path, n: int, rng: random.Random) -> list[dict[str, Any]]:
    """``n`` variants per source ULog: gyro topics with added white noise (0.002 rad/s), rewritten by pyulog."""
    import numpy as np
    from pyulog import ULog

    made = []
    gyro_fields = {"vehicle_angular_velocity": ["xyz[0]", "xyz[1]", "xyz[2]"],
                   "control_state": ["roll_rate", "pitch_rate", "yaw_rate"],
                   "vehicle_attitude": ["rollspeed", "pitchspeed", "yawspeed"]}
    for vi, (name, src) in enumerate(sources.items()):
        shutil.copyfile(src, out / f"{name}_{_stamp(0, 40 + vi)}.ulg")  # the real log itself
        made.append({"vehicle": name, "file": f"{name}_{_stamp(0, 40 + vi)}.ulg", "variant": "original"})
        for j in range(1, n):
            ulog = ULog(str(src))
            nrng = np.random.default_rng(rng.getrandbits(32))
            for d in ulog.data_list:
                for fld in gyro_fields.get(d.name, []):
                    if fld in d.data:
                        d.data[fld] = (d.data[fld] + nrng.normal(0.0, 0.002, d.data[fld].shape)).astype(d.data[fld].dtype)
            fname = f"{name}_{_stamp(j, 40 + vi)}.ulg"
            ulog.write_ulog(str(out / fname))
            made.append({"vehicle": name, "file": fname, "variant": "gyro noise 0.002 rad/s"})
    return made


def make_corrupt(out: Path, rng: random.Random, mcap: Path | None, dataflash: Path | None) -> list[str]:
    """A few damaged files among the logs; returns their names."""
    names = []
    if mcap is not None:
        raw = mcap.read_bytes()
        (out / "broken01_20260420-100000.mcap").write_bytes(raw[: len(raw) // 3])
        names.append("broken01_20260420-100000.mcap")
        (out / "broken02_20260420-110000.mcap").write_bytes(raw[:200])
        names.append("broken02_20260420-110000.mcap")
    if dataflash is not None:
        with open(dataflash, "rb") as fh:
            (out / "broken03_20260421-100000.BIN").write_bytes(fh.read(3000))
        names.append("broken03_20260421-100000.BIN")
    (out / "broken04_20260422-100000.ulg").write_bytes(bytes(rng.getrandbits(8) for _ in range(50000)))
    (out / "broken05_20260423-100000.BIN").write_bytes(b"")
    (out / "broken06_20260424-100000.tlog").write_text("this is not a telemetry log\n")
    names += ["broken04_20260422-100000.ulg", "broken05_20260423-100000.BIN", "broken06_20260424-100000.tlog"]
    return names


def make_corpus(out: str | Path, *, seed: int = 0, hover_vehicles: int = 20, hover_logs: int = 9,
                arducopter_vehicles: int = 4, arducopter_flights: int = 3, arducopter_cache: str | Path | None = None,
                px4_variants: int = 4, px4_data: str | Path | None = None, corrupt: bool = True,
                progress: Any = None) -> dict[str, Any]:
    """Write the corpus into ``out``; returns (and writes ``manifest.json``) the planted truth.

    ``arducopter_vehicles = 0`` or no peer skips the ArduCopter part (the manifest says why); likewise PX4
    without its data. Vehicle ``ac1`` is the weak-motor one.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    note = progress or (lambda text: None)
    rng = random.Random(seed)
    manifest: dict[str, Any] = {"seed": seed, "vehicles": {}, "skipped": [], "corrupt": [], "files": []}
    fleet = make_hover_fleet(hover_vehicles, rng)
    first_mcap = None
    for vi, v in enumerate(fleet):
        manifest["vehicles"][v.name] = {"kind": "mcap", "fault": v.fault, "kf": v.kf, "motor_tau": v.motor_tau}
        for j in range(hover_logs):
            name = f"{v.name}_{_stamp(j, vi)}.mcap"
            truth = record_hover(out / name, v, j, seed * 100003 + vi * 101 + j, steps=(j != 1))
            manifest["files"].append({"file": name, "vehicle": v.name, **truth})
            first_mcap = first_mcap or out / name
        note(f"hover {v.name}: {hover_logs} logs")
    first_bin = None
    if arducopter_vehicles > 0:
        try:
            from assistant.vehicles.arducopter.sitl import find_arducopter

            find_arducopter()
            cache = Path(arducopter_cache) if arducopter_cache else out / ".arducopter"
            cache.mkdir(parents=True, exist_ok=True)
            for vi in range(arducopter_vehicles):
                name = f"ac{vi}"
                weak = 0.75 if vi == 1 else None
                manifest["vehicles"][name] = {"kind": "bin", "fault": "weak motor" if weak else None, "engine_mul": weak}
                for j in range(arducopter_flights):
                    fname = f"{name}_{_stamp(j, 20 + vi)}.BIN"
                    cached = cache / fname
                    if not cached.is_file():
                        note(f"ArduCopter SITL: flying {fname}")
                        fly_arducopter(cached, weak_motor=weak)
                    shutil.copyfile(cached, out / fname)
                    manifest["files"].append({"file": fname, "vehicle": name, "weak_motor": weak})
                    first_bin = first_bin or out / fname
        except FileNotFoundError as exc:
            manifest["skipped"].append(f"ArduCopter: {exc}")
    data = Path(px4_data) if px4_data else DATA
    sources = {k: p for k, p in (("px4sih", data / "px4-sih" / "px4-sih-steps.ulg"),
                                 ("px4x21", data / "px4" / "px4-flight-auav-x21.ulg")) if p.is_file()}
    if px4_variants > 0 and sources:
        for k in sources:
            manifest["vehicles"][k] = {"kind": "ulog", "fault": None}
        for item in make_px4_variants(sources, out, px4_variants, rng):
            manifest["files"].append(item)
        note(f"PX4: {px4_variants} logs per source")
    elif px4_variants > 0:
        manifest["skipped"].append(f"PX4: no ULog under {data}")
    if corrupt:
        manifest["corrupt"] = make_corrupt(out, rng, first_mcap, first_bin)
    manifest["n_logs"] = len(manifest["files"]) + len(manifest["corrupt"])
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return manifest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m testkit.fleet_corpus", description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hover-vehicles", type=int, default=20)
    p.add_argument("--hover-logs", type=int, default=9)
    p.add_argument("--arducopter-vehicles", type=int, default=4)
    p.add_argument("--arducopter-flights", type=int, default=3)
    p.add_argument("--arducopter-cache", default=None, help="folder of flown .BIN logs reused across seeds")
    p.add_argument("--px4-variants", type=int, default=4)
    p.add_argument("--no-corrupt", action="store_true")
    args = p.parse_args(argv)
    m = make_corpus(args.out, seed=args.seed, hover_vehicles=args.hover_vehicles, hover_logs=args.hover_logs,
                    arducopter_vehicles=args.arducopter_vehicles, arducopter_flights=args.arducopter_flights,
                    arducopter_cache=args.arducopter_cache, px4_variants=args.px4_variants, corrupt=not args.no_corrupt,
                    progress=lambda text: sys.stderr.write(text + "\n"))
    sys.stderr.write(f"wrote {m['n_logs']} logs to {args.out}" + "".join(f"; skipped {s}" for s in m["skipped"]) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
