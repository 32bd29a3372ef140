"""Start the bundled simulator as a separate process (``python -m sitl``) and stop it cleanly.

The assistant reaches the simulator only over MAVLink: this module knows its
command line and its ready line (docs/interfaces.md §3), nothing else.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

__all__ = ["SimulatorProcess", "SimulatorError"]


def stop_process(proc: subprocess.Popen, sig: int, timeout: float = 5.0) -> int | None:
    """Send ``sig`` to a running ``proc`` by pid, wait ``timeout`` s, then kill it; returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)
    return proc.returncode


class SimulatorError(RuntimeError):
    """The simulator did not start or stop as expected."""


class SimulatorProcess:
    """Context manager around ``python -m sitl --link udpin:127.0.0.1:0 ...``.

    Parameters
    ----------
    speed : str, optional
        ``--speed`` value (``1``, ``K`` or ``max``). Default ``"10"``.
    log_dir : str or Path or None, optional
        The simulator's on-board log directory; ``None`` passes ``--no-log``. Default ``None``.
    extra_args : sequence of str, optional
        More arguments (``--seed``, ``--signing-key``...).
    ready_timeout : float, optional
        Wall seconds to wait for the ready line. Default 15.

    Attributes
    ----------
    links : list of str
        The bound links from the ready line (``udpin:127.0.0.1:PORT``).
    log : str or None
        The simulator's log file, if any.
    """

    def __init__(self, speed: str = "10", *, log_dir: str | Path | None = None, extra_args: Sequence[str] = (),
                 ready_timeout: float = 15.0) -> None:
        self.args = ["--link", "udpin:127.0.0.1:0", "--speed", str(speed)]
        self.args += ["--log-dir", str(log_dir)] if log_dir is not None else ["--no-log"]
        self.args += list(extra_args)
        self.ready_timeout = ready_timeout
        self.proc: subprocess.Popen | None = None
        self.links: list[str] = []
        self.log: str | None = None
        self.exit_code: int | None = None
        self._stderr: Any = None

    @property
    def connect_url(self) -> str:
        """The URL the assistant connects to (``udpout:`` to the simulator's ``udpin:``)."""
        host_port = self.links[0].split(":", 1)[1]
        return f"udpout:{host_port}"

    def __enter__(self) -> "SimulatorProcess":
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._stderr = tempfile.TemporaryFile()  # a pipe nobody reads could stall the simulator
        self.proc = subprocess.Popen([sys.executable, "-m", "sitl", *self.args], stdout=subprocess.PIPE,
                                     stderr=self._stderr, stdin=subprocess.DEVNULL, env=env)
        deadline = time.monotonic() + self.ready_timeout
        line = b""
        with selectors.DefaultSelector() as sel:
            assert self.proc.stdout is not None  # stdout=PIPE
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while not line.endswith(b"\n"):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.proc.poll() is not None:
                    err = self._stop()
                    raise SimulatorError(f"simulator did not start: {err.strip().splitlines()[-1:] or 'no ready line'}")
                if sel.select(remaining):
                    chunk = os.read(self.proc.stdout.fileno(), 4096)
                    if chunk:
                        line += chunk
        try:
            ready = json.loads(line.decode())
            self.links = list(ready["links"])
            self.log = ready.get("log")
        except (ValueError, KeyError, TypeError) as exc:
            self._stop()
            raise SimulatorError(f"simulator ready line not understood: {line[:200]!r} ({exc})") from None
        if not self.links:
            self._stop()
            raise SimulatorError("simulator reported no links")
        return self

    def _stop(self, timeout: float = 5.0) -> str:
        """SIGINT, wait, then kill; returns the simulator's stderr."""
        proc = self.proc
        if proc is not None:
            stop_process(proc, signal.SIGINT, timeout)
            self.exit_code = proc.returncode
            if proc.stdout is not None:
                proc.stdout.close()
        text = ""
        if self._stderr is not None:
            self._stderr.seek(0)
            text = self._stderr.read().decode("utf-8", errors="replace")
            self._stderr.close()
            self._stderr = None
        return text

    def stop(self) -> int | None:
        """Stop the simulator cleanly (idempotent); returns its exit code."""
        self._stop()
        return self.exit_code

    def __exit__(self, *exc: Any) -> None:
        self.stop()
