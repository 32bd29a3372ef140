"""Acceptance of ``mavtune fleet`` on generated fleets: every log a row, planted vehicles flagged, false positives.

    python -m bench.fleet_flags [--root DIR] [--seeds 0 1 2 3 4] [--propose]

Seed 0 is the whole corpus of ``testkit.fleet_corpus`` (hover SITL MCAP, real ArduCopter SITL ``.BIN`` flights
with one weak-motor vehicle, PX4 ULogs and their variants, corrupt files; ``DIR/corpus0``, generated when
missing). Seeds 1.. redraw the hover fleet (its b0/L spread, drift and noise) and reuse seed 0's ArduCopter and
PX4 files: real-firmware flights are slow to fly, so the same flights stand in every seed (their results come
from the shared cache, ``DIR/fpcache``). Runs ``--no-propose`` by default: the outlier rules use the identified
b0 and L only, which the designs do not change (``--propose`` runs the whole analysis).

Prints per seed the logs, rows, flagged vehicles against the planted faults, and the false-positive rate over
all seeds; writes ``bench/results/fleet_flags.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "fleet_flags.json"


def _corpus(root: Path, seed: int) -> tuple[Path, dict]:
    from testkit.fleet_corpus import make_corpus

    d = root / f"corpus{seed}"
    if not (d / "manifest.json").is_file():
        if seed == 0:
            make_corpus(d, seed=0, arducopter_flights=2, arducopter_cache=root / "accache", px4_variants=4)
        else:
            make_corpus(d, seed=seed, arducopter_vehicles=0, px4_variants=0, corrupt=False)
    manifest = json.loads((d / "manifest.json").read_text())
    if seed != 0 and not manifest.get("shared_from"):
        base = json.loads((root / "corpus0" / "manifest.json").read_text())
        hover = {f["file"] for f in manifest["files"]}
        for f in base["files"]:
            if f["file"] not in hover and not f["file"].endswith(".mcap"):
                shutil.copyfile(root / "corpus0" / f["file"], d / f["file"])
                manifest["files"].append(f)
        for name in base["corrupt"]:
            shutil.copyfile(root / "corpus0" / name, d / name)
        manifest["corrupt"] = base["corrupt"]
        manifest["vehicles"].update({k: v for k, v in base["vehicles"].items() if v["kind"] != "mcap"})
        manifest["shared_from"] = "corpus0"
        manifest["n_logs"] = len(manifest["files"]) + len(manifest["corrupt"])
        (d / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return d, manifest


def main(argv: list[str] | None = None) -> int:
    from assistant.fleet import expand_paths, fleet_table, flagged_vehicles, run_fleet
    from assistant.pipeline import DesignSettings

    p = argparse.ArgumentParser(prog="python -m bench.fleet_flags", description=__doc__.splitlines()[0])
    p.add_argument("--root", default="fleet-corpora", help="where the corpora and the shared cache live (default ./fleet-corpora)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--propose", action="store_true")
    args = p.parse_args(argv)
    root = Path(args.root)
    per_seed = []
    healthy_total = healthy_flagged = 0
    for seed in args.seeds:
        d, manifest = _corpus(root, seed)
        paths = [x for x in expand_paths([str(d)])]
        t0 = time.monotonic()
        run = run_fleet(paths, DesignSettings(method="ude-opt"), cache_dir=root / "fpcache", workers=args.workers, progress=False,
                        propose=args.propose)
        df = fleet_table(run.records)
        flags = flagged_vehicles(df)
        planted = {v: info["fault"] for v, info in manifest["vehicles"].items() if info.get("fault")}
        healthy = [v for v, info in manifest["vehicles"].items() if not info.get("fault")]
        fp = sorted(v for v in flags if v in healthy)
        missed = sorted(v for v in planted if v not in flags)
        logs_in_table = df["file"].nunique()
        healthy_total += len(healthy)
        healthy_flagged += len(fp)
        kinds = df.drop_duplicates("file")["kind"].value_counts(dropna=False).to_dict()
        margin = {}  # how close the healthy vehicles come to the fleet rule's cut: max |z| / cut per kind, axis, quantity
        h = df[df["vehicle"].isin(healthy) & df["fleet_cut"].notna()]
        for (kind, axis), g in h.groupby(["kind", "axis"]):
            for q in ("b0", "L"):
                ratio = (g[f"z_fleet_{q}"].abs() / g["fleet_cut"]).max()
                margin[f"{kind} {axis} {q}"] = {"max_z": round(float(g[f"z_fleet_{q}"].abs().max()), 2),
                                                "cut": round(float(g["fleet_cut"].median()), 2), "max_z_over_cut": round(float(ratio), 3)}
        entry = {"seed": seed, "logs": len(paths), "logs_in_table": int(logs_in_table), "rows": len(df),
                 "kinds": {str(k): int(v) for k, v in kinds.items()},
                 "status": {str(k): int(v) for k, v in df.drop_duplicates("file")["status"].value_counts().items()},
                 "planted": planted, "flagged": flags, "missed": missed, "false_positives": fp,
                 "healthy": len(healthy), "healthy_fleet_z": margin, "computed": run.computed, "cached": run.cached, "wall_s": time.monotonic() - t0}
        per_seed.append(entry)
        print(f"seed {seed}: {len(paths)} logs, {logs_in_table} in the table ({len(df)} rows; {entry['status']}); "
              f"planted {planted}; flagged {sorted(flags)}; missed {missed or 'none'}; false positives {fp or 'none'} "
              f"of {len(healthy)} healthy; computed {run.computed}, cached {run.cached}, {entry['wall_s']:.0f} s", flush=True)
        for v, why in flags.items():
            print(f"   {v}: {'; '.join(why)}")
        closest = max(margin.items(), key=lambda kv: kv[1]["max_z_over_cut"], default=None)
        if closest:
            print(f"   healthy vehicles against the fleet: at most |z| {closest[1]['max_z']} ({closest[0]}; cut {closest[1]['cut']})")
        _write(per_seed, healthy_flagged, healthy_total, args.propose)  # after each seed: a long run keeps what it did
    rate = _write(per_seed, healthy_flagged, healthy_total, args.propose)
    print(f"false-positive rate over {len(args.seeds)} seeds: {healthy_flagged}/{healthy_total} healthy vehicles = {rate:.3f}")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


def _write(per_seed: list, healthy_flagged: int, healthy_total: int, propose: bool) -> float:
    rate = healthy_flagged / healthy_total if healthy_total else float("nan")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"seeds": per_seed, "false_positive_rate": rate, "healthy_flagged": healthy_flagged,
                                   "healthy_total": healthy_total, "propose": propose}, indent=1) + "\n", encoding="utf-8")
    return rate


if __name__ == "__main__":
    sys.exit(main())
