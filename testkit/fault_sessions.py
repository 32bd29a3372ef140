"""Tune sessions through the fault proxy, judged from the vehicle (tests and bench/reliability.py).

``tune`` runs ``mavtune tune`` as a process; ``read_vehicle`` reads every ``HOV_*``
parameter straight from the SITL (not through the proxy); ``mix_problems`` and
``prefix_problems`` say how the vehicle's gains or the recorded write prefixes contradict
what the assistant reported; ``restore_from_backup`` restores with ``mavtune params restore``.

What the tests/test_reliability_*.py sessions check, from the vehicle afterwards:

* state ``done``: each axis holds either all of its designed gains (kept) or
  all of its original ones (reverted/skipped), never some of each;
* ``aborted`` with ``restored``: every parameter is back at its original value;
* ``aborted`` without ``restored``: the error names every parameter that is
  not at its original value;

and the backup file restores every parameter with ``mavtune params restore``.
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

from contract import HOVER_AXIS_PREFIX, HOVER_GAINS
from testkit.cli_runs import run_cli, watch_child
from testkit.fuzz import HOV_NAMES, RawGcs
from testkit.zygote import CliProcess

PARAM_SET_ID = 23
# The design is not what these sessions test (test_e2e_tune and the tuning tests cover it): the
# non-robust design of the identified model is a fraction of the robust one's CPU.
FAST = ("--axes", "roll", "--no-robust")
AXIS_PREFIX = HOVER_AXIS_PREFIX
FIELD_SUFFIX = {g.field: g.suffix for g in HOVER_GAINS}


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def read_vehicle(port: int) -> dict:
    """Every HOV_* parameter straight from the SITL (not through the proxy)."""
    # Tries of 1 s (a late answer to an earlier try counts) until one 60 s wall-clock ceiling for
    # all names: a SITL starved by a busy machine answers late, not never; 3 s per name
    # (6 x 0.5 s) failed a loaded run.
    deadline = time.monotonic() + 60.0
    values: dict = {}
    with RawGcs(port) as gcs:
        for name in HOV_NAMES:
            values[name] = None
            while values[name] is None and time.monotonic() < deadline:
                values[name] = gcs.read_param(name, timeout=1.0, tries=1)
    assert None not in values.values(), values
    return values


def tune(url: str, log_dir: Path, *extra, timeout: float = 240.0, starve: tuple[float, float] | None = None):
    run = run_cli(["tune", "--connect", url, "--yes", "--json", "--no-report", "--log-dir", log_dir,
                   "--connect-timeout", "5", *extra], timeout=timeout, cwd=log_dir, starve=starve)
    out = json.loads(run.stdout) if run.stdout.strip() else None
    return run, out


def mix_problems(out, stderr: str, original: dict, now: dict) -> list[str]:
    """How the vehicle's gains contradict what the assistant reported (empty list: consistent)."""
    changed = {n for n in HOV_NAMES if now[n] != original[n]}
    if out is None:
        named = {n for n in changed if n in stderr}
        return [] if named == changed else [f"no JSON and the error does not name {sorted(changed - named)}"]
    if out["state"] == "done":
        problems = []
        for axis, prefix in AXIS_PREFIX.items():
            o = out["axes"].get(axis)
            names = [f"HOV_{prefix}_{s}" for s in FIELD_SUFFIX.values()]
            kept = o is not None and (o.get("decision") or {}).get("decision") == "kept"
            if kept:
                pushed = o.get("gains") or o["design"]
                want = {f"HOV_{prefix}_{FIELD_SUFFIX[k]}": f32(v) for k, v in pushed.items() if k in FIELD_SUFFIX}
                bad = [n for n in names if n in want and now[n] != want[n]]
                if bad:
                    problems.append(f"{axis} kept but {bad} do not hold the design")
            else:
                bad = [n for n in names if n in changed]
                if bad:
                    problems.append(f"{axis} not kept but {bad} changed")
        return problems
    if out.get("restored"):
        return [f"reported restored but {sorted(changed)} differ from the backup"] if changed else []
    text = stderr + json.dumps(out)
    missing = sorted(n for n in changed if n not in text)
    return [f"not restored and the error does not name {missing}"] if missing else []


def prefix_problems(out) -> list[str]:
    """Every prefix of every push in ``out`` (the session's JSON), re-checked here on the identified model.

    The session records each write with the margins of the gain set it left on the vehicle;
    the set is rebuilt from the original gains and the steps, and its margins recomputed
    independently (tuning.margins.loop_margins on the JSON's model with the hold delay): it
    must be stable and match what the session recorded (1e-6 relative).
    """
    from identification import PlantModel
    from tuning import PID2DOF
    from tuning.margins import loop_margins

    problems = []
    for axis, o in ((out or {}).get("axes") or {}).items():
        model = o.get("model")
        if not o.get("writes") or not model:
            continue
        plant = PlantModel.double_integrator(model["b0"], model["L"] + (model.get("extra") or {}).get("hold_delay", 0.0))
        gains = dict(o["original"])
        for write in o["writes"]:
            for step in (s for s in write["steps"] if s["axis"] == axis):
                gains[step["key"]] = step["value"]
                check = step["check"] or {}
                m = loop_margins(plant, PID2DOF(**gains))
                if not (check.get("ok") and m.stable):
                    problems.append(f"{axis} {write['label']}: after {step['key']} the set {gains} is not safe "
                                    f"(recorded {check}, recomputed stable={m.stable})")
                elif abs(m.pm_deg - check["PM_deg"]) > 1e-6 * max(1.0, abs(m.pm_deg)):
                    problems.append(f"{axis}: recorded PM {check['PM_deg']} != recomputed {m.pm_deg}")
    return problems


def restore_from_backup(port: int, out, log_dir: Path, original: dict) -> None:
    backups = [Path(out["backup"])] if out and out.get("backup") else sorted(log_dir.glob("backup-*.json"))
    assert backups and backups[0].is_file(), "no backup file was written"
    saved = json.loads(backups[0].read_text())["params"]
    # The backup holds every parameter the session may change (the tuned axes' gains).
    assert {n: f32(v) for n, v in saved.items()} == {n: original[n] for n in saved}, "the backup is not the originals"
    run = run_cli(["params", "restore", "--file", backups[0], "--connect", f"udpout:127.0.0.1:{port}", "--json"],
                  timeout=60, cwd=log_dir)
    assert run.returncode == 0, run.stderr[-1500:]
    assert read_vehicle(port) == original


@dataclass
class CutRun:
    """A ``mavtune tune`` child whose link was cut at its re-test: exit code, its output, when the cut began."""

    rc: int | None
    stdout: str
    stderr: str
    cut: dict[str, float] = field(default_factory=dict)  # {"wall": monotonic s of the cut}; empty: never cut


def tune_cut_at_retest(args: list[str], proxy, cut_s: float | None, *, cwd: str, timeout: float) -> CutRun:
    """Run ``mavtune <args>`` (a tune through ``proxy``) and cut the link for ``cut_s`` s (``None``: for good) when it
    prints its ``re-test`` phase line: a vehicle event (the new gains are on the vehicle), not a wall-clock guess.

    Its pipes are read by :func:`testkit.cli_runs.watch_child`; a child still running after ``timeout`` wall s is
    killed.
    """
    proc = CliProcess(args, cwd=cwd)
    out = CutRun(rc=None, stdout="", stderr="")

    def on_line(line: str) -> None:
        if not out.cut and line.rstrip().endswith(": re-test"):
            proxy.cut(cut_s)
            out.cut["wall"] = time.monotonic()

    out.stdout, out.stderr, _ = watch_child(proc, on_line, timeout)
    out.rc = proc.returncode
    return out

