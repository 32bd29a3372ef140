"""Bad log files for every reader and command: one-line error, non-zero exit, no traceback, no hang.

The corpus is built from first principles at run time (a valid step log of the
paper's hover axis, 0.1/s^2 e^(-0.12 s), then truncated, corrupted, emptied,
mis-typed...). Each bad file is given to ``mavtune identify`` (and one file per
format and failure class to ``mavtune analyze``, which shares the reader) in a
child process with a timeout, and to ``identification.read_log`` directly (which
must raise a ``ValueError`` subclass). Valid files are positive controls: the
same harness must see them succeed, so a broken harness cannot pass.

The corpus (``testkit.bad_files``) and the CLI runner (``testkit.cli_runs``) are shared
with ``bench/reliability.py``.
"""

from __future__ import annotations

import concurrent.futures
import json
from pathlib import Path

import pytest

from testkit.bad_files import ANALYZE_NAMES, BadFile, build_corpus
from testkit.cli_runs import one_line_error_problems, run_cli, run_cli_batch


def registered_commands() -> set[str]:
    from cli.main import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return set(sub.choices)


def test_every_command_the_corpus_feeds_is_registered():
    """A missing command is a failure here, not a skip of every case that uses it."""
    assert {"identify", "analyze"} <= registered_commands()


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
    runs = dict(zip(batched, run_cli_batch([[c, paths[n], "--json"] for c, n in batched], cwd=cwd)))
    runs.update(zip(fresh, run_many([[c, paths[n], "--json"] for c, n in fresh], cwd=cwd)))
    return runs


def _cli_run(cli_runs, command, name):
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


# huge_sparse.csv is read through the CLI with its peak RSS measured (test_huge_file_is_read_in_bounded_memory)
@pytest.mark.parametrize("name", _params([n for n in BAD_NAMES if n != "huge_sparse.csv"]))
def test_read_log_raises_a_value_error(corpus, name):
    from identification import read_log

    bad = _bad(corpus, name)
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
    argvs = [["identify", _bad(corpus, n).path, "--json"] for n in ("nan_rows.csv", "truncated_half.mcap")]
    argvs.append(["identify", corpus[0]["csv"], "--json"])
    batched = run_cli_batch(argvs, cwd=tmp_path)
    fresh = run_many(argvs, cwd=tmp_path)
    for b, f in zip(batched, fresh):
        assert (b.returncode, b.stderr, b.stdout) == (f.returncode, f.stderr, f.stdout)
