"""Plots of a design (matplotlib, Agg backend): step responses, Bode of the loop with margins, trade-off curve.

Plotting only: every number comes from the numerics modules.
"""

from __future__ import annotations

import numpy as np

__all__ = ["save_design_plots"]


def save_design_plots(des, path: str, *, compare: list[dict] | None = None) -> str:
    """Write a PNG with the predicted responses, the Bode plot and (auto designs) the trade-off.

    Parameters
    ----------
    des : tuning.design.Design
    path : str
        Output file (PNG).
    compare : list of dict, optional
        ``classic_tunings`` rows (``method``, ``applicable``, ``pid``) to overlay.

    Returns
    -------
    str
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tuning.margins import loop_frequency_response
    from tuning.pid import PID2DOF
    from tuning.simulate import simulate_closed_loop

    curves = [("proposed", des.pid)]
    for c in compare or []:
        if c.get("applicable") and c.get("pid"):
            curves.append((c["method"], PID2DOF(**c["pid"])))
    has_tradeoff = des.search is not None and bool(des.search.tradeoff)
    fig, axes = plt.subplots(4 + has_tradeoff, 1, figsize=(8, 15 + 3 * has_tradeoff))
    ax_y, ax_u, ax_mag, ax_ph = axes[0], axes[1], axes[2], axes[3]
    for name, pid in curves:
        sim = simulate_closed_loop(des.model, pid, scenario=des.evaluation.scenario)
        ax_y.plot(sim.t, sim.y, label=name)
        ax_u.plot(sim.t, sim.u, label=name)
    ax_y.plot(sim.t, sim.r, "k:", label="set-point")
    ax_y.set_ylabel("y (rad)")
    ax_y.set_title(f"{des.model.describe()}: set-point step, disturbance step at "
                   f"{des.evaluation.scenario.d_time:.3g} s (true delay)")
    ax_y.legend()
    ax_u.set_ylabel("u (V)")
    ax_u.set_xlabel("t (s)")
    for name, pid in curves:
        w, Lj = loop_frequency_response(des.model, pid)
        ax_mag.semilogx(w, 20 * np.log10(np.abs(Lj)), label=name)
        ph = np.degrees(np.unwrap(np.angle(Lj)))
        ax_ph.semilogx(w, ph - 360.0 * np.ceil(ph[0] / 360.0), label=name)  # low-frequency phase in (-360, 0]
    m = des.margins
    ax_mag.axhline(0.0, color="k", lw=0.5)
    ax_ph.axhline(-180.0, color="k", lw=0.5)
    if np.isfinite(m.wc):
        ax_mag.axvline(m.wc, color="k", ls=":")
        ax_ph.axvline(m.wc, color="k", ls=":")
    ax_mag.set_ylabel("|L| (dB)")
    ax_mag.set_title(f"loop PID_y F G e^(-Ls): PM {m.pm_deg:.1f} deg at {m.wc:.3g} rad/s, "
                     f"GM lower {m.gm_lower:.3g} / upper {m.gm_upper:.3g}, DM {m.dm_s:.3g} s")
    ax_mag.legend()
    ax_ph.set_ylabel("arg L (deg)")
    ax_ph.set_ylim(-720.0, 0.0)
    ax_ph.set_xlabel("w (rad/s)")
    if has_tradeoff:
        ax = axes[4]
        rows = des.search.tradeoff
        T = np.array([r["T"] for r in rows])
        ax.plot(T, [r["PM_deg"] for r in rows], "o-", label="PM (deg)")
        ax.plot(T, [100 * (r["mu_bar"] or np.nan) for r in rows], "s-", label="100 mu_bar")
        ax.plot(T, [1000 * r["IAE_d"] for r in rows], "^-", label="1000 IAE_d")
        ax.axvline(des.T, color="k", ls="--", label=f"chosen T = {des.T:.3g} s")
        ax.set_xscale("log")
        ax.set_xlabel("T (s)")
        ax.legend()
        ax.set_title("trade-off: disturbance rejection vs robustness")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
