"""Start the PX4 firmware with its built-in simulator SIH (a third-party peer) as a process on loopback.

The firmware is not part of mavtune: it is found at run time, in ``$MAVTUNE_PX4`` or beside
the repository (``<repo>/../shared/peers/px4``), as a directory with a ``start`` script
(``start RUNDIR INSTANCE SPEED_FACTOR``) and the ``px4`` binary. An instance N (0..9) is
machine-global (server lock ``/tmp/px4_lock-N``): a free one is chosen at run time. The GCS
link of instance N binds UDP ``18570+N`` and answers only the first address that sends to it,
so connect with ``udpout:127.0.0.1:18570+N`` (:class:`assistant.link.Link` sends a HEARTBEAT
first). Parameters given as ``params`` are set at boot (``PX4_PARAM_<NAME>``).
"""

from __future__ import annotations

import fcntl
import math
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from assistant.simproc import stop_process

__all__ = ["Px4Peer", "Px4NotFound", "Px4PeerError", "find_px4", "free_instance", "BOOT_PARAMS", "GCS_PORT_BASE"]

ENV = "MAVTUNE_PX4"
GCS_PORT_BASE = 18570
INSTANCES = range(10)
# High-rate rate-loop logging (bit 3 system identification + bit 4 high rate; the logger reads it at boot),
# logging from arming to disarm, take-off to 10 m.
BOOT_PARAMS: dict[str, float] = {"SDLOG_PROFILE": 24, "SDLOG_MODE": 0, "MIS_TAKEOFF_ALT": 10.0}
_BUSY_TEXT = "already running"


class Px4NotFound(FileNotFoundError):
    """No PX4 SITL build where it was looked for (the message says where)."""


class Px4PeerError(RuntimeError):
    """The PX4 process did not start (or exited early)."""


def find_px4(path: str | Path | None = None) -> Path:
    """The directory holding the PX4 SIH ``start`` script.

    Parameters
    ----------
    path : str or Path or None, optional
        Explicit directory; ``None`` tries ``$MAVTUNE_PX4``, then ``<repo>/../shared/peers/px4``.
        Default ``None``.

    Raises
    ------
    Px4NotFound
        Nothing usable there.
    """
    repo = Path(__file__).resolve().parents[3]
    candidates = [Path(path)] if path is not None else (
        [Path(os.environ[ENV])] if os.environ.get(ENV) else [repo.parent / "shared" / "peers" / "px4"])
    for cand in candidates:
        if (cand / "start").is_file() and os.access(cand / "start", os.X_OK) and (cand / "px4").is_file():
            return cand.resolve()
    raise Px4NotFound(f"no PX4 SITL (a directory with an executable 'start' and 'px4') at "
                      f"{', '.join(str(c) for c in candidates)}; set ${ENV} to your build")


def _instance_free(n: int) -> bool:
    """Whether PX4's server lock of instance ``n`` is free (an fcntl lock: a stale file is free)."""
    path = Path(f"/tmp/px4_lock-{n}")
    if not path.exists():
        return True
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False  # another user's lock file: that instance is not ours to use
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return True
    finally:
        os.close(fd)


def free_instance(skip: set[int] | None = None) -> int:
    """The first PX4 instance number 0..9 whose server lock is free (``skip``: numbers not to try).

    Raises
    ------
    Px4PeerError
        All ten are in use.
    """
    for n in INSTANCES:
        if (skip is None or n not in skip) and _instance_free(n):
            return n
    raise Px4PeerError("every PX4 instance 0..9 is in use on this machine (/tmp/px4_lock-N held)")


def _udp_bound(port: int) -> bool:
    """Whether a UDP socket is bound to ``port`` (from /proc/net/udp; Linux, as the firmware build is)."""
    want = f":{port:04X}"
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        if any(len(f := line.split()) > 1 and f[1].endswith(want) for line in lines):
            return True
    return False


class Px4Peer:
    """Context manager around the peer's ``start`` script: one PX4 SIH process.

    Parameters
    ----------
    speed : float, optional
        ``SPEED_FACTOR``: simulated seconds per wall second (lockstep). Default 1.
    peer : str or Path or None, optional
        The firmware directory (see :func:`find_px4`). Default ``None``.
    run_dir : str or Path or None, optional
        ``RUNDIR`` (``rootfs/log/`` holds the ULogs); ``None`` makes a temporary one. Default ``None``.
    params : mapping of str to float or None, optional
        Parameters set at boot (``PX4_PARAM_<NAME>``). Default ``None``: :data:`BOOT_PARAMS`.
    instance : int or None, optional
        PX4 instance 0..9; ``None`` picks a free one. Default ``None``.
    ready_timeout : float, optional
        Wall seconds for the GCS port to be bound. Default 30.

    Attributes
    ----------
    instance : int
        The instance running (its MAV_SYS_ID is ``instance + 1``).
    proc : subprocess.Popen or None
        px4's process (``start`` execs it: the pid is px4's).
    """

    def __init__(self, speed: float = 1.0, *, peer: str | Path | None = None, run_dir: str | Path | None = None,
                 params: Mapping[str, float] | None = None, instance: int | None = None,
                 ready_timeout: float = 30.0) -> None:
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and 0 < speed <= 20):
            raise ValueError(f"speed must be in (0, 20], got {speed!r}")
        if instance is not None and instance not in INSTANCES:
            raise ValueError(f"instance must be 0..9 or None, got {instance!r}")
        if ready_timeout <= 0:
            raise ValueError(f"ready_timeout must be > 0 s, got {ready_timeout!r}")
        self.speed = float(speed)
        self.peer = find_px4(peer)
        self.params = dict(BOOT_PARAMS if params is None else params)
        for name in self.params:
            if not name or not name.replace("_", "").isalnum() or len(name) > 16:
                raise ValueError(f"params: {name!r} is not a PX4 parameter name")
        self._want_instance = instance
        self.ready_timeout = float(ready_timeout)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self._tmp: Any = None
        self.instance = -1
        self.proc: subprocess.Popen | None = None
        self._out: Any = None

    @property
    def system_id(self) -> int:
        return self.instance + 1

    @property
    def connect_url(self) -> str:
        """``udpout:127.0.0.1:<18570+N>``: PX4 answers the first sender of this port only."""
        return f"udpout:127.0.0.1:{GCS_PORT_BASE + self.instance}"

    @property
    def log_dir(self) -> Path:
        """Where PX4 writes its ULogs (``<date>/<time>.ulg``)."""
        assert self.run_dir is not None
        return self.run_dir / "rootfs" / "log"

    def logs(self) -> list[Path]:
        """The ULog files written so far, oldest first."""
        return sorted(self.log_dir.glob("*/*.ulg")) if self.run_dir is not None else []

    def __enter__(self) -> Px4Peer:
        if self.run_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="mavtune-px4-")
            self.run_dir = Path(self._tmp.name)
        tried: set[int] = set()
        try:
            while True:
                n = self._want_instance if self._want_instance is not None else free_instance(tried)
                tried.add(n)
                if self._start(n):
                    return self
                if self._want_instance is not None:
                    raise Px4PeerError(f"PX4 instance {n} is already running on this machine")
        except BaseException:
            self.stop()
            raise

    def _start(self, n: int) -> bool:
        """Start instance ``n`` and wait for its GCS port; False when that instance is taken."""
        env = dict(os.environ)
        env.update({f"PX4_PARAM_{k}": f"{v:g}" for k, v in self.params.items()})
        self._out = tempfile.TemporaryFile()  # nobody reads a pipe: a full one would stall px4
        self.instance = n
        self.proc = subprocess.Popen([str(self.peer / "start"), str(self.run_dir), str(n), f"{self.speed:g}"],
                                     stdout=self._out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        deadline = time.monotonic() + self.ready_timeout
        port = GCS_PORT_BASE + n
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                text = self.output()
                self._close_output()
                if _BUSY_TEXT in text:
                    return False
                raise Px4PeerError(f"px4 exited with {self.proc.returncode}: {text[-500:]}")
            if _udp_bound(port) and "Startup script returned successfully" in self.output():
                return True
            time.sleep(0.05)
        raise Px4PeerError(f"px4 instance {n}: GCS port {port} not bound within {self.ready_timeout:g} s")

    def output(self) -> str:
        """PX4's console so far."""
        if self._out is None:
            return ""
        self._out.seek(0)
        return self._out.read().decode("utf-8", errors="replace")

    def _close_output(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM by pid, wait, then SIGKILL (idempotent); removes a temporary RUNDIR. Returns the exit code."""
        code = stop_process(self.proc, signal.SIGTERM, timeout) if self.proc is not None else None
        self._close_output()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        return code

    def __exit__(self, *exc: object) -> None:
        self.stop()
