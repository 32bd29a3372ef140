"""Start the SITL as a separate process and wait for its ready line (for tests, demos, benchmarks).

Example
-------
>>> with SitlProcess(["--speed", "max", "--no-log"]) as sim:   # doctest: +SKIP
...     print(sim.links)          # ['udpin:127.0.0.1:40123']
"""

from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import tempfile
import time


class SitlProcess:
    """A running ``python -m sitl``; ``links`` and ``log`` come from its ready line.

    Parameters
    ----------
    args : list of str
        Extra command-line arguments; ``--link udpin:127.0.0.1:0`` is added when
        no ``--link`` is given.
    ready_timeout : float
        Seconds to wait for the ready line. Default 10.
    cwd : str or None
        Working directory of the process (its default log dir is ``logs/`` there).
    """

    def __init__(self, args=(), ready_timeout: float = 10.0, cwd=None):
        args = list(args)
        if "--link" not in args:
            args = ["--link", "udpin:127.0.0.1:0", *args]
        self.args = args
        self.ready_timeout = ready_timeout
        self.cwd = cwd
        self.proc: subprocess.Popen[bytes] | None = None
        self.links: list[str] = []
        self.log = None
        self.stderr_text = ""

    @property
    def port(self) -> int:
        """Port of the first link."""
        return int(self.links[0].rsplit(":", 1)[1])

    def __enter__(self):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # stderr to a file: a pipe nobody reads could fill up and stall the simulator.
        self._stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", *self.args],
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            cwd=self.cwd,
            env=env,
        )
        deadline = time.monotonic() + self.ready_timeout
        line = b""
        with selectors.DefaultSelector() as sel:
            assert self.proc.stdout is not None  # stdout=PIPE
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while not line.endswith(b"\n"):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.proc.poll() is not None:
                    err = self._finish()
                    raise TimeoutError(f"sitl did not print its ready line: {err.strip()[-500:]}")
                if sel.select(remaining):
                    chunk = os.read(self.proc.stdout.fileno(), 4096)
                    if not chunk:
                        continue
                    line += chunk
        ready = json.loads(line.decode())
        self.links = ready["links"]
        self.log = ready["log"]
        return self

    def _finish(self, timeout: float = 10.0) -> str:
        assert self.proc is not None  # only called once __enter__ started it
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
        self._stderr.seek(0)
        self.stderr_text = self._stderr.read().decode(errors="replace")
        self._stderr.close()
        return self.stderr_text

    def stop(self) -> int:
        """SIGTERM, wait, return the exit code (stderr kept in ``stderr_text``)."""
        self._finish()
        assert self.proc is not None
        return self.proc.returncode

    def __exit__(self, *exc):
        if self.proc is not None and self.proc.returncode is None:
            self.stop()
        return False
