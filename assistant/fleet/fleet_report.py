"""The HTML fleet report: b0 and L per vehicle over time with outliers marked, roll/pitch asymmetry, flags, rules."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from assistant.fleet.table import off
from assistant.report import _img, _num, _page, _pyplot, _table

__all__ = ["figure_trend", "figure_asymmetry", "write_fleet_report"]


def figure_trend(df: Any, kind: str, axis: str, q: str) -> Any | None:
    """``q`` (b0 or L) of every vehicle of ``kind`` on ``axis`` against the date; outlying logs circled red."""
    import pandas as pd

    g = df[(df["kind"] == kind) & (df["axis"] == axis) & df[q].notna()].copy()
    if g.empty:
        return None
    g["when"] = pd.to_datetime(g["date"], utc=True, errors="coerce")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for veh, h in g.groupby("vehicle"):
        h = h.sort_values("when")
        lo, hi = h[f"{q}_lo"].to_numpy(float), h[f"{q}_hi"].to_numpy(float)
        y = h[q].to_numpy(float)
        yerr = np.vstack([np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)]) if np.isfinite(lo).all() and np.isfinite(hi).all() else None
        ax.errorbar(h["when"], y, yerr=yerr, fmt="-o", ms=2.5, lw=0.8, alpha=0.7, label=str(veh))
        bad = h[off(h, "fleet", q) | off(h, "own", q)]
        if not bad.empty:
            ax.plot(bad["when"], bad[q], "o", mfc="none", mec="red", ms=9, mew=1.5)
    unit = {"b0": "b0 (per unit effort)", "L": "L (s)"}[q]
    ax.set_ylabel(unit)
    ax.set_title(f"{kind} {axis}: {q} per vehicle over time (red circles: outliers)")
    ax.grid(alpha=0.3)
    if g["vehicle"].nunique() <= 12:
        ax.legend(fontsize=6, ncol=4)
    fig.autofmt_xdate()
    return fig


def figure_asymmetry(df: Any, kind: str) -> Any | None:
    """b0_roll / b0_pitch per log and vehicle of ``kind``; outliers red."""
    import pandas as pd

    g = df[(df["kind"] == kind) & (df["axis"] == "roll") & df["asym"].notna()].copy()
    if g.empty:
        return None
    g["when"] = pd.to_datetime(g["date"], utc=True, errors="coerce")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3))
    for veh, h in g.groupby("vehicle"):
        h = h.sort_values("when")
        ax.plot(h["when"], h["asym"], "-o", ms=2.5, lw=0.8, alpha=0.7, label=str(veh))
    bad = g[g["z_asym"].abs() > g["asym_cut"]]
    if not bad.empty:
        ax.plot(bad["when"], bad["asym"], "o", mfc="none", mec="red", ms=9, mew=1.5)
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_ylabel("b0 roll / b0 pitch")
    ax.set_title(f"{kind}: roll/pitch asymmetry (red circles: outliers)")
    ax.grid(alpha=0.3)
    fig.autofmt_xdate()
    return fig


def write_fleet_report(path: str | Path, df: Any, flags: Mapping[str, list[str]], summary: Mapping[str, Any], rules: str) -> Path:
    """Write the fleet report; ``summary`` is the run's JSON (counts, files, timing)."""
    path = Path(path)
    logs = df.drop_duplicates("file")
    counts = logs["status"].value_counts().to_dict()
    parts = [f"<p>{len(logs)} logs of {logs['vehicle'].nunique()} vehicles, {len(df)} rows; "
             + html.escape(", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))) + f". Computed {summary.get('computed')}, "
             f"from the cache {summary.get('cached')}; {summary.get('workers')} workers, wall {_num(summary.get('wall_s'), '.1f')} s.</p>",
             f"<h2>Outlier rules</h2><p>{html.escape(rules)}</p>", "<h2>Flagged vehicles</h2>"]
    if flags:
        parts.append(_table([[html.escape(v), html.escape("; ".join(why))] for v, why in flags.items()], ["vehicle", "why"]))
    else:
        parts.append("<p>none</p>")
    marginal = df[df["marginal"].fillna(False).astype(bool)]
    if not marginal.empty:
        parts.append("<h2>Marginal with the gains in force</h2>" + _table(
            [[html.escape(str(r.vehicle)), html.escape(str(r.axis)), _num(r.PM_deg, ".1f"), _num(r.GM, ".2f"), html.escape(Path(str(r.file)).name)]
             for r in marginal.itertuples()], ["vehicle", "axis", "PM (deg)", "GM", "log"]))
    for kind in sorted(k for k in df["kind"].dropna().unique()):
        parts.append(f"<h2>{html.escape(str(kind))} logs</h2>")
        for axis in ("roll", "pitch", "yaw"):
            for q in ("b0", "L"):
                parts.append(_img(figure_trend(df, kind, axis, q), f"{kind} {axis} {q}"))
        parts.append(_img(figure_asymmetry(df, kind), f"{kind} asymmetry"))
    bad = logs[~logs["status"].isin(["identified"])]
    if not bad.empty:
        parts.append("<h2>Logs without a model</h2>" + _table(
            [[html.escape(Path(str(r.file)).name), html.escape(str(r.status)), html.escape(str(r.reason or ""))[:400]]
             for r in bad.itertuples()], ["log", "status", "reason"]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_page("mavtune fleet report", parts), encoding="utf-8")
    return path
