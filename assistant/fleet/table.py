"""The fleet table (one row per log and axis) and its outlier rules.

pandas holds the table and writes it (CSV; Parquet through pyarrow, typed and compact for
thousands of logs). Outliers are robust z-scores, ``z = (x - median) / s`` with
``s = max(1.4826 MAD, REL_FLOOR |median|, median standard error of x)``:

- **fleet**: each log's b0 and L against every identified log of the same log kind and axis;
- **own history**: against the vehicle's own first ``BASELINE`` identified logs (by date);
- **roll/pitch asymmetry**: ``ln(b0_roll / b0_pitch)`` of each log against the fleet, same rule.

A log is an outlier when ``|z| > Z_MAX``; a vehicle is **flagged** when at least ``MIN_LOGS`` of its logs are
outliers on the same axis and quantity (one odd fit flags nothing), or when an axis is not identified in at least
``MIN_LOGS`` of its logs that identify another axis, where the other vehicles' logs of that kind identify it at least
``ID_RATE`` of the time (the same tests fit everywhere else: a motor that saturates, a model that no longer holds). ``marginal`` (PM < 30 deg or GM < 2
with the gains in force) is reported apart.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

__all__ = ["rows_from_records", "fleet_table", "mark_outliers", "flagged_vehicles", "write_table", "RULES",
           "Z_MAX", "REL_FLOOR", "BASELINE", "MIN_LOGS", "ID_RATE"]

Z_MAX = 3.5  # Iglewicz and Hoaglin's cut for the modified z-score
REL_FLOOR = 0.02  # 2 %: the scale never goes below this fraction of the median (repeatability of a fit)
BASELINE = 3  # logs of a vehicle's own history that define its normal
MIN_LOGS = 2  # outlying logs on one axis and quantity that flag a vehicle
ID_RATE = 0.8  # an axis the fleet identifies this often in logs with tests: failing it repeatedly is a flag
PM_MIN_DEG, GM_MIN = 30.0, 2.0

RULES = (f"robust z = (x - median) / s, s = max(1.4826 MAD, {REL_FLOOR:.0%} of |median|, the median standard error of x); "
         f"a log is an outlier when |z| > {Z_MAX:g} against the fleet (every identified log of the same kind and axis) or "
         f"against its vehicle's own first {BASELINE} identified logs; roll/pitch asymmetry ln(b0_roll/b0_pitch) is "
         f"scored against the fleet the same way; a vehicle is flagged when at least {MIN_LOGS} of its logs are outliers on "
         f"the same axis and quantity, or when an axis is not identified in at least {MIN_LOGS} of its logs that identify another "
         f"axis while the other vehicles' logs of that kind identify it at least {ID_RATE:.0%} of the time. "
         f"Marginal (reported apart): PM < {PM_MIN_DEG:g} deg or GM < {GM_MIN:g} with the gains in force.")

_COLUMNS = ["vehicle", "kind", "date", "file", "axis", "status", "reason", "loop", "structure", "b0", "b0_lo", "b0_hi",
            "b0_se", "a0", "L", "L_lo", "L_hi", "L_se", "fit_r2", "gains", "PM_deg", "GM", "DM_s", "Ms", "IAE_d_pred",
            "IAE_d_source", "proposal", "tracking_rms", "rate_rms", "rate_rms_hf", "test_to_fly", "sysid", "serial",
            "sha256", "seconds", "cached"]


def _num(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def _axis_row(rec: dict[str, Any], axis: str, entry: dict[str, Any], flight: dict[str, Any]) -> dict[str, Any]:
    m = entry.get("model") if "error" not in entry else None
    row: dict[str, Any] = {"axis": axis, "loop": entry.get("loop"), "reason": entry.get("error") or entry.get("design_error")}
    if m:
        b0_ci, L_ci = m.get("b0_ci") or [None, None], m.get("L_ci") or [None, None]
        extra = m.get("extra") or {}
        row.update(structure=m.get("structure"), b0=_num(m["b0"]), b0_lo=_num(b0_ci[0]), b0_hi=_num(b0_ci[1]),
                   b0_se=_num(extra.get("b0_se", (b0_ci[1] - b0_ci[0]) / 3.92 if None not in b0_ci else None)),
                   a0=_num(m.get("a0")), L=_num(m["L"]), L_lo=_num(L_ci[0]), L_hi=_num(L_ci[1]),
                   L_se=_num(extra.get("L_se", (L_ci[1] - L_ci[0]) / 3.92 if None not in L_ci else None)),
                   fit_r2=_num(m.get("fit_r2")))
    f = (flight.get("axes") or {}).get(axis, {})
    margins = f.get("margins") or {}
    row.update(gains=json.dumps(f.get("gains")) if f.get("gains") else None, PM_deg=_num(margins.get("PM_deg")),
               GM=_num(margins.get("GM")), DM_s=_num(margins.get("DM_s")), Ms=_num(margins.get("Ms")),
               tracking_rms=_num((f.get("tracking") or {}).get("rms")), rate_rms=_num((f.get("spectrum") or {}).get("rms")),
               rate_rms_hf=_num((f.get("spectrum") or {}).get("rms_above")),
               test_to_fly=None if f.get("why_not_identified") == "identified" else f.get("test"))
    design = entry.get("design")
    ap = ((rec.get("analysis") or {}).get("arducopter") or {}).get(axis)
    if design:
        row.update(IAE_d_pred=_num(design.get("IAE_d")), IAE_d_source="design (closed loop on the model)",
                   proposal=json.dumps({k: design[k] for k in ("Kp", "Ti", "Td", "beta", "gamma", "N", "alpha", "tau") if k in design}))
    elif isinstance(ap, dict) and ap.get("proposed"):
        d = ap.get("design") or {}
        # Integral action and no overshoot: the integral of the error after a unit load step is Ti/Kp exactly.
        row.update(IAE_d_pred=_num(d["Ti"] / d["Kp"]) if d.get("Kp") else math.nan, IAE_d_source="Ti/Kp of the rate design",
                   proposal=json.dumps(ap["proposed"]))
    elif m:
        row["proposal"] = None
        row["reason"] = row["reason"] or "; ".join(entry.get("notes") or []) or None
    return row


def rows_from_records(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per log and axis; a log without axes (unreadable, failed) is one row with ``axis`` empty."""
    rows = []
    for rec in records:
        base = {k: rec.get(k) for k in ("vehicle", "kind", "date", "file", "status", "sysid", "serial", "sha256", "seconds", "cached")}
        axes = ((rec.get("analysis") or {}).get("axes")) or {}
        if not axes:
            rows.append({**base, "axis": None, "reason": rec.get("reason")})
            continue
        flight = (rec.get("analysis") or {}).get("flight") or {}
        for axis, entry in axes.items():
            rows.append({**base, **_axis_row(rec, axis, entry, flight)})
    return rows


def _scale(x: np.ndarray, se: np.ndarray) -> tuple[float, float]:
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med)))
    floor_se = float(np.nanmedian(se)) if np.isfinite(se).any() else 0.0
    return med, max(1.4826 * mad, REL_FLOOR * abs(med), floor_se)


def mark_outliers(df: Any) -> Any:
    """Add ``z_fleet_<q>``, ``z_own_<q>`` for q in b0, L, ``z_asym`` and ``outlier`` (text: what is off) to the table."""
    import pandas as pd

    df = df.copy()
    for col in ("z_fleet_b0", "z_own_b0", "z_fleet_L", "z_own_L", "z_asym", "asym"):
        df[col] = np.nan
    ok = df["b0"].notna() if "b0" in df else pd.Series(False, index=df.index)
    for q in ("b0", "L"):
        se_col = f"{q}_se"
        for (_kind, _axis), g in df[ok].groupby(["kind", "axis"]):
            if len(g) >= 3:
                med, s = _scale(g[q].to_numpy(float), g[se_col].to_numpy(float))
                df.loc[g.index, f"z_fleet_{q}"] = (g[q] - med) / s
            for _veh, h in g.groupby("vehicle"):
                h = h.sort_values("date")
                base = h.iloc[:BASELINE]
                if len(base) >= 2:
                    med, s = _scale(base[q].to_numpy(float), base[se_col].to_numpy(float))
                    df.loc[h.index, f"z_own_{q}"] = (h[q] - med) / s
    # roll/pitch asymmetry per log
    ident = df[ok & df["axis"].isin(["roll", "pitch"])]
    piv = ident.pivot_table(index="file", columns="axis", values="b0", aggfunc="first")
    if {"roll", "pitch"} <= set(piv.columns):
        ratio = np.log(piv["roll"] / piv["pitch"]).dropna()
        kinds = df.drop_duplicates("file").set_index("file")["kind"]
        for _kind, files in ratio.groupby(kinds.reindex(ratio.index)):
            if len(files) >= 3:
                med = float(np.median(files))
                mad = float(np.median(np.abs(files - med)))
                s = max(1.4826 * mad, REL_FLOOR)  # ln-ratio: 2 % is 0.02
                z = (files - med) / s
                for f, zv in z.items():
                    sel = (df["file"] == f) & df["axis"].isin(["roll", "pitch"])
                    df.loc[sel, "z_asym"] = zv
                    df.loc[sel, "asym"] = float(np.exp(files[f]))
    out = []
    for _, r in df.iterrows():
        what = [f"{name} {q} z={r[col]:+.1f}" for q in ("b0", "L") for name, col in (("fleet", f"z_fleet_{q}"), ("own", f"z_own_{q}"))
                if pd.notna(r[col]) and abs(r[col]) > Z_MAX]
        if pd.notna(r["z_asym"]) and abs(r["z_asym"]) > Z_MAX and r["axis"] == "roll":
            what.append(f"roll/pitch asymmetry {r['asym']:.3f} z={r['z_asym']:+.1f}")
        out.append("; ".join(what))
    df["outlier"] = out
    df["marginal"] = (df["PM_deg"] < PM_MIN_DEG) | (df["GM"] < GM_MIN)
    return df


def flagged_vehicles(df: Any) -> dict[str, list[str]]:
    """Vehicles with at least :data:`MIN_LOGS` outlying logs on one axis and quantity: ``{vehicle: [why...]}``."""
    flags: dict[str, list[str]] = {}
    for veh, g in df.groupby("vehicle"):
        why = []
        for axis, h in g.groupby("axis"):
            for q in ("b0", "L"):
                for name in ("fleet", "own"):
                    col = f"z_{name}_{q}"
                    n = int((h[col].abs() > Z_MAX).sum())
                    if n >= MIN_LOGS:
                        why.append(f"{axis} {q} off its {'fleet' if name == 'fleet' else 'own history'} in {n} of {len(h)} logs "
                                   f"(median z {h.loc[h[col].abs() > Z_MAX, col].median():+.1f})")
        why += _unidentified(df, g)
        asym = g[(g["axis"] == "roll") & (g["z_asym"].abs() > Z_MAX)]
        if len(asym) >= MIN_LOGS:
            why.append(f"roll/pitch asymmetry in {len(asym)} logs (b0 ratio {asym['asym'].median():.3f})")
        if why:
            flags[str(veh)] = why
    return flags


def _unidentified(df: Any, g: Any) -> list[str]:
    """The axes of one vehicle's logs ``g`` that fail where the fleet's same tests identify them (see module doc)."""
    why = []
    tested = set(df.loc[df["b0"].notna(), "file"])  # logs with at least one identified axis: they had tests
    for (kind, axis), h in g[g["file"].isin(tested)].groupby(["kind", "axis"]):
        # the rest of the fleet: the vehicle's own failures do not lower the rate it is judged against
        fleet = df[(df["kind"] == kind) & (df["axis"] == axis) & df["file"].isin(tested) & ~df["file"].isin(g["file"])]
        rate = float(fleet["b0"].notna().mean()) if len(fleet) >= 3 else 0.0
        n = int(h["b0"].isna().sum())
        if rate >= ID_RATE and n >= MIN_LOGS:
            why.append(f"{axis} not identified in {n} of {len(h)} logs with tests, where the other vehicles' identify it "
                       f"{rate:.0%} of the time")
    return why


def fleet_table(records: Iterable[dict[str, Any]]) -> Any:
    """The fleet table as a pandas DataFrame, sorted by vehicle, date, file and axis, outliers marked."""
    import pandas as pd

    df = pd.DataFrame(rows_from_records(records))
    for col in _COLUMNS:
        if col not in df:
            df[col] = None
    for col in ("b0", "b0_lo", "b0_hi", "b0_se", "a0", "L", "L_lo", "L_hi", "L_se", "fit_r2", "PM_deg", "GM", "DM_s", "Ms",
                "IAE_d_pred", "tracking_rms", "rate_rms", "rate_rms_hf", "seconds"):
        df[col] = pd.to_numeric(df[col], errors="coerce")
    df = df[_COLUMNS].sort_values(["vehicle", "date", "file", "axis"], na_position="last", kind="stable").reset_index(drop=True)
    return mark_outliers(df)


def write_table(df: Any, out_dir: str | Path, stem: str = "fleet") -> dict[str, str]:
    """``<stem>.csv`` and ``<stem>.parquet`` in ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv, parquet = out / f"{stem}.csv", out / f"{stem}.parquet"
    df.to_csv(csv, index=False)
    df.astype({"sysid": "Float64", "cached": "boolean", "marginal": "boolean"}).to_parquet(parquet, index=False)
    return {"csv": str(csv), "parquet": str(parquet)}
