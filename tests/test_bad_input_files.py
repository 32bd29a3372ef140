"""Bad log files for every reader and command: one-line error, non-zero exit, no traceback, no hang.

The corpus is built from first principles at run time (a valid step log of the
paper's hover axis, 0.1/s^2 e^(-0.12 s), then truncated, corrupted, emptied,
mis-typed...). Each bad file is given to ``mavtune identify`` (and one file per
format and failure class to ``mavtune analyze``, which shares the reader) in a
child process with a timeout, and to ``identification.read_log`` directly (which
must raise a ``ValueError`` subclass). Valid files are positive controls: the
same harness must see them succeed, so a broken harness cannot pass.

``build_corpus`` is also used by ``bench/reliability.py``.
"""

from __future__ import annotations

import concurrent.futures
import io
import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI_TIMEOUT_S = 60.0  # a bad file must fail fast; this only bounds a hang

# -- running the CLI -------------------------------------------------------


@dataclass
class CliRun:
    args: list
    returncode: int | None  # None: killed on timeout
    stdout: str
    stderr: str
    wall_s: float
    maxrss_mb: float  # peak resident set of the child process

    @property
    def hung(self) -> bool:
        return self.returncode is None


def run_cli(args, *, timeout=CLI_TIMEOUT_S, cwd=None) -> CliRun:
    """Run ``python -m cli *args`` and measure it (peak RSS via wait4, so per child)."""
    cmd = [sys.executable, "-m", "cli", *map(str, args)]
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            cwd=cwd or ROOT, env=env)
    chunks = {"out": [], "err": []}
    readers = [threading.Thread(target=lambda s=s, k=k: chunks[k].append(s.read()), daemon=True)
               for s, k in ((proc.stdout, "out"), (proc.stderr, "err"))]
    for r in readers:
        r.start()
    deadline = start + timeout
    status = rusage = None
    while time.monotonic() < deadline:
        pid, status, rusage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        time.sleep(0.01)
    else:
        proc.kill()
        _, _, rusage = os.wait4(proc.pid, 0)
        status = None
    proc.returncode = -9 if status is None else os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
    for r in readers:
        r.join(5.0)
    proc.stdout.close()
    proc.stderr.close()
    return CliRun(list(map(str, args)), None if status is None else proc.returncode,
                  b"".join(chunks["out"]).decode("utf-8", "replace"),
                  b"".join(chunks["err"]).decode("utf-8", "replace"),
                  time.monotonic() - start, rusage.ru_maxrss / 1024.0)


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


def command_available(name: str) -> bool:
    from cli.main import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return name in sub.choices


def require_command(name: str) -> None:
    if not command_available(name):
        pytest.skip(f"`mavtune {name}` is not registered yet")


# -- the corpus ------------------------------------------------------------

HOVER_B0, HOVER_L, DT = 0.1, 0.12, 0.01  # paper Section VI: 0.1/s^2 e^(-0.12 s), 100 Hz


def hover_step_data(duration_s=30.0, seed=0):
    """A closed-loop step log of the hover axis (double integrator, input delay, PD + small I).

    Semi-implicit Euler at 1 kHz, sampled at 100 Hz; set-point steps of +-0.087 rad
    (5 deg) every 5 s, encoder quantization 0.04 deg as on the rig.
    """
    rng = np.random.default_rng(seed)
    h, sub = 0.001, int(round(DT / 0.001))
    n = int(duration_s / DT)
    delay_steps = int(round(HOVER_L / h))
    buf = [0.0] * delay_steps
    kp, td, ti = 30.0, 0.8, 4.0
    y = v = integ = 0.0
    t_out, u_out, y_out, r_out = [], [], [], []
    q = math.radians(0.04)
    for k in range(n):
        t = k * DT
        r = 0.087 if (int(t // 5.0) % 2) else 0.0
        ym = round(y / q) * q + rng.normal(0, q / 4)
        e = r - ym
        integ += e * DT
        u = float(np.clip(kp * (e + integ / ti - td * v), -10, 10))
        t_out.append(t), u_out.append(u), y_out.append(ym), r_out.append(r)
        for _ in range(sub):
            buf.append(u)
            v += HOVER_B0 * buf.pop(0) * h
            y += v * h
    return np.array(t_out), np.array(u_out), np.array(y_out), np.array(r_out)


def write_csv(path, t, u, y, r=None):
    cols = [t, u, y] + ([r] if r is not None else [])
    header = "t,u,y" + (",r" if r is not None else "")
    with open(path, "w", encoding="utf-8") as f:
        f.write(header + "\n")
        for row in zip(*cols):
            f.write(",".join(f"{v:.6g}" for v in row) + "\n")
    return path


def write_mcap(path, t, u, y, r, *, topic_prefix="", drop_field=None, schema_encoding="jsonschema",
               message_encoding="json", raw_data=None):
    """An MCAP log as docs/interfaces.md section 4 describes (JSON messages, jsonschema schemas)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="mavtune-tests")
        schema = {"type": "object", "properties": {k: {"type": "number"} for k in
                                                   ("t", "desired", "achieved", "u", "P", "I", "D", "FF", "d")}}
        sid = w.register_schema("mavtune.AxisControl", schema_encoding, json.dumps(schema).encode())
        asid = w.register_schema("mavtune.Attitude", schema_encoding, json.dumps({"type": "object"}).encode())
        cid = w.register_channel(f"{topic_prefix}/pid/roll", message_encoding, sid)
        acid = w.register_channel(f"{topic_prefix}/attitude", message_encoding, asid)
        for k in range(len(t)):
            ns = int(round(t[k] * 1e9))
            att = {"t": t[k], "roll": y[k], "pitch": 0.0, "yaw": 0.0, "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}
            msg = {"t": t[k], "desired": r[k], "achieved": y[k], "u": u[k], "P": u[k], "I": 0.0, "D": 0.0, "FF": 0.0, "d": 0.0}
            if drop_field:
                msg.pop(drop_field)
                att.pop("roll" if drop_field == "achieved" else "t", None)
            data = raw_data(k) if raw_data else json.dumps(msg).encode()
            w.add_message(acid, log_time=ns, data=json.dumps(att).encode() if not raw_data else data, publish_time=ns)
            w.add_message(cid, log_time=ns, data=data, publish_time=ns)
        w.finish()
    return path


def write_other_schema_mcap(path):
    """A well-formed MCAP of somebody else: protobuf-encoded camera frames, no attitude at all."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="other")
        sid = w.register_schema("foxglove.CompressedImage", "protobuf", b"\x0a\x05hello")
        cid = w.register_channel("/camera/image", "protobuf", sid)
        rng = random.Random(3)
        for k in range(200):
            w.add_message(cid, log_time=k * 10_000_000, data=rng.randbytes(64), publish_time=k * 10_000_000)
        w.finish()
    return path


def write_tlog(path, *, with_attitude=True, seconds=20.0):
    """A MAVLink telemetry log: 8-byte big-endian us timestamp before each frame (MAVProxy's .tlog)."""
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(io.BytesIO(), srcSystem=1, srcComponent=1)
    t, u, y, r = hover_step_data(seconds)
    with open(path, "wb") as f:
        for k in range(len(t)):
            stamp = int(1.7e15 + t[k] * 1e6).to_bytes(8, "big")
            msgs = []
            if k % 100 == 0:
                msgs.append(m.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
            if with_attitude:
                msgs.append(m.MAVLink_attitude_message(int(t[k] * 1000), y[k], 0.0, 0.0, 0.0, 0.0, 0.0))
                msgs.append(m.MAVLink_pid_tuning_message(1, r[k], y[k], 0.0, u[k], 0.0, 0.0, 0.0, 0.0))
            for msg in msgs:
                f.write(stamp + msg.pack(mav))
    return path


@dataclass(frozen=True)
class BadFile:
    name: str
    path: Path
    what: str
    reader_refuses: bool = True  # False: readable samples, refused later (by the fit)


def build_corpus(directory: Path, *, huge_mb: int = 200) -> tuple[dict[str, Path], list[BadFile]]:
    """Write the positive controls and the bad-file corpus into ``directory``.

    Returns
    -------
    good : dict
        ``{"csv": path, "mcap": path, "tlog": path}``: valid logs (must be read).
    bad : list of BadFile
        Files every reader must refuse with a one-line error.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    rng = random.Random(20261213)
    t, u, y, r = hover_step_data(30.0)
    good = {
        "csv": write_csv(d / "good.csv", t, u, y, r),
        "mcap": write_mcap(d / "good.mcap", t, u, y, r),
        "tlog": write_tlog(d / "good.tlog"),
    }
    bad: list[BadFile] = []

    def add(name, what, content: bytes | None = None, path: Path | None = None, reader_refuses=True):
        p = path or d / name
        if content is not None:
            p.write_bytes(content)
        bad.append(BadFile(name, p, what, reader_refuses))

    csv_text = (d / "good.csv").read_text()
    lines = csv_text.splitlines()
    add("empty.csv", "empty CSV", b"")
    add("header_only.csv", "CSV header and no rows", (lines[0] + "\n").encode())
    add("no_header.csv", "CSV without a header row", ("\n".join(lines[1:]) + "\n").encode())
    add("missing_column.csv", "CSV without the input column",
        ("\n".join(",".join(v for i, v in enumerate(ln.split(",")) if i != 1) for ln in lines) + "\n").encode())
    mid = len(lines) // 2

    def with_row(row):
        return ("\n".join(lines[:mid] + [row] + lines[mid:]) + "\n").encode()

    add("non_numeric.csv", "a row with text in a number column", with_row("15.005,abc,0.01,0"))
    add("nan_rows.csv", "rows of NaN", with_row("15.005,nan,nan,nan"))
    add("inf_rows.csv", "a row of inf", with_row("15.005,inf,-inf,0"))
    add("ragged.csv", "a row with a missing field", with_row("15.005,1.0"))
    add("empty_field.csv", "a row with an empty field", with_row("15.005,,0.01,0"))
    shuffled = lines[1:]
    rng.shuffle(shuffled)
    add("unsorted.csv", "rows out of time order", ("\n".join([lines[0]] + shuffled) + "\n").encode())
    add("duplicate_time.csv", "a time stamp repeated", with_row(lines[mid]))
    add("too_short.csv", "three samples", ("\n".join(lines[:4]) + "\n").encode(), reader_refuses=False)
    add("binary.csv", "random bytes named .csv", rng.randbytes(4096))
    add("constant.csv", "no excitation: constant input and output",
        ("t,u,y\n" + "".join(f"{k * DT:.2f},0,0\n" for k in range(3000))).encode(), reader_refuses=False)
    # Huge: a valid header then a 200 MB hole (NUL bytes, sparse on disk). A reader
    # must refuse it by size or stream it, never load it whole.
    huge = d / "huge_sparse.csv"
    with open(huge, "wb") as f:
        f.write((lines[0] + "\n").encode())
        f.seek(huge_mb * 1024 * 1024)
        f.write(b"\n")
    add("huge_sparse.csv", f"{huge_mb} MB CSV (sparse: NUL bytes)", path=huge)

    mcap_bytes = (d / "good.mcap").read_bytes()
    add("empty.mcap", "empty MCAP", b"")
    add("magic_only.mcap", "MCAP magic and nothing else", mcap_bytes[:8])
    add("truncated_header.mcap", "MCAP cut in its header", mcap_bytes[:20])
    add("truncated_half.mcap", "MCAP cut in the middle", mcap_bytes[: len(mcap_bytes) // 2])
    add("truncated_end.mcap", "MCAP without its footer", mcap_bytes[:-30])
    flipped = bytearray(mcap_bytes)
    for _ in range(64):
        flipped[rng.randrange(64, len(flipped) - 64)] ^= 1 << rng.randrange(8)
    add("corrupted.mcap", "MCAP with 64 flipped bits", bytes(flipped))
    add("random.mcap", "random bytes named .mcap", rng.randbytes(65536))
    add("other_schema.mcap", "MCAP of protobuf camera frames", path=write_other_schema_mcap(d / "other_schema.mcap"))
    add("other_topics.mcap", "MCAP whose topics are not mavtune's",
        path=write_mcap(d / "other_topics.mcap", t, u, y, r, topic_prefix="/robot7"))
    add("missing_field.mcap", "MCAP whose /pid/roll has no u",
        path=write_mcap(d / "missing_field.mcap", t, u, y, r, drop_field="u"))
    add("not_json.mcap", "MCAP with json encoding but non-JSON bytes",
        path=write_mcap(d / "not_json.mcap", t, u, y, r, raw_data=lambda k: b"\xff\x00 not json"))
    add("json_not_object.mcap", "MCAP whose JSON messages are lists",
        path=write_mcap(d / "json_not_object.mcap", t, u, y, r, raw_data=lambda k: b"[1, 2, 3]"))
    add("json_nan.mcap", "MCAP whose messages hold NaN",
        path=write_mcap(d / "json_nan.mcap", t, u, y, r,
                        raw_data=lambda k: json.dumps({"t": k * DT, "desired": 0, "achieved": float("nan"), "u": float("nan"),
                                                       "P": 0, "I": 0, "D": 0, "FF": 0, "d": 0}).encode()))

    tlog_bytes = (d / "good.tlog").read_bytes()
    add("empty.tlog", "empty tlog", b"")
    add("random.tlog", "random bytes named .tlog", rng.randbytes(1 << 20))
    add("no_attitude.tlog", "tlog of heartbeats only", path=write_tlog(d / "no_attitude.tlog", with_attitude=False))
    add("truncated.tlog", "tlog cut to 300 bytes", tlog_bytes[:300], reader_refuses=False)
    add("random.bin", "random bytes named .bin (DataFlash)", rng.randbytes(1 << 16))
    add("unknown.xyz", "unknown extension and content", rng.randbytes(1024))
    add("missing.csv", "a file that does not exist", path=d / "does-not-exist.csv")
    sub = d / "a_directory.mcap"
    sub.mkdir(exist_ok=True)
    add("directory.mcap", "a directory, not a file", path=sub)
    return good, bad


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return build_corpus(tmp_path_factory.mktemp("bad_input"))


def _names():
    # The names are fixed by build_corpus; building it once in a temp dir lists them for parametrize.
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return [b.name for b in build_corpus(Path(tmp), huge_mb=1)[1]]


BAD_NAMES = _names()


def _bad(corpus, name) -> BadFile:
    return next(b for b in corpus[1] if b.name == name)


# A subset for `analyze`: it shares identify's reader (whose refusals are all
# checked above and in-process), so one file per format and failure class.
ANALYZE_NAMES = ["empty.csv", "nan_rows.csv", "unsorted.csv", "constant.csv", "huge_sparse.csv", "truncated_half.mcap",
                 "other_schema.mcap", "json_not_object.mcap", "random.tlog", "random.bin", "missing.csv", "directory.mcap"]
# Known bugs as strict xfails, {file name: reason}; empty when none are open. (Fixed since: a JSON-list MCAP
# gave an internal error, a 200 MB CSV was read whole, `analyze` exited 0 when no axis was identified.)
_XFAIL: dict = {}
_XFAIL_ANALYZE: dict = {}


def run_many(argvs, workers=2, cwd=None):
    """Run several CLI invocations as fresh processes, two at a time (two cores); results in order."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda a: run_cli(a, cwd=cwd), argvs))


@pytest.fixture(scope="module")
def cli_runs(corpus, tmp_path_factory):
    """Every CLI run of this module, done once up front: {(command, name): CliRun}.

    The good logs and the huge file run as fresh processes (exit codes and peak
    RSS of their own); the rest of the corpus runs batched (see run_cli_batch).
    """
    good, bad = corpus
    cwd = tmp_path_factory.mktemp("cli_cwd")  # reports and logs land here, not in the repo
    paths = {**{f"good.{k}": p for k, p in good.items()}, **{b.name: b.path for b in bad}}
    fresh = [("identify", f"good.{k}") for k in good] + [("identify", "huge_sparse.csv")]
    batched = [("identify", b.name) for b in bad if b.name != "huge_sparse.csv"]
    batched += [("analyze", name) for name in ANALYZE_NAMES]
    fresh = [k for k in fresh if command_available(k[0])]
    batched = [k for k in batched if command_available(k[0])]
    runs = dict(zip(batched, run_cli_batch([[c, paths[n], "--json"] for c, n in batched], cwd=cwd)))
    runs.update(zip(fresh, run_many([[c, paths[n], "--json"] for c, n in fresh], cwd=cwd)))
    return runs


def _cli_run(cli_runs, command, name):
    require_command(command)
    return cli_runs[(command, name)]


def _params(names, xfails=_XFAIL):
    return [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=xfails[n])) if n in xfails else n for n in names]


# -- tests -----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["csv", "mcap", "tlog"])
def test_positive_control_good_logs_are_read(cli_runs, kind):
    """The harness can tell success: the valid logs give exit 0 and one JSON object."""
    run = _cli_run(cli_runs, "identify", f"good.{kind}")
    assert run.returncode == 0, run.stderr[-2000:]
    assert isinstance(json.loads(run.stdout), dict)
    assert one_line_error_problems(run)  # and the checker calls it a failure to fail


@pytest.mark.parametrize("name", _params(BAD_NAMES))
def test_identify_bad_file_gives_one_line_error(corpus, cli_runs, name):
    run = _cli_run(cli_runs, "identify", name)
    problems = one_line_error_problems(run)
    assert not problems, (_bad(corpus, name).what, problems, run.stderr[-1500:])


@pytest.mark.parametrize("name", _params(ANALYZE_NAMES, _XFAIL_ANALYZE))
def test_analyze_bad_file_gives_one_line_error(corpus, cli_runs, name):
    run = _cli_run(cli_runs, "analyze", name)
    problems = one_line_error_problems(run)
    assert not problems, (_bad(corpus, name).what, problems, run.stderr[-1500:])


@pytest.mark.parametrize("name", _params(BAD_NAMES))
def test_read_log_raises_a_value_error(corpus, name):
    identification = pytest.importorskip("identification")
    read_log = getattr(identification, "read_log", None)
    if read_log is None:
        pytest.skip("identification.read_log not landed yet")
    bad = _bad(corpus, name)
    if name == "huge_sparse.csv":
        pytest.skip("read through the CLI with its peak RSS measured (test_huge_file_is_read_in_bounded_memory)")
    if not bad.reader_refuses:
        data = read_log(bad.path)  # readable: refused later, by the fit (checked through the CLI above)
        assert data
        return
    with pytest.raises(ValueError):
        read_log(bad.path)


def test_huge_file_is_read_in_bounded_memory(cli_runs):
    """Peak RSS of `identify` on the 200 MB file stays within 50 MB of its peak on a 30 s log.

    Loading the file whole would cost >= 200 MB (the bytes alone); 50 MB is the
    allowance for streaming buffers.
    """
    baseline = _cli_run(cli_runs, "identify", "good.csv")
    huge = _cli_run(cli_runs, "identify", "huge_sparse.csv")
    assert not one_line_error_problems(huge), huge.stderr[-1500:]
    assert huge.maxrss_mb <= baseline.maxrss_mb + 50.0, (huge.maxrss_mb, baseline.maxrss_mb)


def test_batch_runner_matches_fresh_processes(corpus, tmp_path):
    """The batched runs above see what a user's fresh `mavtune` process does (exit code, stderr, stdout)."""
    require_command("identify")
    argvs = [["identify", _bad(corpus, n).path, "--json"] for n in ("nan_rows.csv", "truncated_half.mcap")]
    argvs.append(["identify", corpus[0]["csv"], "--json"])
    batched = run_cli_batch(argvs, cwd=tmp_path)
    fresh = run_many(argvs, cwd=tmp_path)
    for b, f in zip(batched, fresh):
        assert (b.returncode, b.stderr, b.stdout) == (f.returncode, f.stderr, f.stdout)
