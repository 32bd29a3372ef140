"""The fleet table (one row per log and axis) and its outlier rules.

pandas holds the table and writes it (CSV; Parquet through pyarrow, typed and compact for
thousands of logs). Outliers are robust z-scores, ``z = (x - median) / sqrt(s^2 + se_x^2)`` with
``s = max(1.4826 MAD, REL_FLOOR |median|, median standard error of the reference)`` and ``se_x`` the log's own
standard error (a fit that states its L to +-35 ms is no evidence that L moved 100 ms: intervals are compared,
not points):

- **fleet**: each log's b0 and L against the *other vehicles* of the same log kind and axis, one value per
  vehicle (the median of its logs): the population is the vehicles, not the logs (a vehicle's logs share its
  build, they are not independent draws), and a vehicle is never part of its own reference. The median and MAD of
  the others are estimates from few values, and a fleet of ``n`` vehicles is ``n`` tests, so the cut is not
  ``Z_MAX`` but :func:`fleet_cut`: the |z| a healthy vehicle of a normal population exceeds with probability
  ``P_FALSE / n``, where ``P_FALSE = P(|N(0,1)| > Z_MAX)`` — a healthy fleet then has at most the chance ``Z_MAX``
  gives one value with a known scale that *any* of its vehicles is off (9.6 for 20 vehicles, 6.5 for 40, 25 for
  10). With ``Z_MAX`` on each log against all logs, the corpus's 20 hover vehicles (delay spread by their motors'
  10 % time-constant spread) put 5 healthy vehicles off in 5 seeds, every log of them (``bench.fleet_flags``);
- **own history**: against the vehicle's own first ``BASELINE`` identified logs (by date), cut ``Z_MAX``
  (there the scale is the fit's repeatability, ``REL_FLOOR`` or the stated standard error, not a spread
  estimated from three logs);
- **roll/pitch asymmetry**: ``ln(b0_roll / b0_pitch)`` of each log against the other vehicles, as the fleet rule.

A log is an outlier when its |z| passes the cut; a vehicle is **flagged** when at least ``MIN_LOGS`` of its logs
are outliers on the same axis and quantity (one odd fit flags nothing), or when an axis is not identified in at least
``MIN_LOGS`` of its logs that identify another axis, where the other vehicles' logs of that kind identify it at least
``ID_RATE`` of the time (the same tests fit everywhere else: a motor that saturates, a model that no longer holds). ``marginal`` (PM < 30 deg or GM < 2
with the gains in force) is reported apart.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

__all__ = ["rows_from_records", "fleet_table", "mark_outliers", "flagged_vehicles", "off", "write_table", "RULES", "fleet_cut",
           "fleet_false", "Z_MAX", "P_FALSE", "REL_FLOOR", "BASELINE", "MIN_LOGS", "ID_RATE"]

Z_MAX = 3.5  # Iglewicz and Hoaglin's cut for the modified z-score
P_FALSE = 2.0 * 0.5 * math.erfc(Z_MAX / math.sqrt(2.0))  # P(|N(0,1)| > Z_MAX) = 4.65e-4: a healthy vehicle's chance per test
REL_FLOOR = 0.02  # 2 %: the scale never goes below this fraction of the median (repeatability of a fit)
BASELINE = 3  # logs of a vehicle's own history that define its normal
MIN_LOGS = 2  # outlying logs on one axis and quantity that flag a vehicle
ID_RATE = 0.8  # an axis the fleet identifies this often in logs with tests: failing it repeatedly is a flag
PM_MIN_DEG, GM_MIN = 30.0, 2.0

@functools.lru_cache(maxsize=256)
def fleet_cut(m: int, p: float = P_FALSE, draws: int = 100_000, seed: int = 20261224) -> float:
    """The |z| a healthy vehicle exceeds with probability ``p`` when the median and ``1.4826 MAD`` come from ``m`` others.

    On a normal population (the statistic does not depend on its mean and scale): ``draws`` reference sets of ``m``
    values give the median ``med_i`` and scale ``s_i``; a new value ``x ~ N(0, 1)`` has ``P(|x - med_i| > c s_i) =
    Q(c s_i + med_i) + Q(c s_i - med_i)`` exactly (``Q`` the normal tail), so the average over the sets is the
    tail of ``|z|`` with no Monte Carlo noise in the new value (good far in the tail); ``c`` solves ``tail = p``.

    Parameters
    ----------
    m : int
        Reference vehicles; below 2 there is no fleet to compare with and the cut is ``inf``.
    p : float, optional
        Two-sided false-alarm probability. Default :data:`P_FALSE`.
    draws : int, optional
        Reference sets. Default 100,000 (the cut is then good to about 1 %).
    seed : int, optional
        ``numpy.random.default_rng`` seed (the cut is the same on every run). Default 20261224.
    """
    from scipy import optimize, stats

    if int(m) != m:
        raise ValueError(f"m: {m} is not a whole number of vehicles")
    if not 0.0 < p < 1.0:
        raise ValueError(f"p: {p} is not a probability in (0, 1)")
    if draws < 1000:
        raise ValueError(f"draws: {draws} is too few for a tail quantile")
    if m < 2:
        return math.inf
    rng = np.random.default_rng(seed)
    chunk = max(1000, 4_000_000 // int(m))
    med, s = [], []
    for start in range(0, draws, chunk):
        x = rng.normal(size=(min(chunk, draws - start), int(m)))
        mc = np.median(x, axis=1)
        med.append(mc)
        s.append(1.4826 * np.median(np.abs(x - mc[:, None]), axis=1))
    med_a, s_a = np.concatenate(med), np.concatenate(s)

    def excess(log_c: float) -> float:
        c = math.exp(log_c)
        return float(np.mean(stats.norm.sf(c * s_a + med_a) + stats.norm.sf(c * s_a - med_a))) - p

    return math.exp(optimize.brentq(excess, math.log(0.1), math.log(1e12), xtol=1e-6))


def fleet_false(n: int) -> float:
    """Per-vehicle false-alarm probability in a fleet of ``n`` vehicles: ``P_FALSE / n`` (Bonferroni), so that the
    chance that *any* healthy vehicle of the fleet is called off, per kind, axis and quantity, is at most ``P_FALSE``."""
    return P_FALSE / max(int(n), 1)


RULES = (f"robust z = (x - median) / sqrt(s^2 + se^2), s = max(1.4826 MAD, {REL_FLOOR:.0%} of |median|, the median standard "
         f"error of the reference), se the log's own standard error of x. "
         f"Against the fleet: each log's b0 and L against the other vehicles of the same kind and axis (one value per "
         f"vehicle, the median of its logs), an outlier when |z| exceeds the cut for a fleet of n vehicles: the |z| a "
         f"healthy vehicle exceeds with probability {P_FALSE:.2g}/n when the median and MAD come from its n - 1 others, so "
         f"that a healthy fleet has at most a {P_FALSE:.2g} chance (that of |z| > {Z_MAX:g} with a known scale) of any "
         f"vehicle off, per kind, axis and quantity: {fleet_cut(4, fleet_false(5)):.0f} for 5 vehicles, "
         f"{fleet_cut(9, fleet_false(10)):.0f} for 10, {fleet_cut(19, fleet_false(20)):.1f} for 20, "
         f"{fleet_cut(39, fleet_false(40)):.1f} for 40, no comparison below 3. Against its own history: the vehicle's "
         f"first {BASELINE} identified logs, |z| > {Z_MAX:g}. Roll/pitch asymmetry ln(b0_roll/b0_pitch) is scored against "
         f"the other vehicles as the fleet rule. A vehicle is flagged when at least {MIN_LOGS} of its logs are outliers on "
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


def _against_others(x: Any, vehicle: Any, se: Any | None, abs_floor: float | None = None) -> tuple[Any, Any]:
    """Each row's z against the other vehicles (one value each: the median of its rows) and the cut for their number.

    ``se`` is the rows' standard error (its median over the others floors the scale), ``abs_floor`` an absolute
    floor on the scale instead of ``REL_FLOOR |median|`` (for a log ratio).
    """
    import pandas as pd

    per_vehicle = x.groupby(vehicle).median()
    se_vehicle = se.groupby(vehicle).median() if se is not None else None
    z = pd.Series(np.nan, index=x.index)
    cut = pd.Series(np.nan, index=x.index)
    for veh, rows in x.groupby(vehicle):
        others = per_vehicle.drop(veh).to_numpy(float)
        m = len(others)
        if m < 2:
            continue
        med = float(np.median(others))
        mad = float(np.median(np.abs(others - med)))
        floor = abs_floor if abs_floor is not None else REL_FLOOR * abs(med)
        if se_vehicle is not None:
            se_o = se_vehicle.drop(veh).to_numpy(float)
            if np.isfinite(se_o).any():
                floor = max(floor, float(np.nanmedian(se_o)))
        s = max(1.4826 * mad, floor)
        own_se = se[rows.index].fillna(0.0) if se is not None else 0.0
        z[rows.index] = (rows - med) / np.sqrt(s**2 + own_se**2)  # the log's own uncertainty: its interval, not its point
        cut[rows.index] = fleet_cut(m, fleet_false(m + 1))
    return z, cut


def mark_outliers(df: Any) -> Any:
    """Add ``z_fleet_<q>``, ``z_own_<q>`` for q in b0, L, ``z_asym``, their cuts ``fleet_cut`` and ``asym_cut``, and
    ``outlier`` (text: what is off) to the table."""
    import pandas as pd

    df = df.copy()
    for col in ("z_fleet_b0", "z_own_b0", "z_fleet_L", "z_own_L", "fleet_cut", "z_asym", "asym", "asym_cut"):
        df[col] = np.nan
    ok = (df["b0"].notna() & df["L"].notna()) if "b0" in df else pd.Series(False, index=df.index)
    for (_kind, _axis), g in df[ok].groupby(["kind", "axis"]):
        for q in ("b0", "L"):
            z, cut = _against_others(g[q], g["vehicle"], g[f"{q}_se"])
            df.loc[g.index, f"z_fleet_{q}"] = z
            df.loc[g.index, "fleet_cut"] = cut
            for _veh, h in g.groupby("vehicle"):
                h = h.sort_values("date")
                base = h.iloc[:BASELINE]
                if len(base) >= 2:
                    med, s = _scale(base[q].to_numpy(float), base[f"{q}_se"].to_numpy(float))
                    df.loc[h.index, f"z_own_{q}"] = (h[q] - med) / np.sqrt(s**2 + h[f"{q}_se"].fillna(0.0) ** 2)
    # roll/pitch asymmetry per log
    ident = df[ok & df["axis"].isin(["roll", "pitch"])]
    piv = ident.pivot_table(index="file", columns="axis", values="b0", aggfunc="first")
    if {"roll", "pitch"} <= set(piv.columns):
        ratio = np.log(piv["roll"] / piv["pitch"]).dropna()
        logs = df.drop_duplicates("file").set_index("file")
        kinds, vehicles = logs["kind"].reindex(ratio.index), logs["vehicle"].reindex(ratio.index)
        for _kind, files in ratio.groupby(kinds):
            z, cut = _against_others(files, vehicles.reindex(files.index), None, abs_floor=REL_FLOOR)  # ln-ratio: 2 % is 0.02
            for f in files.index:
                sel = (df["file"] == f) & df["axis"].isin(["roll", "pitch"])
                df.loc[sel, "z_asym"] = z[f]
                df.loc[sel, "asym_cut"] = cut[f]
                df.loc[sel, "asym"] = float(np.exp(files[f]))
    out = []
    for _, r in df.iterrows():
        what = []
        for q in ("b0", "L"):
            zf, zo = r[f"z_fleet_{q}"], r[f"z_own_{q}"]
            if pd.notna(zf) and abs(zf) > r["fleet_cut"]:
                what.append(f"fleet {q} z={zf:+.1f} (cut {r['fleet_cut']:.1f})")
            if pd.notna(zo) and abs(zo) > Z_MAX:
                what.append(f"own {q} z={zo:+.1f}")
        if pd.notna(r["z_asym"]) and abs(r["z_asym"]) > r["asym_cut"] and r["axis"] == "roll":
            what.append(f"roll/pitch asymmetry {r['asym']:.3f} z={r['z_asym']:+.1f} (cut {r['asym_cut']:.1f})")
        out.append("; ".join(what))
    df["outlier"] = out
    df["marginal"] = (df["PM_deg"] < PM_MIN_DEG) | (df["GM"] < GM_MIN)
    return df


def off(df: Any, name: str, q: str) -> Any:
    """Rows outlying on ``q`` (b0, L) against ``name`` (``"fleet"``: its cut per row; ``"own"``: ``Z_MAX``)."""
    col = df[f"z_{name}_{q}"].abs()
    return col > (df["fleet_cut"] if name == "fleet" else Z_MAX)


def flagged_vehicles(df: Any) -> dict[str, list[str]]:
    """Vehicles with at least :data:`MIN_LOGS` outlying logs on one axis and quantity: ``{vehicle: [why...]}``."""
    flags: dict[str, list[str]] = {}
    for veh, g in df.groupby("vehicle"):
        why = []
        for axis, h in g.groupby("axis"):
            for q in ("b0", "L"):
                for name in ("fleet", "own"):
                    col = f"z_{name}_{q}"
                    bad = off(h, name, q)
                    n = int(bad.sum())
                    if n >= MIN_LOGS:
                        cut = f", cut {h.loc[bad, 'fleet_cut'].median():.1f}" if name == "fleet" else ""
                        why.append(f"{axis} {q} off its {'fleet' if name == 'fleet' else 'own history'} in {n} of {len(h)} logs "
                                   f"(median z {h.loc[bad, col].median():+.1f}{cut})")
        why += _unidentified(df, g)
        asym = g[(g["axis"] == "roll") & (g["z_asym"].abs() > g["asym_cut"])]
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
