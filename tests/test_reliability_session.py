"""Tune sessions through the fault proxy: lossy, delayed and cut links never leave a silent mix of gains.

``mavtune tune`` runs as a process against the SITL process, through
:class:`faultproxy.FaultProxy`. Afterwards every ``HOV_*`` parameter is read
back *directly* from the SITL (a separate UDP peer, not through the proxy)
and checked against what the assistant says it did:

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
from pathlib import Path

import pytest

from faultproxy import FaultProxy, mavlink_msgid
from sitl.process import SitlProcess
from test_bad_input_files import run_cli
from contract import HOVER_AXIS_PREFIX, HOVER_GAINS
from test_reliability_fuzz import HOV_NAMES, RawGcs

pytestmark = pytest.mark.timeout(300)
PARAM_SET_ID = 23
AXIS_PREFIX = HOVER_AXIS_PREFIX
FIELD_SUFFIX = {g.field: g.suffix for g in HOVER_GAINS}
SPEED = "10"  # vehicle seconds per wall second: a roll tune takes ~6 s of wall time


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def read_vehicle(port: int) -> dict:
    """Every HOV_* parameter straight from the SITL (not through the proxy)."""
    with RawGcs(port) as gcs:
        values = {name: gcs.read_param(name, timeout=0.5, tries=6) for name in HOV_NAMES}
    assert None not in values.values(), values
    return values


def tune(url: str, log_dir: Path, *extra, timeout: float = 240.0):
    run = run_cli(["tune", "--connect", url, "--yes", "--json", "--no-report", "--log-dir", log_dir,
                   "--connect-timeout", "5", *extra], timeout=timeout, cwd=log_dir)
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


DESIGN_KEYS = ("Kp", "Ti", "Td", "T")


def _roll_tune(tmp_path_factory, name: str, faults: dict):
    """One roll tune of a logging SITL (seed 0), through the fault proxy with ``faults``; yields while the SITL runs."""
    log_dir = tmp_path_factory.mktemp(name)
    # Near real time: the 200 ms are wall time, so a fast simulator would see seconds of lag.
    with SitlProcess(["--speed", "2", "--log-dir", str(log_dir / "sitl")]) as sim:
        original = read_vehicle(sim.port)
        with FaultProxy(("127.0.0.1", sim.port), seed=20, lifetime=280, **faults) as proxy:
            run, out = tune(proxy.client_url, log_dir, "--axes", "roll")
            counters = proxy.counters()
        yield {"sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir, "counters": counters,
               "now": read_vehicle(sim.port)}


@pytest.fixture(scope="module")
def lossy_session(tmp_path_factory):
    """One roll tune at 20 % loss and 200 ms delay each way (+-20 ms jitter)."""
    yield from _roll_tune(tmp_path_factory, "lossy", {"loss": 0.2, "delay": 0.2, "jitter": 0.02})


@pytest.fixture(scope="module")
def clean_session(tmp_path_factory):
    yield from _roll_tune(tmp_path_factory, "clean", {})


def test_lossy_link_never_leaves_a_mix_and_the_backup_restores(lossy_session):
    s = lossy_session
    c = s["counters"]
    assert c["up"]["dropped_loss"] > 0 and c["down"]["dropped_loss"] > 0
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])


def test_tune_completes_at_20pct_loss_and_200ms_delay_with_the_clean_links_design(lossy_session, clean_session):
    """The test data come from the vehicle's own log, downloaded whole whatever the loss: the
    design matches the clean link's within 2 % (identification's own run-to-run scatter on the
    same seed is under 1 %; before, lost telemetry samples biased the fit and skipped the axis)."""
    run, out = lossy_session["run"], lossy_session["out"]
    assert run.returncode == 0 and out["state"] == "done", (out or {}).get("abort_reason", run.stderr[-800:])
    assert "data source: log" in run.stderr, run.stderr[-800:]
    decision = out["axes"]["roll"]["decision"]
    assert decision["decision"] in ("kept", "reverted"), decision
    clean = clean_session["out"]
    assert clean_session["run"].returncode == 0 and clean["state"] == "done", clean_session["run"].stderr[-800:]
    lossy_design, clean_design = out["axes"]["roll"]["design"], clean["axes"]["roll"]["design"]
    for key in DESIGN_KEYS:
        assert abs(lossy_design[key] / clean_design[key] - 1) < 0.02, (key, lossy_design[key], clean_design[key])


# A 1 s cut (ridden out by the push's retries) runs in bench/reliability.py; CI time goes to the hard cases.
CUTS = {"cut-6s": 6.0, "cut-for-good": None}


@pytest.fixture(scope="module", params=list(CUTS))
def cut_session(request, tmp_path_factory):
    """One roll tune whose link is cut at the 4th PARAM_SET (mid-push), for 6 s or for good."""
    cut_s = CUTS[request.param]
    log_dir = tmp_path_factory.mktemp(request.param)
    with SitlProcess(["--speed", SPEED, "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        with FaultProxy(("127.0.0.1", sim.port), seed=3, lifetime=280) as proxy:
            # Backup only reads: the 4th PARAM_SET of the session is the 4th gain of the push.
            started = proxy.cut_when(lambda p: mavlink_msgid(p) == PARAM_SET_ID, after=4, duration=cut_s)
            run, out = tune(proxy.client_url, log_dir, "--axes", "roll", timeout=120)
        yield {"id": request.param, "sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "cut": started.is_set(), "now": read_vehicle(sim.port)}


def test_cut_mid_push_leaves_no_silent_mix(cut_session):
    s = cut_session
    run = s["run"]
    assert s["cut"], "the session never pushed: the cut did not happen"
    assert not run.hung and "Traceback" not in run.stderr, run.stderr[-2000:]
    problems = mix_problems(s["out"], run.stderr, s["original"], s["now"])
    assert not problems, (problems, run.stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    if s["id"] == "cut-6s":
        # The link is back long before the session's restore deadline: everything must be restored.
        assert s["out"]["state"] == "done" or s["out"]["restored"], s["out"]["abort_reason"]
    if s["id"] == "cut-for-good":
        assert run.returncode != 0 and not s["out"]["restored"]
        changed = [n for n in HOV_NAMES if s["now"][n] != s["original"][n]]
        assert changed, "a push cut at its 4th parameter left nothing changed: the cut missed the push"


def test_cut_mid_push_backup_restores_everything(cut_session):
    s = cut_session
    assert s["cut"]
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])


def _identified_roll(faults: dict, log_dir: Path) -> dict:
    with SitlProcess(["--speed", "2", "--no-log", "--seed", "100"]) as sim:
        with FaultProxy(("127.0.0.1", sim.port), seed=100, lifetime=200, **faults) as proxy:
            run, out = tune(proxy.client_url, log_dir, "--axes", "roll", "--dry-run", timeout=180)
    assert out is not None and out["axes"]["roll"].get("model"), run.stderr[-1500:]
    return out["axes"]["roll"]["model"]


def test_reordered_telemetry_identifies_as_a_clean_link(tmp_path):
    """20 % of datagrams held 50 ms (overtaken by later ones): the identified roll model must
    match a clean link's. Late samples are inserted in time order, the disturbance looked up by
    time, and its ACK travels with its first step; before that, the same seeds gave L = 0.117-0.139 s
    against 0.1127 s clean (identification's own scatter on this seed: < 0.5 ms)."""
    (tmp_path / "clean").mkdir()
    (tmp_path / "reorder").mkdir()
    clean = _identified_roll({}, tmp_path / "clean")
    reordered = _identified_roll({"reorder": 0.2, "reorder_delay": 0.05}, tmp_path / "reorder")
    assert abs(reordered["L"] - clean["L"]) < 0.002, (clean, reordered)  # s
    assert abs(reordered["b0"] / clean["b0"] - 1) < 0.01, (clean, reordered)


# --- late echoes and a starved client: never a mix --------------------------------------------

PARAM_VALUE_ID = 22


@pytest.fixture(scope="module", params=["late", "late+cut"])
def late_session(request, tmp_path_factory):
    """A roll tune whose PARAM_VALUE echoes arrive 1.3 s late (the client waits 1 s per try), and
    the same with the link cut for 6 s at the 4th PARAM_SET (the restore meets the late echoes)."""
    log_dir = tmp_path_factory.mktemp(request.param.replace("+", "_"))
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        with FaultProxy(("127.0.0.1", sim.port), seed=5, lifetime=280) as proxy:
            proxy.set(direction="down", late_msgid=PARAM_VALUE_ID, late_delay=1.3)
            if request.param == "late+cut":
                proxy.cut_when(lambda p: mavlink_msgid(p) == PARAM_SET_ID, after=4, duration=6.0)
            run, out = tune(proxy.client_url, log_dir, "--axes", "roll", timeout=260)
            counters = proxy.counters()
        yield {"id": request.param, "sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "counters": counters, "now": read_vehicle(sim.port)}


def test_late_echoes_never_leave_a_mix(late_session):
    s = late_session
    assert s["counters"]["down"]["late"] > 0, "no PARAM_VALUE was delayed: the fault did not act"
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    # read back from the SITL: per axis every original or every designed value
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    if s["out"] is not None and s["out"]["state"] == "aborted":
        # the restore read everything back: what it reports is what the SITL holds
        actual = (s["out"].get("restore") or {}).get("actual") or {}
        for name, value in actual.items():
            if value is not None:
                assert f32(value) == s["now"][name], (name, value, s["now"][name])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])


@pytest.fixture(scope="module")
def starved_session(tmp_path_factory):
    """A roll tune while burner processes (2 per core, bounded to 150 s, stopped by pid) starve the client."""
    import os
    import subprocess
    import sys

    log_dir = tmp_path_factory.mktemp("starved")
    burn = "import time\nend = time.monotonic() + 150\nwhile time.monotonic() < end:\n    pass\n"
    burners = []
    with SitlProcess(["--speed", "2", "--no-log"]) as sim:
        original = read_vehicle(sim.port)
        try:
            burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(2 * (os.cpu_count() or 2))]
            run, out = tune(f"udpout:127.0.0.1:{sim.port}", log_dir, "--axes", "roll", timeout=260)
        finally:
            for b in burners:
                b.kill()
            for b in burners:
                b.wait(10)
        yield {"sim": sim, "run": run, "out": out, "original": original, "log_dir": log_dir,
               "now": read_vehicle(sim.port)}


def test_a_starved_client_never_leaves_a_mix(starved_session):
    s = starved_session
    assert not s["run"].hung and "Traceback" not in s["run"].stderr, s["run"].stderr[-2000:]
    problems = mix_problems(s["out"], s["run"].stderr, s["original"], s["now"])
    assert not problems, (problems, s["run"].stderr[-1500:])
    assert not prefix_problems(s["out"]), prefix_problems(s["out"])
    restore_from_backup(s["sim"].port, s["out"], s["log_dir"], s["original"])
