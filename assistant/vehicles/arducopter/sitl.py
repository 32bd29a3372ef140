"""Start ArduPilot's ArduCopter SITL firmware (a third-party peer) as a process on loopback.

The firmware is not part of mavtune: it is found at run time, in ``$MAVTUNE_ARDUCOPTER``
or beside the repository (``<repo>/../shared/peers/arducopter``), as a directory with a
``start`` script (``start RUNDIR BASE_PORT SPEEDUP [options]``) and the ``arducopter``
binary. It listens on TCP ``BASE_PORT`` (and +2, +3) and waits for a client there before
it boots; it exits when its parent exits.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from assistant.simproc import stop_process

__all__ = ["ArduCopterSitl", "SitlNotFound", "find_arducopter", "free_base_port"]

ENV = "MAVTUNE_ARDUCOPTER"


class SitlNotFound(FileNotFoundError):
    """No ArduCopter SITL build where it was looked for (the message says where)."""


def find_arducopter(path: str | Path | None = None) -> Path:
    """The directory holding the ArduCopter SITL ``start`` script.

    Parameters
    ----------
    path : str or Path or None, optional
        Explicit directory; ``None`` tries ``$MAVTUNE_ARDUCOPTER``, then
        ``<repo>/../shared/peers/arducopter``. Default ``None``.

    Raises
    ------
    SitlNotFound
        Nothing usable there.
    """
    repo = Path(__file__).resolve().parents[3]
    candidates = [Path(path)] if path is not None else (
        [Path(os.environ[ENV])] if os.environ.get(ENV) else [repo.parent / "shared" / "peers" / "arducopter"])
    for cand in candidates:
        if (cand / "start").is_file() and os.access(cand / "start", os.X_OK):
            return cand.resolve()
    raise SitlNotFound(f"no ArduCopter SITL (a directory with an executable 'start') at "
                       f"{', '.join(str(c) for c in candidates)}; set ${ENV} to your build")


def free_base_port(tries: int = 50) -> int:
    """A TCP port P with P, P+2 and P+3 free on 127.0.0.1 (the firmware's SERIAL0..2)."""
    for _ in range(tries):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + 3 > 65535:
            continue
        ok = True
        for port in (base, base + 2, base + 3):
            with socket.socket() as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise OSError(f"no free base port with +2 and +3 free after {tries} tries")


class ArduCopterSitl:
    """Context manager around the firmware's ``start`` script.

    Parameters
    ----------
    speedup : float, optional
        Simulated seconds per wall second. Default 10.
    peer : str or Path or None, optional
        The firmware directory (see :func:`find_arducopter`). Default ``None``.
    run_dir : str or Path or None, optional
        Working directory (eeprom, logs/); ``None`` makes a temporary one. Default ``None``.
    extra_args : sequence of str, optional
        More ``arducopter`` options.

    Attributes
    ----------
    port : int
        TCP port of SERIAL0; connect with :attr:`connect_url`.
    """

    def __init__(self, speedup: float = 10.0, *, peer: str | Path | None = None, run_dir: str | Path | None = None,
                 extra_args: Sequence[str] = ()) -> None:
        if not (isinstance(speedup, (int, float)) and 0 < speedup <= 100):
            raise ValueError(f"speedup must be in (0, 100], got {speedup!r}")
        self.speedup = float(speedup)
        self.peer = find_arducopter(peer)
        self._tmp: Any = None
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.extra_args = list(extra_args)
        self.port = 0
        self.proc: subprocess.Popen | None = None
        self._out: Any = None

    @property
    def connect_url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    @property
    def log_dir(self) -> Path:
        """Where the firmware writes its DataFlash logs."""
        assert self.run_dir is not None
        return self.run_dir / "logs"

    def __enter__(self) -> ArduCopterSitl:
        if self.run_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="mavtune-arducopter-")
            self.run_dir = Path(self._tmp.name)
        self.port = free_base_port()
        self._out = tempfile.TemporaryFile()  # nobody reads a pipe: a full one would stall the firmware
        self.proc = subprocess.Popen([str(self.peer / "start"), str(self.run_dir), str(self.port), f"{self.speedup:g}",
                                      *self.extra_args], stdout=self._out, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        self.wait_listening(10.0)
        return self

    def wait_listening(self, timeout: float) -> None:
        """Wait until SERIAL0 accepts connections (the firmware boots on the first one)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"arducopter exited with {self.proc.returncode}: {self.output()[-500:]}")
            # a probe connection would itself start the boot: look at the listen table instead
            if _listening(self.port):
                return
            time.sleep(0.05)
        raise TimeoutError(f"arducopter not listening on 127.0.0.1:{self.port} within {timeout:g} s")

    def output(self) -> str:
        if self._out is None:
            return ""
        self._out.seek(0)
        return self._out.read().decode("utf-8", errors="replace")

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM by pid, wait, then SIGKILL (idempotent); returns the exit code."""
        proc = self.proc
        code = stop_process(proc, signal.SIGTERM, timeout) if proc is not None else None
        if self._out is not None:
            self._out.close()
            self._out = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        return code

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _listening(port: int) -> bool:
    """Whether a TCP socket listens on ``port`` (from /proc/net/tcp; Linux, as the firmware build is)."""
    want = f":{port:04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 3 and fields[1].endswith(want) and fields[3] == "0A":  # 0A = LISTEN
                return True
    return False
