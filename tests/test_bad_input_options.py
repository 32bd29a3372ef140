"""Wrong option values for every command: one-line error on stderr, non-zero exit, no traceback, no hang.

All cases run as real subprocesses (``python -m assistant.cli ...``), two at a
time (the machine has two cores), with a timeout; each parametrized test then
checks one case. A command that is not registered yet is skipped.
"""

from __future__ import annotations

import concurrent.futures
import json
from pathlib import Path

import pytest

from faultproxy import free_udp_port
from test_bad_input_files import command_available, hover_step_data, one_line_error_problems, run_cli, write_csv

MODEL = ["--num", "0.1", "--den", "1", "0", "0", "--delay", "0.12"]  # paper Section VI hover axis
PID = "Kp=113.7,Ti=1.84,Td=0.32,beta=0,gamma=0,N=0.1"  # paper Table 3, LQR synth.


def _cases(tmp: Path):
    """(id, command, args). ``{good_csv}`` etc. are filled in with files made in ``tmp``."""
    key = tmp / "empty.key"
    key.write_bytes(b"")
    dead_port = free_udp_port()  # nobody listens there: a tune must time out cleanly
    return [
        # design
        ("design-num-not-number", "design", ["--num", "abc", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3"]),
        ("design-num-nan", "design", ["--num", "nan", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3"]),
        ("design-den-leading-zero", "design", ["--num", "0.1", "--den", "0", "0", "0", "--delay", "0.12", "--settling", "3"]),
        ("design-improper", "design", ["--num", "1", "2", "3", "--den", "1", "0", "--delay", "0.12", "--settling", "3"]),
        ("design-negative-delay", "design", [*MODEL[:-1], "-0.12", "--settling", "3"]),
        ("design-zero-settling", "design", [*MODEL, "--settling", "0"]),
        ("design-inf-settling", "design", [*MODEL, "--settling", "inf"]),
        ("design-unknown-flag", "design", [*MODEL, "--settling", "3", "--frobnicate"]),
        ("design-missing-den", "design", ["--num", "0.1", "--delay", "0.12", "--settling", "3"]),
        # evaluate
        ("evaluate-pid-garbage", "evaluate", [*MODEL, "--pid", "garbage"]),
        ("evaluate-pid-not-number", "evaluate", [*MODEL, "--pid", "Kp=abc,Ti=1.84"]),
        ("evaluate-pid-unknown-field", "evaluate", [*MODEL, "--pid", PID + ",Kx=3"]),
        ("evaluate-pid-negative-ti", "evaluate", [*MODEL, "--pid", "Kp=113.7,Ti=-1.84"]),
        ("evaluate-pid-nan", "evaluate", [*MODEL, "--pid", "Kp=nan,Ti=1.84"]),
        ("evaluate-num-empty", "evaluate", ["--num", "--den", "1", "0", "0", "--pid", PID]),
        # identify (file-level corruption is in test_bad_input_files.py)
        ("identify-no-such-column", "identify", ["{good_csv}", "--time", "seconds"]),
        ("identify-same-column-twice", "identify", ["{good_csv}", "--input", "y", "--output", "y"]),
        ("identify-no-file", "identify", []),
        ("identify-bad-axis", "identify", ["{good_csv}", "--axis", "sideways"]),
        # analyze
        ("analyze-no-such-file", "analyze", [str(tmp / "nope.mcap")]),
        ("analyze-no-such-column", "analyze", ["{good_csv}", "--output", "nope"]),
        # tune
        ("tune-bad-url", "tune", ["--connect", "carrier-pigeon:coop"]),
        ("tune-bad-port", "tune", ["--connect", "udpout:127.0.0.1:notaport"]),
        ("tune-port-out-of-range", "tune", ["--connect", "udpout:127.0.0.1:70000"]),
        ("tune-nobody-there", "tune", ["--connect", f"udpout:127.0.0.1:{dead_port}"]),
        ("tune-bad-axis", "tune", ["--connect", f"udpout:127.0.0.1:{dead_port}", "--axes", "sideways"]),
        ("tune-missing-signing-key", "tune", ["--connect", f"udpout:127.0.0.1:{dead_port}", "--signing-key", str(tmp / "no.key")]),
        ("tune-empty-signing-key", "tune", ["--connect", f"udpout:127.0.0.1:{dead_port}", "--signing-key", str(key)]),
        # params
        ("params-nobody-there", "params", ["--connect", f"udpout:127.0.0.1:{dead_port}"]),
        ("params-bad-url", "params", ["--connect", "nonsense"]),
        # sitl (mavtune sitl execs python -m sitl)
        ("sitl-bad-speed", "sitl", ["--speed", "fast", "--no-log", "--duration", "1"]),
        ("sitl-negative-speed", "sitl", ["--speed", "-2", "--no-log", "--duration", "1"]),
        ("sitl-bad-link", "sitl", ["--link", "carrier-pigeon:1:2", "--no-log", "--duration", "1"]),
        ("sitl-non-loopback-bind", "sitl", ["--link", "udpin:203.0.113.7:0", "--no-log", "--duration", "1"]),
        ("sitl-sysid-zero", "sitl", ["--sysid", "0", "--no-log", "--duration", "1"]),
        ("sitl-sysid-too-big", "sitl", ["--sysid", "300", "--no-log", "--duration", "1"]),
        ("sitl-negative-duration", "sitl", ["--duration", "-1", "--no-log"]),
        ("sitl-missing-signing-key", "sitl", ["--signing-key", str(tmp / "no.key"), "--no-log", "--duration", "1"]),
        ("sitl-empty-signing-key", "sitl", ["--signing-key", str(key), "--no-log", "--duration", "1"]),
    ]


def _sitl_available() -> bool:
    return (Path(__file__).resolve().parents[1] / "sitl" / "__main__.py").exists()


def _available(command: str) -> bool:
    return _sitl_available() if command == "sitl" else command_available(command)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run every case of the commands that exist, two at a time; {id: CliRun or skip reason}."""
    tmp = tmp_path_factory.mktemp("bad_options")
    t, u, y, r = hover_step_data(30.0)
    good_csv = write_csv(tmp / "good.csv", t, u, y, r)
    cases = _cases(tmp)
    out = {}
    todo = []
    for case_id, command, args in cases:
        if not _available(command):
            out[case_id] = f"`mavtune {command}` is not registered yet"
            continue
        todo.append((case_id, [command, *(a.format(good_csv=good_csv) for a in args), "--json"]))
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        futures = {case_id: pool.submit(run_cli, argv) for case_id, argv in todo}
        out.update({case_id: f.result() for case_id, f in futures.items()})
    return out


def _ids():
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return [c[0] for c in _cases(Path(tmp))]


@pytest.mark.parametrize("case_id", _ids())
def test_wrong_option_value_gives_one_line_error(runs, case_id):
    run = runs[case_id]
    if isinstance(run, str):
        pytest.skip(run)
    problems = one_line_error_problems(run)
    assert not problems, (case_id, run.args, problems, run.stderr[-1500:])


def test_positive_control_design_with_good_options_succeeds():
    """The same harness sees a good command succeed (so the failures above are real)."""
    if not command_available("design"):
        pytest.skip("`mavtune design` is not registered yet")
    run = run_cli(["design", *MODEL, "--settling", "3", "--json"])
    assert run.returncode == 0, run.stderr[-1500:]
    assert "Kp" in json.loads(run.stdout)
