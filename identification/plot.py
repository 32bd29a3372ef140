"""Plot of a fit: measured angle vs the model simulated from the measured input, and the residual.

Kept apart from the numerics; matplotlib is imported only here (Agg backend, file output).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from identification.data import StepData
from identification.fit import DEFAULT_U_LIMIT, model_response
from identification.models import IdentifiedAxis

__all__ = ["plot_fits"]


def plot_fits(
    data: Mapping[str, StepData], fits: Mapping[str, IdentifiedAxis], path: str | Path, *, u_limit: float | None = DEFAULT_U_LIMIT
) -> Path:
    """Write a PNG with, per axis, data vs model (top) and the residual (bottom).

    Parameters
    ----------
    data : mapping of axis to StepData
    fits : mapping of axis to IdentifiedAxis
        Axes present in both are drawn.
    path : str or Path
        Output file (PNG).
    u_limit : float or None, optional
        The actuator limit used in the fit (V). Default 10.

    Returns
    -------
    Path
        The file written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = [a for a in fits if a in data]
    fig, grid = plt.subplots(2, max(1, len(axes)), figsize=(5.5 * max(1, len(axes)), 6), squeeze=False, sharex="col")
    for col, name in enumerate(axes):
        d, f = data[name], fits[name]
        t_model, y_model = model_response(d, f, u_limit=u_limit)
        y_data = np.interp(t_model, d.t, d.y)
        # windows are concatenated: break the lines between them
        gaps = np.nonzero(np.diff(t_model) > 3 * d.dt)[0] + 1
        for seg_t, seg_m, seg_d in zip(np.split(t_model, gaps), np.split(y_model, gaps), np.split(y_data, gaps)):
            grid[0, col].plot(seg_t, np.degrees(seg_d), color="0.3", lw=1.0)
            grid[0, col].plot(seg_t, np.degrees(seg_m), color="tab:blue", lw=1.0, ls="--")
            grid[1, col].plot(seg_t, np.degrees(seg_d - seg_m), color="tab:red", lw=0.8)
        grid[0, col].set_title(f"{name}: {f.model.describe()}  R²={f.fit_r2:.3f}", fontsize=9)
        grid[0, col].legend(["data", "model (simulated from u)"], fontsize=8)
        grid[0, col].set_ylabel("angle (deg)")
        grid[1, col].set_ylabel("residual (deg)")
        grid[1, col].set_xlabel("t (s)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
