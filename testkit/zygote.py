"""``mavtune`` runs as child processes forked from one pre-imported Python process (tests only).

Every ``python -m cli ...`` a test starts pays ~2.7 s of CPU importing python-control, cvxpy, SciPy and
matplotlib before it does anything; the suite starts dozens. Here one *zygote* process per test process
imports them once and forks a child per run. The child is still a process of its own: its own pid,
stdin/stdout/stderr pipes, exit status, signals (SIGINT is Python's KeyboardInterrupt, as in a fresh
interpreter), cwd and environment, talking to the vehicle over the network like any run. Only the
interpreter start-up is shared. Use a fresh ``[sys.executable, "-m", "cli"]`` process where start-up is
what is tested (bench/speed.py's timings, one test per command module).

The zygote answers on a ``SOCK_SEQPACKET`` socket pair: a request is one JSON packet with the child's
three standard file descriptors attached (SCM_RIGHTS); it replies with the child's pid, and when it reaps
a child (it is the parent), with its wait status and resource usage.
"""

from __future__ import annotations

import atexit
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# What `mavtune tune/analyze/design/identify/fleet` import before their first line of work.
PRELOAD = ("cli.main", "cli.cmd_tune", "cli.cmd_analyze", "control", "cvxpy", "scipy.optimize", "scipy.signal",
           "scipy.stats", "matplotlib.pyplot", "pymavlink.mavutil", "identification", "identification.fit", "tuning",
           "tuning.design", "assistant.session", "assistant.report", "assistant.pipeline")

_SERVER = r"""
import io, json, os, select, signal, socket, sys, threading, traceback
sys.path = [p if p else os.getcwd() for p in sys.path]  # a child's chdir must not move '' under later imports
os.environ.setdefault("MPLBACKEND", "Agg")
import importlib
for name in json.loads(sys.argv[2]):
    importlib.import_module(name)
from cli.main import main
sock = socket.socket(fileno=int(sys.argv[1]))

def child(req, fds):
    code = 1
    try:
        sock.close()
        for target, fd in zip((0, 1, 2), fds):
            os.dup2(fd, target)
            os.close(fd)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for sig in (signal.SIGTERM, signal.SIGCHLD):  # SIGPIPE stays ignored, as Python starts it
            signal.signal(sig, signal.SIG_DFL)
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        unbuffered = bool(os.environ.get("PYTHONUNBUFFERED"))
        sys.stdin = io.TextIOWrapper(io.FileIO(0, "r", closefd=False), encoding="utf-8")
        sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), encoding="utf-8",
                                      line_buffering=unbuffered, write_through=unbuffered)
        sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), encoding="utf-8", errors="backslashreplace",
                                      line_buffering=True)
        sys.argv = ["mavtune", *req["argv"]]
        try:
            code = main(req["argv"])
        except SystemExit as exc:
            code = exc.code
        except KeyboardInterrupt:  # as a fresh interpreter dies of an uncaught ^C: traceback, then by SIGINT
            traceback.print_exc()
            code = -signal.SIGINT
        except BaseException:
            traceback.print_exc()
            code = 1
        if code is None:
            code = 0
        elif not isinstance(code, int):
            print(code, file=sys.stderr)
            code = 1
        threading._shutdown()  # like interpreter exit: wait for non-daemon threads
        import atexit
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        if code == -signal.SIGINT:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        os._exit(code & 0xFF)

while True:
    ready, _, _ = select.select([sock], [], [], 0.02)
    if ready:
        msg, fds, _, _ = socket.recv_fds(sock, 1 << 20, 3)
        if not msg:
            break
        req = json.loads(msg)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            child(req, fds)
        for fd in fds:
            os.close(fd)
        sock.send(json.dumps({"id": req["id"], "pid": pid}).encode())
    while True:
        try:
            pid, status, ru = os.wait4(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            break
        sock.send(json.dumps({"pid": pid, "status": status, "maxrss_kb": ru.ru_maxrss,
                              "cpu_s": ru.ru_utime + ru.ru_stime}).encode())
"""


class Zygote:
    """One pre-imported Python process that forks ``mavtune`` runs (see the module's docstring)."""

    def __init__(self, preload=PRELOAD) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._sock = ours
        import tempfile

        self.log = Path(tempfile.gettempdir()) / f"mavtune-zygote-{os.getpid()}.log"  # its own errors, if any
        with open(self.log, "wb") as log:
            self._proc = subprocess.Popen([sys.executable, "-c", _SERVER, str(theirs.fileno()),
                                           json.dumps(list(preload))], pass_fds=[theirs.fileno()], cwd=ROOT,
                                          stdin=subprocess.DEVNULL, stdout=log, stderr=log)
        theirs.close()
        self._lock = threading.Lock()
        self._next_id = 0
        self._started: dict[int, dict] = {}
        self._exited: dict[int, dict] = {}
        self._cond = threading.Condition(self._lock)
        self.children_cpu_s = 0.0  # CPU time of every child reaped so far (for the suite's CPU account)
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                msg = self._sock.recv(1 << 16)
            except OSError:
                msg = b""
            with self._cond:
                if not msg:
                    self._started[-1] = {"closed": True}
                    self._cond.notify_all()
                    return
                m = json.loads(msg)
                if "id" in m:
                    self._started[m["id"]] = m
                    self._exited.pop(m["pid"], None)  # an unwaited earlier child's, under a reused pid
                else:
                    self._exited[m["pid"]] = m
                    self.children_cpu_s += m["cpu_s"]
                self._cond.notify_all()

    def _wait_for(self, table: dict, key: int, timeout: float | None) -> dict | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while key not in table:
                if -1 in self._started:
                    raise RuntimeError(f"the zygote process exited: {self.log.read_text(errors='replace')[-2000:]}")
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left if left is not None else 1.0)
            return table.pop(key)

    def spawn(self, argv: list[str], *, stdin: int, stdout: int, stderr: int, cwd, env: dict | None) -> int:
        """Fork a child running ``mavtune argv`` with these descriptors; returns its pid."""
        with self._lock:
            self._next_id += 1
            rid = self._next_id
        req = {"id": rid, "argv": [str(a) for a in argv], "cwd": str(cwd or ROOT),
               "env": dict(os.environ) if env is None else env}  # as a child of this process would inherit
        socket.send_fds(self._sock, [json.dumps(req).encode()], [stdin, stdout, stderr])
        started = self._wait_for(self._started, rid, 120.0)
        if started is None:
            raise RuntimeError("the zygote did not start the run within 120 s")
        return int(started["pid"])

    def exit_status(self, pid: int, timeout: float | None) -> dict | None:
        """The reaped child's ``status``, ``maxrss_kb``, ``cpu_s``, or None on timeout."""
        return self._wait_for(self._exited, pid, timeout)

    def close(self) -> None:
        self._sock.close()
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


_ZYGOTE: list[Zygote] = []  # one per test process, started on first use
_ZYGOTE_LOCK = threading.Lock()


def children_cpu_s() -> float:
    """CPU time of the zygote's reaped children in this process (0 when none was started)."""
    return _ZYGOTE[0].children_cpu_s if _ZYGOTE else 0.0


def zygote() -> Zygote:
    with _ZYGOTE_LOCK:
        if not _ZYGOTE:
            _ZYGOTE.append(Zygote())
            atexit.register(_ZYGOTE[0].close)
        return _ZYGOTE[0]


class CliProcess:
    """A ``mavtune`` child forked by the zygote, with a :class:`subprocess.Popen`-like interface."""

    def __init__(self, args, *, cwd=None, env: dict | None = None, stdin_pipe: bool = False, text: bool = True) -> None:
        self.args = [str(a) for a in args]
        self.returncode: int | None = None
        self.maxrss_mb = float("nan")
        self.cpu_s = float("nan")
        fds = [os.pipe() for _ in range(3)] if stdin_pipe else [None, os.pipe(), os.pipe()]
        devnull = os.open(os.devnull, os.O_RDONLY) if not stdin_pipe else None
        child_ends = [devnull if fds[0] is None else fds[0][0], fds[1][1], fds[2][1]]
        try:
            self.pid = zygote().spawn(self.args, stdin=child_ends[0], stdout=child_ends[1], stderr=child_ends[2],
                                      cwd=cwd, env=env)
        finally:
            for fd in child_ends:
                os.close(fd)
        mode = "" if text else "b"
        self.stdin = os.fdopen(fds[0][1], "w" + mode) if stdin_pipe else None
        self.stdout = os.fdopen(fds[1][0], "r" + mode)
        self.stderr = os.fdopen(fds[2][0], "r" + mode)

    def poll(self) -> int | None:
        return self.wait(0.0) if self.returncode is None else self.returncode

    def wait(self, timeout: float | None = None) -> int | None:
        """The exit code (negative: the signal), as Popen.wait; raises TimeoutExpired like it."""
        if self.returncode is None:
            done = zygote().exit_status(self.pid, timeout)
            if done is None:
                if timeout == 0.0:
                    return None
                raise subprocess.TimeoutExpired(self.args, timeout)
            self.returncode = os.waitstatus_to_exitcode(done["status"])
            self.maxrss_mb = done["maxrss_kb"] / 1024.0
            self.cpu_s = done["cpu_s"]
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:  # a reaped pid may be another process's
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, input: Any = None, timeout: float | None = None) -> tuple[Any, Any]:
        """Write ``input``, read stdout and stderr to their end, wait; TimeoutExpired as Popen's."""
        chunks: dict[str, list] = {"out": [], "err": []}
        readers = [threading.Thread(target=lambda s=s, k=k: chunks[k].append(s.read()), daemon=True)
                   for s, k in ((self.stdout, "out"), (self.stderr, "err"))]
        for r in readers:
            r.start()
        if self.stdin is not None:
            if input:
                self.stdin.write(input)
            self.stdin.close()
        self.wait(timeout)
        for r in readers:
            r.join(10.0)
        empty = "" if "b" not in self.stdout.mode else b""
        return empty.join(chunks["out"]), empty.join(chunks["err"])

    def __enter__(self) -> CliProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.returncode is None:
            self.kill()
            self.wait(30.0)
        for f in (self.stdin, self.stdout, self.stderr):
            if f is not None:
                f.close()


def run(args, *, timeout: float | None = None, cwd=None, env: dict | None = None, input: str | None = None,
        check: bool = False) -> subprocess.CompletedProcess:
    """``mavtune *args`` as :func:`subprocess.run` would run ``python -m cli *args`` with capture_output and text."""
    with CliProcess(args, cwd=cwd, env=env, stdin_pipe=input is not None) as proc:
        try:
            out, err = proc.communicate(input, timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30.0)
            raise
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    if check:
        done.check_returncode()
    return done
