"""Suite-wide order: the longest modules first, so the two xdist workers finish together.

``--dist loadscope`` hands out whole modules in collection order; alphabetical order left the
reliability sessions (minutes of wall clock each, mostly waiting on the near-real-time SITL) for
the end, with one worker idle. The list only orders: a module missing from it runs after these.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Wall time per module on the 2-core machine, longest first (MAVTUNE_CPU_PROFILE=/tmp/p python -m pytest: wall and CPU).
LONGEST_FIRST = (
    "test_px4_tune",
    "test_reliability_session",
    "test_e2e_tune",
    "test_ardupilot_nothing_left",
    "test_ardupilot_tune",
    "test_reliability_late",
    "test_bench_quality",
    "test_px4_flight",
    "test_ardupilot_linkloss",
    "test_ardupilot_analyze",
    "test_fleet_distributed",
    "test_tuning_seeds",
    "test_fleet_table",
    "test_tuning_udeopt",
    "test_bench_speed",
    "test_reliability_starved",
    "test_bench_tune_time",
    "test_ident_mismatch",
    "test_px4_ulog_offline",
    "test_ident_fit",
    "test_reliability_cut",
    "test_ardupilot_sysid",
    "test_e2e_keep_noise",
    "test_assistant_mavlink",
    "test_reliability_reorder",
)
_RANK = {name: k for k, name in enumerate(LONGEST_FIRST)}


def pytest_configure(config):
    # Every test starts Python processes (the CLI, the SITL, bench scripts): hundreds of them. With
    # PYTHONDONTWRITEBYTECODE set (as on this CI's image) none writes the project's bytecode, and each
    # recompiles the project's modules on import (0.3 s of CPU each). Compiled once here, in the
    # controller; the cache is the one any Python run leaves (__pycache__/, ignored by git).
    if not hasattr(config, "workerinput") and sys.dont_write_bytecode:
        import compileall

        for package in ("assistant", "cli", "contract", "identification", "sitl", "tuning", "testkit", "bench"):
            compileall.compile_dir(str(ROOT / package), quiet=1)


def pytest_collection_modifyitems(session, config, items):
    # stable sort: within a module, and among the unlisted modules, the collected order stays
    items.sort(key=lambda item: _RANK.get(item.module.__name__.rsplit(".", 1)[-1], len(_RANK)) if item.module else len(_RANK))


# Opt-in CPU accounting per module (MAVTUNE_CPU_PROFILE=<path prefix>): what the suite costs the machine,
# its own process plus every child it reaped (the SITLs, the firmware, the CLI runs), per xdist worker.
import json  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402

import pytest  # noqa: E402

_CPU: dict[str, list[float]] = {}


def _cpu_s() -> float:
    from testkit.zygote import children_cpu_s  # the mavtune runs are the zygote's children, not ours

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime + children_cpu_s()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not os.environ.get("MAVTUNE_CPU_PROFILE"):
        yield
        return
    import time

    c0, w0 = _cpu_s(), time.monotonic()
    yield
    cpu, wall = _cpu_s() - c0, time.monotonic() - w0
    for key in (item.module.__name__ if item.module else "?", item.nodeid):  # per module, and per test
        acc = _CPU.setdefault(key, [0.0, 0.0])
        acc[0] += cpu
        acc[1] += wall


def pytest_sessionfinish(session, exitstatus):
    prefix = os.environ.get("MAVTUNE_CPU_PROFILE")
    if prefix and _CPU:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(f"{prefix}.{worker}.json", "w", encoding="utf-8") as fh:
            json.dump(_CPU, fh)
