"""Step data: the sampled signals of one axis, as every reader returns them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from identification.errors import IdentificationError

__all__ = ["StepData"]


def _vector(name: str, value: Any, n: int | None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise IdentificationError(f"{name} must be a 1-D array of numbers") from None
    if n is not None and arr.size != n:
        raise IdentificationError(f"{name} has {arr.size} samples, t has {n}")
    if not np.all(np.isfinite(arr)):
        raise IdentificationError(f"{name} contains NaN or infinite values")
    return arr


@dataclass(frozen=True)
class StepData:
    """Sampled closed-loop data of one axis.

    Parameters
    ----------
    t : array_like
        Sample times in s, 1-D and strictly increasing.
    u : array_like
        Controller effort (V on the rig; any consistent unit), applied from
        ``t[k]`` until ``t[k+1]`` (zero-order hold).
    y : array_like
        Measured angle (rad).
    r : array_like or None, optional
        Set-point (rad). Default ``None``.
    d : array_like or None, optional
        Known disturbance added to the plant input (V). The plant input is
        ``u + d``. Default ``None`` (no known disturbance).
    axis : str, optional
        Axis label. Default ``"roll"``.
    source : str, optional
        Where the data came from (file name). Default ``""``.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray | None = None
    d: np.ndarray | None = None
    axis: str = "roll"
    source: str = ""

    def __post_init__(self) -> None:
        t = _vector("t", self.t, None)
        n = t.size
        if n < 2:
            raise IdentificationError(f"t must have at least 2 samples, got {n}")
        if np.any(np.diff(t) <= 0.0):
            raise IdentificationError("t must be strictly increasing")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", _vector("u", self.u, n))
        object.__setattr__(self, "y", _vector("y", self.y, n))
        for name in ("r", "d"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _vector(name, value, n))

    @property
    def plant_input(self) -> np.ndarray:
        """``u + d`` (``d = 0`` where unknown)."""
        return self.u if self.d is None else self.u + self.d

    @property
    def dt(self) -> float:
        """Median sample interval in s."""
        return float(np.median(np.diff(self.t)))

    def __len__(self) -> int:
        return int(self.t.size)

    def select(self, t0: float, t1: float) -> "StepData":
        """The samples with ``t0 <= t <= t1`` (a new StepData)."""
        keep = (self.t >= t0) & (self.t <= t1)
        if np.count_nonzero(keep) < 2:
            raise IdentificationError(f"window {t0:g}:{t1:g} s holds fewer than 2 samples of the data ({self.t[0]:g}..{self.t[-1]:g} s)")
        pick = lambda a: None if a is None else a[keep]  # noqa: E731
        return StepData(self.t[keep], self.u[keep], self.y[keep], pick(self.r), pick(self.d), self.axis, self.source)
