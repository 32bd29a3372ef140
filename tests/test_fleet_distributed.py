"""``mavtune fleet`` on a small generated corpus: a local cluster, then a ``dask scheduler`` with two ``dask worker``
processes on loopback (separate processes, free ports) give the identical table; every log is a row, corrupt
ones with their reason; a second run over the same files recomputes nothing (the cache by file hash)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).parent / "dask"
RUN_COLUMNS = ["seconds", "cached"]  # bookkeeping of the run, not results


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    from testkit.fleet_corpus import make_corpus

    out = tmp_path_factory.mktemp("corpus")
    # 1 hover vehicle x 2 flights (one with steps, one ordinary hover) and 5 damaged files: 7 logs, 1 design; every
    # process start is CPU on a 2-core machine, so the runs use as few as show the point (the table of 9 took 34 s)
    manifest = make_corpus(out, seed=7, hover_vehicles=1, hover_logs=2, arducopter_vehicles=0, px4_variants=0)
    return out, manifest


def _fleet(corpus_dir, log_dir, *extra):
    run = cli_run(["fleet", str(corpus_dir), "--json", "--no-report",
                          "--log-dir", str(log_dir), *map(str, extra)], cwd=ROOT, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    return json.loads(run.stdout)


def _table(out):
    return pd.read_csv(out["csv"]).drop(columns=RUN_COLUMNS)


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.timeout(1800)  # three fleet runs of 7 logs: under a minute on 2 idle cores, far more on a loaded machine
@pytest.mark.skipif(not DASK.is_file(), reason=f"no dask command beside {sys.executable}")
def test_scheduler_and_two_workers_give_the_local_table(corpus, tmp_path):
    corpus_dir, manifest = corpus
    local = _fleet(corpus_dir, tmp_path / "local", "--workers", "2")
    table = _table(local)
    names = {Path(f).name for f in table["file"]}
    assert names == {f["file"] for f in manifest["files"]} | set(manifest["corrupt"])  # every log is a row
    assert local["computed"] == manifest["n_logs"] and local["cached"] == 0
    assert set(local["phases"]) == {"connect", "fingerprint", "analyse"} and 0 < local["phases"]["analyse"] < local["wall_s"]
    broken = table[table["file"].str.contains("broken")]
    assert set(broken["status"]) == {"unreadable"} and broken["reason"].str.len().min() > 10
    stepped = table[table["file"].str.contains("20260301") & (table["axis"] == "roll")]
    assert (stepped["status"] == "identified").all() and stepped["b0"].notna().all()

    again = _fleet(corpus_dir, tmp_path / "local", "--workers", "1")  # same cache: nothing recomputed, the same table
    assert again["computed"] == 0 and again["cached"] == manifest["n_logs"]
    pd.testing.assert_frame_equal(_table(again), table)

    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        deadline = time.monotonic() + 120
        while not sched_file.is_file() or not sched_file.read_text().strip():
            assert time.monotonic() < deadline, "the scheduler wrote no address"
            assert procs[0].poll() is None, "the scheduler exited"
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(2):
            procs.append(subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(sched_file), "--host", "127.0.0.1",
                                           "--nthreads", "1", "--nworkers", "1", "--no-nanny", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=ROOT))
        from dask.distributed import Client

        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=180)
        dist = _fleet(corpus_dir, tmp_path / "dist", "--scheduler", address)
    finally:
        _stop(procs[::-1])
    assert dist["workers"] == 2 and dist["scheduler"] == address and dist["computed"] == manifest["n_logs"]
    pd.testing.assert_frame_equal(_table(dist), table)


def test_bad_fleet_input_is_one_line(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    for args, needle in (([str(tmp_path)], "no .BIN, .ulg"), ([str(tmp_path / "nope")], "no such file"),
                         ([str(tmp_path / "*.mcap")], "matches no file"),
                         ([str(tmp_path / "notes.txt"), "--scheduler", "localhost"], "not a scheduler address"),
                         ([str(tmp_path / "notes.txt"), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], "--workers"),
                         ([str(tmp_path / "notes.txt"), "--vehicle-pattern", "(x"], "not a regular expression")):
        run = cli_run(["fleet", *args, "--json"], cwd=ROOT,
                             timeout=120)
        assert run.returncode == 2 and run.stdout == "", (args, run.stdout)
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (args, run.stderr)
