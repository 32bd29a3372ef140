"""A real ground station: MAVProxy (headless, driven with pexpect) connects to the SITL,
downloads the parameters (after the MAVFTP NAK), shows, sets and re-reads one.

MAVProxy is installed without its GUI dependencies:
``pip install --no-deps 'MAVProxy==1.8.75'`` (README test command).
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

from sitl.process import SitlProcess

pexpect = pytest.importorskip("pexpect")


def _mavproxy() -> str | None:
    here = Path(sys.executable).parent / "mavproxy.py"
    return str(here) if here.exists() else shutil.which("mavproxy.py")


MAVPROXY = _mavproxy()
# The headless console modules: the default list would also load GUI-side ones.
MODULES = "param,ftp,cmdlong,arm,signing"


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not installed (pip install --no-deps 'MAVProxy==1.8.75')")
@pytest.mark.timeout(120)
def test_mavproxy_lists_and_sets_a_parameter(tmp_path):
    with SitlProcess(["--speed", "1", "--no-log"]) as sim:
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
        child = pexpect.spawn(
            sys.executable,
            [MAVPROXY, f"--master=udpout:127.0.0.1:{sim.port}", "--mav20", f"--default-modules={MODULES}", f"--state-basedir={tmp_path}"],
            cwd=str(tmp_path),
            env=env,
            encoding="utf-8",
            timeout=30,
        )
        try:
            child.expect("Detected vehicle 1:1", timeout=30)
            child.expect("Received 24 parameters", timeout=30)
            child.sendline("param show HOV_RLL_KP")
            child.expect(r"HOV_RLL_KP\s+30\.0", timeout=10)
            child.sendline("param set HOV_RLL_KP 42")
            child.sendline("param fetch HOV_RLL_KP")
            child.expect(r"HOV_RLL_KP = 42\.0", timeout=10)
            # out of bounds: MAVProxy sees the refusal in the echoed value
            child.sendline("param set HOV_RLL_KP 5000")
            child.expect(r"Failed to set HOV_RLL_KP to 5000 \(invalid returned value 42\.0\)", timeout=10)
            child.sendline("arm throttle")
            child.expect("ARMED", timeout=10)
        finally:
            child.terminate(force=True)
        assert sim.stop() == 0
        assert '"ftp_naks": 0' not in sim.stderr_text  # MAVProxy tried MAVFTP first and got the NAK
        assert (tmp_path / "mav.parm").read_text().count("HOV_") == 24


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not installed (pip install --no-deps 'MAVProxy==1.8.75')")
@pytest.mark.timeout(120)
def test_mavproxy_lists_and_downloads_the_on_board_log(tmp_path):
    """MAVProxy's own log module (LOG_REQUEST_LIST / LOG_REQUEST_DATA) against the SITL's log service."""
    logs = tmp_path / "onboard"
    with SitlProcess(["--speed", "1", "--log-dir", str(logs)]) as sim:
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
        child = pexpect.spawn(
            sys.executable,
            [MAVPROXY, f"--master=udpout:127.0.0.1:{sim.port}", "--mav20", f"--default-modules={MODULES},log",
             f"--state-basedir={tmp_path}"],
            cwd=str(tmp_path), env=env, encoding="utf-8", timeout=30,
        )
        try:
            child.expect("Received 24 parameters", timeout=30)
            child.sendline("log list")
            child.expect(r"Log 1\s+numLogs 1 lastLog 1 size (\d+)", timeout=10)
            size = int(child.match.group(1))
            child.sendline(f"log download 1 {tmp_path / 'dl.mcap'}")
            child.expect(r"Finished downloading \S+ \((\d+) bytes", timeout=30)
            got = int(child.match.group(1))
        finally:
            child.terminate(force=True)
        assert sim.stop() == 0
    data = (tmp_path / "dl.mcap").read_bytes()
    assert got == len(data) >= size > 0  # the log grew between the list and the download
    assert Path(sim.log).read_bytes()[: len(data)] == data  # byte for byte what the vehicle wrote
