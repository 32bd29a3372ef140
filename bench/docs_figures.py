"""The figures README.md and docs/ quote from ``bench/results/``, computed from the JSON.

Each :class:`Figure` names a document, a pattern whose one group is the quoted figure, and
how to compute that text from the results. ``python -m bench.docs_figures`` prints every
figure that disagrees; ``--write`` rewrites them in place (after a bench re-run).
tests/test_docs_figures.py fails when one disagrees, so a figure cannot drift from its JSON.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def _load(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text(encoding="utf-8"))


def _speed10_runs() -> list[dict]:
    return [r for r in _load("tune_time")["runs"] if r.get("speed") == "10" and r.get("axes") == "roll,pitch,yaw"
            and r.get("wall_s") is not None]


def _designs(prefix: str) -> list[dict]:
    return [r for r in _load("demo_designs")["rows"] if r["design"].startswith(prefix)]


def _span(values: list[float], spec: str = ".2f") -> str:
    return f"{min(values):{spec}}–{max(values):{spec}}"


def _before_after(reason: str, label: str) -> tuple[str, str]:
    m = re.search(label + r" ([0-9.]+) -> ([0-9.]+)", reason)
    return (m.group(1), m.group(2)) if m else ("-", "-")


def demo_table() -> str:
    """docs/assistant.md's demo table: the default design's rows of demo_designs.json."""
    lines = ["| axis | IAE_d before → after (predicted) | set-point IAE before → after | TV_hold (V/s) before → after "
             "| Ms | decision |", "| --- | --- | --- | --- | --- | --- |"]
    for r in _designs("ude-opt default"):
        pred = re.search(r"(?:prediction|predicted\)?) ?([0-9.]+)", r["reason"])
        pm = re.search(r"([0-9.]+) predicted", r["reason"]) or pred
        if r["IAE_d"] is None:
            measured = re.search(r"\(([0-9.]+) measured", r["reason"])
            iae_d = f"{measured.group(1) if measured else '-'} → - ({pm.group(1) if pm else '-'})"
            sp, tv = "-", "-"
        else:
            iae_d = f"{r['before_IAE_d']:.4g} → {r['IAE_d']:.4g} ({pred.group(1) if pred else '-'})"
            sp = " → ".join(_before_after(r["reason"], "set-point IAE"))
            b, _ = _before_after(r["reason"], "effort TV_hold")
            tv = f"{b} → {r['TV_hold']:.3g}"
        lines.append(f"| {r['axis']} | {iae_d} | {sp} | {tv} | {r['Ms']:.2f} | {r['decision']} |")
    return "\n".join(lines)


def sysid_table() -> str:
    """docs/ardupilot.md's SYSID agreement table: per gain set, over every sweep length in bench/results/."""
    lines = ["| `SID_T_REC` | flights | gains | IAE_d torque step | IAE_d SYSID | ratio SYSID / step | fit rms |",
             "| ---: | ---: | --- | ---: | ---: | ---: | ---: |"]
    runs = [_load(p.stem) for p in sorted(RESULTS.glob("ardupilot_sysid*.json"))]
    for run in sorted(runs, key=lambda r: -r["t_rec_s"]):
        flights = len({r["flight"] for r in run["rows"]})
        for gains in ("default", "soft", "medium", "tuned"):
            rows = [r for r in run["rows"] if r["gains"] == gains]
            lines.append(f"| {run['t_rec_s']:g} s | {flights} | {gains} | {_span([r['IAE_d_engine'] for r in rows], '.3f')} "
                         f"| {_span([r['IAE_d_sysid'] for r in rows], '.3f')} | {_span([r['ratio'] for r in rows])} "
                         f"| {_span([r['sysid']['fit_rms'] for r in rows])} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class Figure:
    doc: str  # path from the repository root
    pattern: str  # a regex with exactly one group: the figure
    compute: Callable[[], str]
    what: str


FIGURES = [
    Figure("README.md", r"(\d+\.\d) s at `--speed 10` \(measured",
           lambda: f"{statistics.median(r['wall_s'] for r in _speed10_runs()):.1f}",
           "tune wall clock at --speed 10, median of bench/results/tune_time.json"),
    Figure("README.md", r"verification re-test included\): (\d+) s of vehicle time",
           lambda: f"{statistics.median(r['vehicle_test_s'] for r in _speed10_runs()):.0f}",
           "vehicle time in step tests, median of bench/results/tune_time.json"),
    Figure("README.md", r"keeps IAE_d\s+([0-9./]+) on all three axes",
           lambda: "/".join(f"{r['IAE_d']:.3g}" for r in _designs("ude-opt Ms 2.0, noise 0.8")),
           "IAE_d of --ms-max 2.0 --noise-max 0.8, bench/results/demo_designs.json"),
    Figure("README.md", r"on all three axes: ([0-9.]+–[0-9.]+)× the paper design's",
           lambda: _span([r["IAE_d_ratio"] for r in _designs("ude-opt Ms 2.0, noise 0.8")]),
           "IAE_d ratio to the paper design, bench/results/demo_designs.json"),
    Figure("README.md", r"\(TV_hold\s+([0-9.]+–[0-9.]+)× of its\)",
           lambda: _span([r["TV_ratio"] for r in _designs("ude-opt Ms 2.0, noise 0.8")]),
           "TV_hold ratio to the paper design, bench/results/demo_designs.json"),
    Figure("docs/assistant.md", r"<!-- demo-table: bench/docs_figures.py -->\n(.*?)\n<!-- /demo-table -->",
           demo_table, "the demo table, bench/results/demo_designs.json"),
    Figure("docs/ardupilot.md", r"<!-- sysid-table: bench/docs_figures.py -->\n(.*?)\n<!-- /sysid-table -->",
           sysid_table, "the SYSID agreement table, bench/results/ardupilot_sysid*.json"),
]


def problems() -> list[str]:
    """Every figure whose text disagrees with its results (or whose pattern is gone)."""
    out = []
    for f in FIGURES:
        text = (ROOT / f.doc).read_text(encoding="utf-8")
        found = re.findall(f.pattern, text, flags=re.S)
        want = f.compute()
        if len(found) != 1:
            out.append(f"{f.doc}: {f.what}: the pattern matches {len(found)} times (want 1)")
        elif found[0] != want:
            out.append(f"{f.doc}: {f.what}: says {found[0]!r}, the results give {want!r}")
    return out


def write() -> list[str]:
    """Rewrite every figure from its results; returns the documents changed."""
    changed = []
    for f in FIGURES:
        path = ROOT / f.doc
        text = path.read_text(encoding="utf-8")
        m = re.search(f.pattern, text, flags=re.S)
        if m is None:
            raise SystemExit(f"{f.doc}: {f.what}: pattern not found")
        new = text[:m.start(1)] + f.compute() + text[m.end(1):]
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(f.doc)
    return changed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.docs_figures", description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="rewrite the documents' figures from bench/results/")
    args = p.parse_args(argv)
    if args.write:
        for doc in write():
            print(f"rewrote {doc}")
    bad = problems()
    for line in bad:
        print(line)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
