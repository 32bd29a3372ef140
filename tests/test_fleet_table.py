"""The fleet's outlier rules on populations drawn from known distributions (first principles, no logs).

A fleet of 16 vehicles whose b0 spreads 3 % (normal) and L 5 ms, 6 logs each with a fit noise of 0.5 % / 1 ms:
a vehicle with a 20 % weaker b0 (6.7 spreads) is flagged against the fleet, one whose b0 drifts 4 % per log after
its third against its own history, one whose L grows by 20 ms (4 spreads, 20 fit noises) too; over 5 seeds no
healthy vehicle is flagged (the rule: |z| > 3.5 in at least 2 logs; P(|N(0,1)| > 3.5) = 4.7e-4 per log).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from assistant.fleet.table import Z_MAX, flagged_vehicles, mark_outliers, rows_from_records


def _fleet(seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for v in range(16):
        b0_v = 0.1 * (1 + 0.03 * rng.normal())
        L_v = 0.11 + 0.005 * rng.normal()
        for j in range(6):
            b0, L = b0_v, L_v
            if v == 0:
                b0 *= 0.8  # weak motor: every log
            if v == 1 and j >= 3:
                b0 *= (1 - 0.04) ** (j - 2)  # drifting down after the third log
            if v == 2 and j >= 3:
                L += 0.020  # a new filter
            for axis in ("roll", "pitch"):
                rows.append({"vehicle": f"v{v:02d}", "kind": "mcap", "axis": axis, "date": f"2026-03-{j + 1:02d}T00:00:00+00:00",
                             "file": f"v{v:02d}_{j}.mcap", "b0": b0 * (1 + 0.005 * rng.normal()), "b0_se": 0.0005 * b0,
                             "L": L + 0.001 * rng.normal(), "L_se": 0.001, "PM_deg": 40.0, "GM": 3.5})
    return pd.DataFrame(rows)


@pytest.mark.parametrize("seed", range(5))
def test_planted_vehicles_flagged_and_no_healthy_one(seed):
    df = mark_outliers(_fleet(seed))
    flags = flagged_vehicles(df)
    assert {"v00", "v01", "v02"} <= set(flags), flags
    assert set(flags) == {"v00", "v01", "v02"}, f"false positives: {set(flags) - {'v00', 'v01', 'v02'}}"
    assert any("b0 off its fleet" in w for w in flags["v00"])
    assert any("b0 off its own history" in w for w in flags["v01"])
    assert any("L off its own history" in w for w in flags["v02"])
    weak = df[df["vehicle"] == "v00"]
    assert (weak["z_fleet_b0"] < -Z_MAX).all()  # 20 % below a 3 % spread


def test_asymmetry_flags_one_weak_roll_axis():
    df = _fleet(0)
    df = df[df["vehicle"] != "v00"].copy()
    sel = (df["vehicle"] == "v03") & (df["axis"] == "roll")
    df.loc[sel, "b0"] *= 0.85  # roll alone 15 % weaker: ln(0.85) = -0.16, against a spread of 0.7 % (fit noise)
    out = mark_outliers(df)
    flags = flagged_vehicles(out)
    assert any("asymmetry" in w for w in flags["v03"])
    assert np.allclose(out.loc[sel, "asym"], 0.85, rtol=0.03)


def test_an_unreadable_log_is_one_row_with_its_reason():
    rows = rows_from_records([{"file": "x.ulg", "vehicle": "x", "status": "unreadable", "reason": "x.ulg: empty file"}])
    assert rows == [{"vehicle": "x", "kind": None, "date": None, "file": "x.ulg", "status": "unreadable", "sysid": None,
                     "serial": None, "sha256": None, "seconds": None, "cached": None, "axis": None, "reason": "x.ulg: empty file"}]


def test_fleet_report_states_the_rules_and_the_flags(tmp_path):
    from assistant.fleet.fleet_report import write_fleet_report
    from assistant.fleet.table import RULES

    df = mark_outliers(_fleet(1))
    for col in ("status", "reason", "b0_lo", "b0_hi", "L_lo", "L_hi"):
        df[col] = "identified" if col == "status" else np.nan
    flags = flagged_vehicles(df)
    path = write_fleet_report(tmp_path / "fleet.html", df, flags, {"computed": len(df), "cached": 0, "workers": 2, "wall_s": 1.0}, RULES)
    text = path.read_text(encoding="utf-8")
    assert f"|z| &gt; {Z_MAX:g}" in text and "own first 3" in text  # the thresholds, stated
    assert all(f"<td>{v}</td>" in text for v in flags)
    assert text.count("<img") == 5  # mcap: b0 and L of roll and pitch, and the asymmetry


def test_an_axis_that_fails_where_the_fleet_identifies_it_flags_the_vehicle():
    df = _fleet(2)
    df = df[df["vehicle"] != "v00"].copy()
    sel = (df["vehicle"] == "v05") & (df["axis"] == "roll") & df["file"].str.endswith(("_1.mcap", "_4.mcap"))
    df.loc[sel, ["b0", "L"]] = np.nan  # roll not identified in two of its logs; pitch identified in them
    flags = flagged_vehicles(mark_outliers(df))
    assert any("roll not identified in 2 of 6" in w for w in flags["v05"]), flags.get("v05")
