"""Step data: the sampled signals of one axis, as every reader returns them, and the helpers the readers share."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from identification.exceptions import IdentificationError, LogReadError

__all__ = ["AXES", "LOOPS", "StepData", "from_arrays", "wanted_axes"]

AXES = ("roll", "pitch", "yaw")
LOOPS = ("angle", "rate")  #: what ``y`` measures: the attitude angle (rad) or the body rate (rad/s)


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
    loop : {"angle", "rate"}, optional
        What ``y`` measures: the attitude angle in rad (``u`` drives the angle
        loop's plant, e.g. ``b0/s^2``) or the body rate in rad/s (``u`` is the
        rate controller's output, plant ``b0/(s + a0)``). Default ``"angle"``.
    units : str, optional
        Units and log fields the reader used, for the report, e.g.
        ``"u = RATE.ROut (normalized -1..1); y = RATE.R (deg/s -> rad/s)"``.
        Default ``""``.
    segments : tuple of (float, float), optional
        Time spans (s) the data may be fitted in (the vehicle armed and in
        the air, one flight mode); empty = all the data. Default ``()``.
    excluded : tuple of (float, float, str), optional
        Spans left out and why (``"before arming"``, ``"on the ground"``,
        ``"mode change"``...). Default ``()``.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray | None = None
    d: np.ndarray | None = None
    axis: str = "roll"
    source: str = ""
    loop: str = "angle"
    units: str = ""
    segments: tuple = ()
    excluded: tuple = ()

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
        if self.loop not in LOOPS:
            raise IdentificationError(f"loop must be one of {', '.join(LOOPS)}, got {self.loop!r}")
        spans = []
        for item in self.segments:
            try:
                t0, t1 = (float(v) for v in item)
            except (TypeError, ValueError):
                raise IdentificationError(f"segments must be (t0, t1) pairs in s, got {item!r}") from None
            if not t1 > t0:
                raise IdentificationError(f"segment end must be after its start, got {t0:g}:{t1:g}")
            spans.append((t0, t1))
        object.__setattr__(self, "segments", tuple(spans))
        object.__setattr__(self, "excluded", tuple((float(a), float(b), str(why)) for a, b, why in self.excluded))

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
        segments = tuple((max(a, t0), min(b, t1)) for a, b in self.segments if min(b, t1) > max(a, t0))
        return dataclasses.replace(self, t=self.t[keep], u=self.u[keep], y=self.y[keep], r=pick(self.r), d=pick(self.d),
                                   segments=segments)

    @property
    def y_unit(self) -> str:
        """``rad`` for the angle loop, ``rad/s`` for the rate loop."""
        return "rad" if self.loop == "angle" else "rad/s"


def wanted_axes(axis: str | None) -> tuple[str, ...]:
    """The axes a reader should return for its ``axis`` argument (``None``/``"all"``: every axis)."""
    if axis is None or axis == "all":
        return AXES
    if axis not in AXES:
        raise LogReadError(f"axis must be one of roll, pitch, yaw, all; got {axis!r}")
    return (axis,)


def from_arrays(t, u, y, r=None, d=None, axis: str = "roll", source: str = "", **meta: Any) -> StepData:
    """Step data from arrays (see :class:`StepData` for units and ``meta``: ``loop, units, segments,
    excluded``); samples are sorted by time and repeated time stamps keep their first sample."""
    t = np.asarray(t, dtype=float)
    order = np.argsort(t, kind="stable")
    t_sorted = t[order]
    _, first = np.unique(t_sorted, return_index=True)
    pick = order[first]
    take: Callable[[Any], Any] = lambda a: None if a is None else np.asarray(a, dtype=float)[pick]  # noqa: E731
    try:
        return StepData(t[pick], take(u), take(y), take(r), take(d), axis, source, **meta)
    except IdentificationError as exc:
        raise LogReadError(f"{source or 'data'}: {exc}") from None
