"""Wrong option values for every command: one-line error on stderr, non-zero exit, no traceback, no hang.

All cases run as real subprocesses (``python -m cli ...``), two at a
time (the machine has two cores), with a timeout; each parametrized test then
checks one case. Every command the cases use must be registered (a missing one fails).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from test_bad_input_files import registered_commands, run_many
from testkit.bad_files import hover_step_data, write_csv
from testkit.cli_runs import one_line_error_problems, run_cli, run_cli_batch
from testkit.faultproxy import free_udp_port

MODEL = ["--num", "0.1", "--den", "1", "0", "0", "--delay", "0.12"]  # paper Section VI hover axis
PID = "Kp=113.7,Ti=1.84,Td=0.32,beta=0,gamma=0,N=0.1"  # paper Table 3, LQR synth.


def _cases(tmp: Path):
    """(id, command, args, expect): ``expect`` must appear (case-insensitive) in the error line, so
    that a case fails for the reason it tests. ``{good_csv}`` is filled in with a valid log in ``tmp``."""
    key = tmp / "empty.key"
    key.write_bytes(b"")
    bad_backup = tmp / "bad_backup.json"
    bad_backup.write_text("{not json")
    nan_backup = tmp / "nan_backup.json"
    nan_backup.write_text('{"params": {"HOV_RLL_KP": NaN}}')
    dead = f"udpout:127.0.0.1:{free_udp_port()}"  # nobody listens there: commands must time out cleanly
    fast = ["--connect-timeout", "0.5"]
    tune = ["--connect", dead, *fast]
    return [
        # design
        ("design-num-not-number", "design", ["--num", "abc", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3"], "num"),
        ("design-num-nan", "design", ["--num", "nan", "--den", "1", "0", "0", "--delay", "0.12", "--settling", "3"], "num"),
        ("design-den-leading-zero", "design", ["--num", "0.1", "--den", "0", "0", "0", "--delay", "0.12", "--settling", "3"], "den"),
        ("design-improper", "design", ["--num", "1", "2", "3", "--den", "1", "0", "--delay", "0.12", "--settling", "3"], "num"),
        ("design-negative-delay", "design", [*MODEL[:-1], "-0.12", "--settling", "3"], "delay"),
        ("design-zero-settling", "design", [*MODEL, "--settling", "0"], "settling"),
        ("design-inf-settling", "design", [*MODEL, "--settling", "inf"], "settling"),
        ("design-unknown-flag", "design", [*MODEL, "--settling", "3", "--frobnicate"], "frobnicate"),
        ("design-missing-den", "design", ["--num", "0.1", "--delay", "0.12", "--settling", "3"], "den"),
        # evaluate
        ("evaluate-pid-garbage", "evaluate", [*MODEL, "--pid", "garbage"], "pid"),
        ("evaluate-pid-not-number", "evaluate", [*MODEL, "--pid", "Kp=abc,Ti=1.84"], "kp"),
        ("evaluate-pid-unknown-field", "evaluate", [*MODEL, "--pid", PID + ",Kx=3"], "kx"),
        ("evaluate-pid-negative-ti", "evaluate", [*MODEL, "--pid", "Kp=113.7,Ti=-1.84"], "ti"),
        ("evaluate-pid-nan", "evaluate", [*MODEL, "--pid", "Kp=nan,Ti=1.84"], "kp"),
        ("evaluate-num-empty", "evaluate", ["--num", "--den", "1", "0", "0", "--pid", PID], "num"),
        # identify (file-level corruption is in test_bad_input_files.py)
        ("identify-no-such-column", "identify", ["{good_csv}", "--time", "seconds"], "seconds"),
        ("identify-same-column-twice", "identify", ["{good_csv}", "--input", "y", "--output", "y"], "y"),
        ("identify-no-file", "identify", [], "log"),
        ("identify-bad-axis", "identify", ["{good_csv}", "--axis", "sideways"], "sideways"),
        # analyze
        ("analyze-no-such-file", "analyze", [str(tmp / "nope.mcap")], "nope.mcap"),
        ("analyze-no-such-column", "analyze", ["{good_csv}", "--output", "nope"], "nope"),
        # tune
        ("tune-bad-url", "tune", ["--connect", "carrier-pigeon:coop"], "connect"),
        ("tune-bad-port", "tune", ["--connect", "udpout:127.0.0.1:notaport"], "port"),
        ("tune-port-out-of-range", "tune", ["--connect", "udpout:127.0.0.1:70000"], "port"),
        ("tune-nobody-there", "tune", tune, "heartbeat"),
        ("tune-bad-axis", "tune", [*tune, "--axes", "sideways"], "axes"),
        ("tune-negative-settling", "tune", [*tune, "--settling", "-3"], "settling"),
        ("tune-zero-delta", "tune", [*tune, "--delta", "0"], "delta"),
        ("tune-bad-T", "tune", [*tune, "--T", "soon"], "T"),
        ("tune-negative-T", "tune", [*tune, "--T", "-0.2"], "T"),
        ("tune-nan-amplitude", "tune", [*tune, "--amplitude-deg", "nan"], "amplitude"),
        ("tune-zero-envelope", "tune", [*tune, "--envelope-deg", "0"], "envelope"),
        ("tune-zero-rate", "tune", [*tune, "--rate", "0"], "rate"),
        ("tune-negative-timeout", "tune", [*tune, "--timeout", "-5"], "timeout"),
        ("tune-zero-connect-timeout", "tune", ["--connect", dead, "--connect-timeout", "0"], "timeout"),
        ("tune-nan-pm-min", "tune", [*tune, "--pm-min", "nan"], "pm"),
        ("tune-missing-signing-key", "tune", [*tune, "--signing-key", str(tmp / "no.key")], "signing"),
        ("tune-empty-signing-key", "tune", [*tune, "--signing-key", str(key)], "signing"),
        # demo (checks its options before it starts the simulator)
        ("demo-bad-speed", "demo", ["--speed", "fast"], "speed"),
        ("demo-zero-settling", "demo", ["--settling", "0"], "settling"),
        ("demo-bad-axes", "demo", ["--axes", "roll,roll"], "axes"),
        # params
        ("params-nobody-there", "params", ["get", "HOV_RLL_KP", "--connect", dead, *fast], "heartbeat"),
        ("params-bad-url", "params", ["get", "HOV_RLL_KP", "--connect", "nonsense", *fast], "connect"),
        ("params-unknown-action", "params", ["frobnicate", "--connect", dead, *fast], "frobnicate"),
        ("params-set-not-number", "params", ["set", "HOV_RLL_KP=abc", "--connect", dead, *fast], "abc"),
        ("params-set-nan", "params", ["set", "HOV_RLL_KP=nan", "--connect", dead, *fast], "HOV_RLL_KP"),
        ("params-set-no-value", "params", ["set", "HOV_RLL_KP", "--connect", dead, *fast], "HOV_RLL_KP"),
        ("params-restore-missing-file", "params", ["restore", "--file", str(tmp / "none.json"), "--connect", dead, *fast], "none.json"),
        ("params-restore-not-json", "params", ["restore", "--file", str(bad_backup), "--connect", dead, *fast], "bad_backup.json"),
        ("params-restore-nan", "params", ["restore", "--file", str(nan_backup), "--connect", dead, *fast], "nan_backup.json"),
        # sitl (mavtune sitl execs python -m sitl)
        ("sitl-bad-speed", "sitl", ["--speed", "fast", "--no-log", "--duration", "1"], "speed"),
        ("sitl-negative-speed", "sitl", ["--speed", "-2", "--no-log", "--duration", "1"], "speed"),
        ("sitl-bad-link", "sitl", ["--link", "carrier-pigeon:1:2", "--no-log", "--duration", "1"], "link"),
        ("sitl-non-loopback-bind", "sitl", ["--link", "udpin:203.0.113.7:0", "--no-log", "--duration", "1"], "203.0.113.7"),
        ("sitl-sysid-zero", "sitl", ["--sysid", "0", "--no-log", "--duration", "1"], "sysid"),
        ("sitl-sysid-too-big", "sitl", ["--sysid", "300", "--no-log", "--duration", "1"], "sysid"),
        ("sitl-negative-duration", "sitl", ["--duration", "-1", "--no-log"], "duration"),
        ("sitl-missing-signing-key", "sitl", ["--signing-key", str(tmp / "no.key"), "--no-log", "--duration", "1"], "signing"),
        ("sitl-empty-signing-key", "sitl", ["--signing-key", str(key), "--no-log", "--duration", "1"], "signing"),
    ]


# Known bugs as strict xfails, {case id: reason}; empty when none are open (fixed since:
# `identify --input y --output y` fitted the output against itself and exited 0).
_XFAIL: dict = {}


def test_every_command_of_the_cases_is_registered(tmp_path):
    assert {c[1] for c in _cases(tmp_path)} <= registered_commands()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run every case; {id: CliRun}.

    ``sitl`` cases run as fresh processes (``mavtune sitl`` replaces its process
    with ``python -m sitl``); the others run batched (testkit.cli_runs.run_cli_batch).
    """
    tmp = tmp_path_factory.mktemp("bad_options")
    t, u, y, r = hover_step_data(30.0)
    good_csv = write_csv(tmp / "good.csv", t, u, y, r)
    out, fresh, batched = {}, [], []
    for case_id, command, args, _expect in _cases(tmp):
        argv = [command, *(a.format(good_csv=good_csv) for a in args), "--json"]
        (fresh if command == "sitl" else batched).append((case_id, argv))
    out.update(zip([c for c, _ in batched], run_cli_batch([a for _, a in batched], cwd=tmp)))
    out.update(zip([c for c, _ in fresh], run_many([a for _, a in fresh], cwd=tmp)))
    return out


def _ids():
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return [(c[0], c[3]) for c in _cases(Path(tmp))]


@pytest.mark.parametrize("case_id, expect", [
    pytest.param(c, e, marks=pytest.mark.xfail(strict=True, reason=_XFAIL[c])) if c in _XFAIL else (c, e) for c, e in _ids()
])
def test_wrong_option_value_gives_one_line_error(runs, case_id, expect):
    run = runs[case_id]
    problems = one_line_error_problems(run)
    assert not problems, (case_id, run.args, problems, run.stderr[-1500:])
    last = run.stderr.strip().splitlines()[-1]
    assert expect.lower() in last.lower(), f"{case_id}: the error does not name {expect!r}: {last!r}"


def test_positive_control_design_with_good_options_succeeds():
    """The same harness sees a good command succeed (so the failures above are real)."""
    run = run_cli(["design", *MODEL, "--settling", "3", "--json"])
    assert run.returncode == 0, run.stderr[-1500:]
    assert "Kp" in json.loads(run.stdout)
