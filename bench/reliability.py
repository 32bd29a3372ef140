"""Reliability figures: tune sessions under link faults, MAVLink fuzz at the SITL, the bad-input corpus.

Run::

    python -m bench.reliability            # everything, ~25 min on 2 cores
    python -m bench.reliability --quick    # one session per fault, 10^6 fuzz bytes

Prints a table per part and writes ``bench/results/reliability.json``.

Sessions: ``mavtune tune --axes roll`` as a process against the SITL process
(``--speed 2``: the faults act in wall time, so the vehicle must not run much
faster than real time) through ``testkit/faultproxy.py``. Afterwards every
``HOV_*`` parameter is read directly from the SITL. Outcomes:

* ``completed``: state ``done``, the gains are what the JSON says (``tuned``: and
  the axis was pushed, verified and re-tested, not skipped);
* ``restored``: aborted, and every parameter is back at its original value;
* ``named``: aborted, not restored, the error names every changed parameter;
* ``half_applied``: anything else (a silent mix), or a write prefix the session did not
  check stable (re-checked here on the identified model): must be 0.

Then the backup file is restored with ``mavtune params restore`` and checked.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

from sitl.process import SitlProcess
from testkit.bad_files import ANALYZE_NAMES, build_corpus
from testkit.cli_runs import one_line_error_problems, run_cli, run_cli_batch
from testkit.fault_sessions import PARAM_SET_ID, mix_problems, prefix_problems, read_vehicle, restore_from_backup, tune
from testkit.faultproxy import FaultProxy, mavlink_msgid
from testkit.fuzz import HOV_NAMES, RawGcs, run_fuzz, snapshot, stopped_summary

ROOT = Path(__file__).resolve().parents[1]

FAULTS = {
    "none": {},
    "loss 5%": {"loss": 0.05},
    "loss 20%": {"loss": 0.2},
    "delay 200 ms": {"delay": 0.2, "jitter": 0.02},
    "loss 20% + delay 200 ms": {"loss": 0.2, "delay": 0.2, "jitter": 0.02},
    "duplicate 20%": {"duplicate": 0.2},
    "reorder 20%": {"reorder": 0.2, "reorder_delay": 0.05},
    "corrupt 5%": {"corrupt": 0.05, "corrupt_bits": 3},
    # PARAM_VALUE echoes 1.3 s late: after the client's 1 s per-parameter wait
    "late echoes 1.3 s": {"late_msgid": 22, "late_delay": 1.3},
}
CUTS = {"cut mid-push 1 s": 1.0, "cut mid-push 6 s": 6.0, "cut mid-push for good": None,
        "late echoes + cut 6 s": 6.0}
# Burner processes (2 per core, each bounded to 150 s, stopped by pid) starve the client.
STARVED = {"CPU-starved client": 2}


def _burners(per_core: int) -> list:
    import os
    import subprocess

    code = "import time\nend = time.monotonic() + 150\nwhile time.monotonic() < end:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(per_core * (os.cpu_count() or 2))]


def one_session(name: str, faults: dict, cut_s, seed: int, work: Path) -> dict:
    log_dir = work / f"{name.replace(' ', '_').replace('%', 'pc').replace('+', 'and')}-{seed}"
    log_dir.mkdir(parents=True)
    with SitlProcess(["--speed", "2", "--no-log", "--seed", str(seed)]) as sim:
        original = read_vehicle(sim.port)
        burners = _burners(STARVED[name]) if name in STARVED else []
        try:
            with FaultProxy(("127.0.0.1", sim.port), seed=seed, lifetime=400, **faults) as proxy:
                started = None
                if name in CUTS:
                    started = proxy.cut_when(lambda p: mavlink_msgid(p) == PARAM_SET_ID, after=4, duration=cut_s)
                run, out = tune(proxy.client_url, log_dir, "--axes", "roll", timeout=300)
                counters = proxy.counters()
        finally:
            for b in burners:
                b.kill()
            for b in burners:
                b.wait(10)
        now = read_vehicle(sim.port)
        problems = mix_problems(out, run.stderr, original, now) + prefix_problems(out)
        prefixes = sum(len([st for st in w["steps"]]) for o in ((out or {}).get("axes") or {}).values()
                       for w in o.get("writes") or [])
        changed = sorted(n for n in HOV_NAMES if now[n] != original[n])
        if run.hung:
            outcome = "hung"
        elif problems:
            outcome = "half_applied"
        elif out is not None and out["state"] == "done":
            outcome = "completed"
        elif not changed:
            outcome = "restored"
        else:
            outcome = "named"
        has_backup = bool(out and out.get("backup") and Path(out["backup"]).is_file()) or any(log_dir.glob("backup-*.json"))
        if not has_backup and not changed:
            backup_ok = None  # failed before the backup, nothing changed: nothing to restore
        else:
            try:
                restore_from_backup(sim.port, out, log_dir, original)
                backup_ok = True
            except AssertionError:
                backup_ok = False
    last = run.stderr.strip().splitlines()[-1] if run.stderr.strip() else ""
    return {"fault": name, "seed": seed, "outcome": outcome, "problems": problems, "changed_after": changed,
            "backup_restores": backup_ok, "exit": run.returncode, "wall_s": round(run.wall_s, 2),
            "cut_happened": None if started is None else started.is_set(),
            "decision": ((out or {}).get("axes", {}).get("roll") or {}).get("decision"),
            "prefixes_checked": prefixes, "on_vehicle": (out or {}).get("on_vehicle"),
            "error": last if run.returncode else None, "proxy": counters}


def sessions(repeats: int, work: Path) -> list[dict]:
    results = []
    plan = ([(n, f, None) for n, f in FAULTS.items()]
            + [(n, FAULTS["late echoes 1.3 s"] if n.startswith("late") else {}, c) for n, c in CUTS.items()]
            + [(n, {}, None) for n in STARVED])
    for name, faults, cut_s in plan:
        for k in range(repeats):
            try:
                r = one_session(name, faults, cut_s, seed=100 + k, work=work)
            except (AssertionError, TimeoutError, OSError) as exc:
                # The harness itself failed (e.g. the SITL did not answer before the session): not a session outcome.
                r = {"fault": name, "seed": 100 + k, "outcome": "harness_error", "exit": None, "wall_s": 0.0,
                     "backup_restores": False, "error": f"{type(exc).__name__}: {str(exc)[:300]}"}
            results.append(r)
            print(f"  {name:26s} seed {r['seed']}: {r['outcome']:12s} exit {r['exit']}  {r['wall_s']:6.1f} s  "
                  f"backup restores: {r['backup_restores']}  {r['error'] or ''}"[:200], flush=True)
    return results


def fuzz(total_bytes: int, seeds: int) -> list[dict]:
    out = []
    for seed in range(seeds):
        with SitlProcess(["--speed", "1", "--no-log", "--seed", str(seed)]) as sim:
            with RawGcs(sim.port) as gcs:
                before = snapshot(gcs)
            result = run_fuzz(sim.port, total_bytes, seed=1000 + seed)
            alive = sim.proc.poll() is None
            with RawGcs(sim.port) as gcs:
                after = snapshot(gcs)
                hb = gcs.heartbeat()
            sim.stop()
        summary = stopped_summary(sim) if alive else {}
        r = {"seed": 1000 + seed, **result, "alive": alive, "answering": None not in after.values(),
             "params_unchanged": after == before, "armed_after": bool(hb and hb.base_mode & 128),
             "sitl_counters": summary}
        out.append(r)
        print(f"  seed {r['seed']}: {r['bytes']:,} bytes in {r['datagrams']} datagrams, {r['wall_s']:.1f} s; alive "
              f"{alive}, answering {r['answering']}, params unchanged {r['params_unchanged']}, "
              f"SITL counters {summary}", flush=True)
    return out


def bad_inputs(work: Path) -> dict:
    good, bad = build_corpus(work / "corpus")
    argvs, labels = [], []
    for command in ("identify", "analyze"):
        for b in bad:
            if b.name == "huge_sparse.csv":
                continue
            argvs.append([command, b.path, "--json"])
            labels.append((command, b.name))
    runs = run_cli_batch(argvs, cwd=work)
    huge = run_cli(["identify", next(b.path for b in bad if b.name == "huge_sparse.csv"), "--json"], cwd=work)
    baseline = run_cli(["identify", good["csv"], "--json"], cwd=work)
    rows = []
    for (command, name), run in list(zip(labels, runs)) + [(("identify", "huge_sparse.csv"), huge)]:
        problems = one_line_error_problems(run)
        outcome = "clean error" if not problems else ("internal error" if "internal error" in run.stderr else
                                                      "exit 0" if run.returncode == 0 else "; ".join(problems))
        rows.append({"command": command, "file": name, "outcome": outcome, "exit": run.returncode,
                     "wall_s": round(run.wall_s, 3)})
    tally: dict = {}
    for r in rows:
        tally[r["outcome"]] = tally.get(r["outcome"], 0) + 1
    return {"tried": len(rows), "outcomes": tally, "rows": rows,
            "huge_file": {"size_mb": 200, "peak_rss_mb": round(huge.maxrss_mb, 1),
                          "baseline_peak_rss_mb": round(baseline.maxrss_mb, 1), "wall_s": round(huge.wall_s, 2)},
            "analyze_subset_in_ci": ANALYZE_NAMES}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="one session per fault, 10^6 fuzz bytes")
    p.add_argument("--sessions", type=int, default=None, help="sessions per fault (default 3, --quick 1)")
    p.add_argument("--fuzz-bytes", type=int, default=None, help="fuzz bytes per SITL run (default 10^6)")
    p.add_argument("--fuzz-runs", type=int, default=None, help="SITL runs fuzzed, each with its own seed (default 5, --quick 1)")
    p.add_argument("--skip", action="append", default=[], choices=("sessions", "fuzz", "bad-inputs"))
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "reliability.json"))
    args = p.parse_args(argv)
    repeats = args.sessions or (1 if args.quick else 3)
    fuzz_bytes = args.fuzz_bytes or 1_000_000
    fuzz_runs = args.fuzz_runs or (1 if args.quick else 5)
    report: dict = {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    t0 = time.monotonic()
    with TemporaryDirectory() as tmp:
        work = Path(tmp)
        if "fuzz" not in args.skip:
            print(f"fuzz: {fuzz_runs} SITL run(s) x {fuzz_bytes:,} bytes", flush=True)
            runs = fuzz(fuzz_bytes, fuzz_runs)
            report["fuzz"] = {"runs": runs, "bytes_total": sum(r["bytes"] for r in runs),
                              "crashes": sum(not r["alive"] for r in runs),
                              "not_answering": sum(not r["answering"] for r in runs),
                              "params_changed": sum(not r["params_unchanged"] for r in runs)}
        if "bad-inputs" not in args.skip:
            print("bad inputs: corpus x {identify, analyze}", flush=True)
            report["bad_inputs"] = bad_inputs(work)
            b = report["bad_inputs"]
            print(f"  tried {b['tried']}: {b['outcomes']}")
            for r in b["rows"]:
                if r["outcome"] != "clean error":
                    print(f"    {r['command']:8s} {r['file']:24s} {r['outcome']}")
            h = b["huge_file"]
            print(f"  200 MB CSV: peak RSS {h['peak_rss_mb']} MB (30 s log: {h['baseline_peak_rss_mb']} MB), {h['wall_s']} s")
        if "sessions" not in args.skip:
            print(f"sessions: {len(FAULTS) + len(CUTS) + len(STARVED)} faults x {repeats}", flush=True)
            rows = sessions(repeats, work)
            table: dict = {}
            for r in rows:
                t = table.setdefault(r["fault"], {"run": 0, "completed": 0, "tuned": 0, "restored": 0, "named": 0,
                                                  "half_applied": 0, "hung": 0, "harness_error": 0, "backup_restores": 0})
                t["run"] += 1
                # completed *and* the axis pushed, verified and re-tested (kept or reverted), not skipped
                t["tuned"] += r["outcome"] == "completed" and (r.get("decision") or {}).get("decision") in ("kept", "reverted")
                t[r["outcome"]] += 1
                t["backup_restores"] += bool(r["backup_restores"])
                t["backup_not_needed"] = t.get("backup_not_needed", 0) + (r["backup_restores"] is None)
            report["sessions"] = {"table": table, "runs": rows,
                                  "half_applied_total": sum(t["half_applied"] for t in table.values()),
                                  "prefixes_checked_total": sum(r.get("prefixes_checked") or 0 for r in rows)}
    report["wall_s"] = round(time.monotonic() - t0, 1)
    print()
    if "sessions" in report:
        print(f"{'fault':26s} {'run':>4s} {'completed':>9s} {'(tuned)':>7s} {'restored':>8s} {'named':>6s} "
              f"{'half-applied':>12s} {'hung':>4s} {'backup ok':>9s}")
        for name, t in report["sessions"]["table"].items():
            print(f"{name:26s} {t['run']:4d} {t['completed']:9d} {t['tuned']:7d} {t['restored']:8d} {t['named']:6d} "
                  f"{t['half_applied']:12d} {t['hung']:4d} {t['backup_restores']:9d}"
                  + (f"  ({t['backup_not_needed']} failed before the backup)" if t.get("backup_not_needed") else ""))
        print(f"half-applied in total: {report['sessions']['half_applied_total']} (must be 0); "
              f"write prefixes checked stable: {report['sessions']['prefixes_checked_total']}")
    if "fuzz" in report:
        f = report["fuzz"]
        print(f"fuzz bytes sent: {f['bytes_total']:,}; crashes {f['crashes']}, not answering {f['not_answering']}, "
              f"parameters changed {f['params_changed']}")
    if "bad_inputs" in report:
        print(f"bad inputs tried: {report['bad_inputs']['tried']}; outcomes {report['bad_inputs']['outcomes']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(f"written {out} ({report['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
