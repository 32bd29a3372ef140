"""Run ``mavtune`` as child processes and judge a clean failure (tests and bench/reliability.py)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import io
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from testkit.zygote import CliProcess

ROOT = Path(__file__).resolve().parents[1]
CLI_TIMEOUT_S = 60.0  # a bad file must fail fast; this only bounds a hang

# -- running the CLI -------------------------------------------------------


def watch_child(proc, on_line, timeout: float) -> tuple[str, str, bool]:
    """Read a running child's stderr line by line (``on_line(line)`` for each, as it comes: a test reacts to the phase
    a tune says it is in) and its stdout whole, each in its own thread (``communicate()`` would race the watcher
    for stderr); wait up to ``timeout`` wall s, then kill it.

    Returns
    -------
    tuple
        ``(stdout, stderr, timed_out)``.
    """
    lines: list[str] = []
    chunks: list[str] = []

    def watch() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            on_line(line)

    def read_stdout() -> None:
        assert proc.stdout is not None
        chunks.append(proc.stdout.read())

    readers = [threading.Thread(target=watch, daemon=True), threading.Thread(target=read_stdout, daemon=True)]
    for r in readers:
        r.start()
    timed_out = False
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.kill()
        proc.wait()
    for r in readers:
        r.join(10.0)
    return "".join(chunks), "".join(lines), timed_out


def run_main(args, *, stdin: str | None = None, cwd=None) -> subprocess.CompletedProcess:
    """``mavtune *args`` run in this process by ``cli.main.main``, stdout/stderr/stdin captured.

    What a child process would print and return, without its ~2 s of CPU for importing the numerics
    (python-control alone: 1.7 s), which over a module's dozens of runs is most of its cost. Use a
    child process (:func:`run_cli`) where the process itself is under test: signals, peak memory,
    a hang, stdout holding exactly one JSON object.
    """
    from cli.main import main

    out, err = io.StringIO(), io.StringIO()
    old_stdin, old_cwd = sys.stdin, os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        sys.stdin = io.StringIO(stdin or "")
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main([str(a) for a in args])
            except SystemExit as exc:  # argparse's usage errors
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.stdin = old_stdin
        os.chdir(old_cwd)
    return subprocess.CompletedProcess(list(args), rc, out.getvalue(), err.getvalue())


@dataclass
class CliRun:
    args: list
    returncode: int | None  # None: killed on timeout
    stdout: str
    stderr: str
    wall_s: float
    maxrss_mb: float  # peak resident set of the child process
    stops: int = 0  # times it was stopped (SIGSTOP) by ``starve``

    @property
    def hung(self) -> bool:
        return self.returncode is None


def _starve(pid: int, run_s: float, stop_s: float, done: threading.Event, stops: list) -> None:
    """Let ``pid`` run ``run_s`` of every ``run_s + stop_s`` wall seconds (SIGSTOP/SIGCONT) until ``done``."""
    import signal

    while not done.wait(run_s):
        os.kill(pid, signal.SIGSTOP)  # the caller reaps only after ``done``: the pid is still this child's
        stops.append(time.monotonic())
        done.wait(stop_s)
        os.kill(pid, signal.SIGCONT)


def run_cli(args, *, timeout=CLI_TIMEOUT_S, cwd=None, starve: tuple[float, float] | None = None) -> CliRun:
    """Run ``mavtune *args`` as a child process and measure it (peak RSS via wait4, so per child).

    The child is forked by :mod:`testkit.zygote` (its imports paid once per test process; its peak RSS
    then includes the zygote's pages). ``starve=(run_s, stop_s)`` starves it of CPU without burning any:
    stopped (SIGSTOP) ``stop_s`` of every ``run_s + stop_s`` wall seconds, whatever else the machine
    runs; that child is a fresh ``python -m cli``, reaped here, so no reused pid is ever signalled.
    """
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    start = time.monotonic()
    if starve is None:
        with CliProcess(args, cwd=cwd or ROOT, env=env) as child:
            got = {"out": [], "err": []}
            readers = [threading.Thread(target=lambda s=s, k=k: got[k].append(s.read()), daemon=True)
                       for s, k in ((child.stdout, "out"), (child.stderr, "err"))]
            for r in readers:
                r.start()
            try:
                child.wait(timeout)
                hung = False
            except subprocess.TimeoutExpired:  # a hang: killed, what it printed kept
                child.kill()
                child.wait(30.0)
                hung = True
            for r in readers:
                r.join(10.0)
        return CliRun(child.args, None if hung else child.returncode, "".join(got["out"]), "".join(got["err"]),
                      time.monotonic() - start, child.maxrss_mb)
    cmd = [sys.executable, "-m", "cli", *map(str, args)]

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            cwd=cwd or ROOT, env=env)
    stop_starving = threading.Event()
    starver, stops = None, []
    if starve is not None:
        starver = threading.Thread(target=_starve, args=(proc.pid, *starve, stop_starving, stops), daemon=True)
        starver.start()
    chunks = {"out": [], "err": []}
    readers = [threading.Thread(target=lambda s=s, k=k: chunks[k].append(s.read()), daemon=True)
               for s, k in ((proc.stdout, "out"), (proc.stderr, "err"))]
    for r in readers:
        r.start()
    deadline = start + timeout
    exited = False
    while time.monotonic() < deadline:
        # exited, not yet reaped (WNOWAIT): the pid cannot be reused while the starver may still signal it
        if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
            exited = True
            break
        time.sleep(0.01)
    stop_starving.set()
    if starver is not None:
        starver.join()
    if not exited:
        proc.kill()
    _, status, rusage = os.wait4(proc.pid, 0)
    if not exited:
        status = None
    proc.returncode = -9 if status is None else os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
    for r in readers:
        r.join(5.0)
    proc.stdout.close()
    proc.stderr.close()
    return CliRun(list(map(str, args)), None if status is None else proc.returncode,
                  b"".join(chunks["out"]).decode("utf-8", "replace"),
                  b"".join(chunks["err"]).decode("utf-8", "replace"),
                  time.monotonic() - start, rusage.ru_maxrss / 1024.0, len(stops))


# One child process runs many invocations of ``cli.main.main`` (imports paid
# once): sys.stdout/sys.stderr are captured per invocation, an exception escaping
# main() is printed as the traceback a user would see, and SIGALRM bounds each case.
_BATCH_CHILD = r"""
import io, json, signal, sys, time, traceback
from cli.main import main
cases, timeout = json.load(sys.stdin), float(sys.argv[1])
real_out = sys.stdout
def alarm(signum, frame):
    raise TimeoutError("__batch_case_timeout__")
signal.signal(signal.SIGALRM, alarm)
results = []
for argv in cases:
    out, err = io.StringIO(), io.StringIO()
    sys.stdout, sys.stderr = out, err
    start, rc, hung = time.monotonic(), None, False
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except TimeoutError as exc:
        if "__batch_case_timeout__" not in str(exc):
            traceback.print_exc()
            rc = 1
        else:
            hung = True
    except BaseException:
        traceback.print_exc()
        rc = 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        sys.stdout, sys.stderr = real_out, sys.__stderr__
    results.append({"rc": None if hung else int(rc or 0), "stdout": out.getvalue(), "stderr": err.getvalue(),
                    "wall_s": time.monotonic() - start})
real_out.write(json.dumps(results))
"""


def run_cli_batch(argvs, *, timeout=CLI_TIMEOUT_S, workers=2, cwd=None) -> list[CliRun]:
    """Run many ``mavtune`` invocations in ``workers`` child processes; results in order.

    ``maxrss_mb`` is NaN (a batch child's peak is not one case's): use :func:`run_cli`
    for memory measurements and for anything that must start from a fresh process.
    """
    argvs = [list(map(str, a)) for a in argvs]
    chunks = [list(range(i, len(argvs), workers)) for i in range(workers)]
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")

    def run_chunk(indices):
        if not indices:
            return []
        proc = subprocess.run([sys.executable, "-c", _BATCH_CHILD, str(timeout)], input=json.dumps([argvs[i] for i in indices]),
                              capture_output=True, text=True, cwd=cwd or ROOT, env=env,
                              timeout=timeout * len(indices) + 60)
        if proc.returncode != 0:
            raise RuntimeError(f"batch child failed ({proc.returncode}): {proc.stderr[-2000:]}")
        return json.loads(proc.stdout)

    out: list = [None] * len(argvs)
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        for indices, results in zip(chunks, pool.map(run_chunk, chunks)):
            for i, r in zip(indices, results):
                out[i] = CliRun(argvs[i], r["rc"], r["stdout"], r["stderr"], r["wall_s"], float("nan"))
    return out


def one_line_error_problems(run: CliRun) -> list[str]:
    """What is wrong with a run that should have failed cleanly (empty list: it did).

    Clean failure: non-zero exit (not a signal), nothing on stdout, no traceback,
    and the error is exactly one stderr line, the last one, ``<prog>: error: ...``.
    Progress lines before it are allowed (docs/architecture.md: progress goes to stderr); an
    ``internal error`` (an exception the code did not check for) is not clean.
    """
    problems = []
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    if run.hung:
        problems.append(f"hung (killed after {CLI_TIMEOUT_S:g} s)")
    elif run.returncode == 0:
        problems.append("exit code 0")
    elif run.returncode < 0:
        problems.append(f"killed by signal {-run.returncode}")
    if "Traceback" in run.stderr or "Traceback" in run.stdout:
        problems.append("traceback")
    errors = [ln for ln in lines if ": error:" in ln or ": internal error:" in ln]
    if len(errors) != 1:
        problems.append(f"{len(errors)} error lines instead of 1")
    elif lines[-1] != errors[0]:
        problems.append("the error is not the last stderr line")
    if "internal error" in run.stderr:
        problems.append("an unexpected exception (internal error), not a checked one")
    if run.stdout.strip():
        problems.append("output on stdout")
    return problems


