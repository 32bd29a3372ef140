"""The fleet's outlier rules on populations drawn from known distributions (first principles, no logs).

A fleet of 40 vehicles whose b0 spreads 3 % (normal) and L 5 ms, 6 logs each with a fit noise of 0.5 % / 1 ms:
a vehicle with a 30 % weaker b0 (10 spreads; the fleet cut for 40 vehicles is 6.5) is flagged against the fleet,
one whose b0 drifts 4 % per log after its third against its own history, one whose L grows by 20 ms (4 spreads,
20 fit noises) too; over 5 seeds no healthy vehicle is flagged. The fleet cut itself is checked against a plain
Monte Carlo of its definition, and a healthy vehicle of a fleet drawn like the corpus's (L spread 10 %) at the
edge of what 20 draws give is not flagged where the old rule (|z| > 3.5 against all logs) flagged it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from assistant.fleet.table import P_FALSE, fleet_cut, fleet_false, flagged_vehicles, mark_outliers, rows_from_records

N_VEHICLES = 40


def _fleet(seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for v in range(N_VEHICLES):
        b0_v = 0.1 * (1 + 0.03 * rng.normal())
        L_v = 0.11 + 0.005 * rng.normal()
        for j in range(6):
            b0, L = b0_v, L_v
            if v == 0:
                b0 *= 0.7  # weak motor: every log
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
    assert (weak["z_fleet_b0"] < -weak["fleet_cut"]).all()  # 30 % below a 3 % spread
    assert np.allclose(weak["fleet_cut"], fleet_cut(N_VEHICLES - 1, fleet_false(N_VEHICLES)))


def _plain_cut(m: int, p: float, draws: int, seed: int) -> float:
    """The definition by brute force: the 1 - p quantile of |x - median| / (1.4826 MAD), x and m references N(0, 1)."""
    rng = np.random.default_rng(seed)
    z = []
    for _ in range(draws // 100_000):
        x = rng.normal(size=(100_000, m))
        med = np.median(x, axis=1)
        z.append(np.abs(rng.normal(size=100_000) - med) / (1.4826 * np.median(np.abs(x - med[:, None]), axis=1)))
    return float(np.quantile(np.concatenate(z), 1 - p))


@pytest.mark.parametrize("m", [8, 19])
def test_fleet_cut_is_the_tail_of_the_robust_z_with_m_references(m):
    """1e6 brute-force draws put ~470 beyond the P_FALSE quantile: its sampling error is ~3 %, the tolerance 6 %."""
    assert fleet_cut(m) == pytest.approx(_plain_cut(m, P_FALSE, 1_000_000, seed=m), rel=0.06)
    assert fleet_cut(1) == float("inf") and fleet_cut(m, P_FALSE / 20) > fleet_cut(m) > fleet_cut(m + 10)
    with pytest.raises(ValueError, match="p:"):
        fleet_cut(m, 1.5)


def test_a_healthy_vehicle_at_the_edge_of_the_fleet_spread_is_not_flagged():
    """20 vehicles whose L = 0.11 s x (1 + 0.05 u): 18 at u in [-0.7, 0.7] (a tight draw: 1.4826 MAD of 0.52 spread), one at
    u = +2.6 (1 in 100 vehicles) and one at -2.0. Per-log z against all logs would be about 2.6 / 0.5 = 5 > 3.5 in
    every log; against the other vehicles with the fleet cut (9.6 for 20) it is not flagged."""
    rng = np.random.default_rng(3)
    us = list(np.linspace(-0.7, 0.7, 18)) + [2.6, -2.0]
    rows = []
    for v, u in enumerate(us):
        for j in range(6):
            for axis in ("roll", "pitch"):
                rows.append({"vehicle": f"v{v:02d}", "kind": "mcap", "axis": axis, "date": f"2026-03-{j + 1:02d}T00:00:00+00:00",
                             "file": f"v{v:02d}_{j}.mcap", "b0": 0.1 * (1 + 0.005 * rng.normal()), "b0_se": 5e-5,
                             "L": 0.11 * (1 + 0.05 * u) + 0.0005 * rng.normal(), "L_se": 0.0005, "PM_deg": 40.0, "GM": 3.5})
    df = mark_outliers(pd.DataFrame(rows))
    edge = df[df["vehicle"] == "v18"]
    assert (edge["z_fleet_L"] > 3.5).all() and (edge["z_fleet_L"] < edge["fleet_cut"]).all()
    assert flagged_vehicles(df) == {}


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
    assert "|z| &gt; 3.5" in text and "first 3 identified logs" in text and "9.6 for 20" in text  # the thresholds, stated
    assert all(f"<td>{v}</td>" in text for v in flags)
    assert text.count("<img") == 5  # mcap: b0 and L of roll and pitch, and the asymmetry


def test_an_axis_that_fails_where_the_fleet_identifies_it_flags_the_vehicle():
    df = _fleet(2)
    df = df[df["vehicle"] != "v00"].copy()
    sel = (df["vehicle"] == "v05") & (df["axis"] == "roll") & df["file"].str.endswith(("_1.mcap", "_4.mcap"))
    df.loc[sel, ["b0", "L"]] = np.nan  # roll not identified in two of its logs; pitch identified in them
    flags = flagged_vehicles(mark_outliers(df))
    assert any("roll not identified in 2 of 6" in w for w in flags["v05"]), flags.get("v05")
