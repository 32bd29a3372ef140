"""Simulated responses of the candidate models to a logged, delayed input.

The logged effort is held between samples (zero-order hold), so its first
integral is piecewise linear and its second piecewise quadratic: both are
evaluated *exactly* at any time, in particular at ``t - L`` for a delay that
is not a multiple of the sample time. The rational structures are driven by
the (piecewise-linear) first integral through ``s G(s)``, which a first-order
hold discretisation propagates exactly on a uniform grid.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import signal

__all__ = ["HeldInput", "discretize", "free_responses", "filter_first_integral"]


class HeldInput:
    """Exact integrals of a zero-order-held input ``u`` sampled at ``t``.

    Before ``t[0]`` the input is taken as ``u[0]`` (its history is unknown;
    fits absorb the difference in their free initial conditions).

    Parameters
    ----------
    t : ndarray
        Sample times (s), strictly increasing.
    u : ndarray
        Input held from ``t[k]`` to ``t[k+1]``.
    """

    def __init__(self, t: np.ndarray, u: np.ndarray) -> None:
        self.t = t
        self.u = u
        h = np.diff(t)
        # on a uniform time base the sample before each time is arithmetic (searchsorted was a third of a fit)
        self._uniform = h.size > 0 and float(np.ptp(h)) <= 1e-9 * float(np.median(h))
        self._h0 = float(np.median(h)) if h.size else 1.0
        self.c = np.concatenate([[0.0], np.cumsum(u[:-1] * h)])
        self.dd = np.concatenate([[0.0], np.cumsum(self.c[:-1] * h + u[:-1] * h * h / 2.0)])

    @classmethod
    def bridging_gaps(cls, t: np.ndarray, u: np.ndarray, dt: float, *, gap: float = 1.5) -> "HeldInput":
        """A held input whose missing samples are filled in.

        Where two samples are more than ``gap * dt`` apart (lost telemetry), the input
        is linearly interpolated at the missing ``dt`` steps instead of held through the
        gap: holding delays every change by the gap, which biases the fitted delay
        (about -10 ms at 20 % loss of 100 Hz data on the SITL).

        Parameters
        ----------
        t, u : ndarray
            Sample times (s, strictly increasing) and input values.
        dt : float
            Nominal sample interval, s (e.g. the median interval).
        gap : float, default 1.5
            Intervals longer than ``gap * dt`` count as gaps.
        """
        if t.size < 2 or not dt > 0:
            return cls(t, u)
        h = np.diff(t)
        holes = np.flatnonzero(h > gap * dt)
        if holes.size == 0:
            return cls(t, u)
        # at most h/dt - 0.5 steps into a gap of h: every filled sample lies before the next real one
        extra = np.concatenate([t[i] + dt * np.arange(1, int(np.ceil(h[i] / dt - 0.5))) for i in holes])
        t_all = np.concatenate([t, extra])
        order = np.argsort(t_all, kind="stable")
        t_all = t_all[order]
        u_all = np.concatenate([u, np.interp(extra, t, u)])[order]
        return cls(t_all, u_all)

    def _locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._uniform:  # the integrals are continuous: a sample off at a boundary (rounding) changes nothing
            j = np.clip(np.floor((s - self.t[0]) / self._h0).astype(np.intp), 0, self.t.size - 1)
        else:
            j = np.clip(np.searchsorted(self.t, s, side="right") - 1, 0, self.t.size - 1)
        return j, s - self.t[j]

    def value(self, s: np.ndarray) -> np.ndarray:
        """The held input at each ``s`` (input units)."""
        return self.u[self._locate(s)[0]]

    def first(self, s: np.ndarray) -> np.ndarray:
        """``∫ u`` from ``t[0]`` to each ``s`` (input units · s)."""
        j, delta = self._locate(s)
        return self.c[j] + self.u[j] * delta

    def second(self, s: np.ndarray) -> np.ndarray:
        """``∫∫ u`` from ``t[0]`` to each ``s`` (input units · s²)."""
        j, delta = self._locate(s)
        return self.dd[j] + self.c[j] * delta + self.u[j] * delta * delta / 2.0

    def integral(self, s: np.ndarray, k: int) -> np.ndarray:
        """The ``k``-th integral (``k`` in 0..2; 0 is the held value itself) at each ``s``."""
        return (self.value, self.first, self.second)[k](s)


def discretize(den: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """First-order-hold discretisation ``(numd, dend)`` of ``s/den(s)`` at step ``dt`` (s).

    Driven by the first integral of ``u`` it gives ``1/den(s)`` applied to ``u``.
    """
    den = np.asarray(den, dtype=float)
    num = np.zeros(len(den))
    num[-2] = 1.0
    with warnings.catch_warnings():
        # s/den(s) has a leading zero numerator coefficient by construction; scipy warns about it, harmlessly.
        warnings.simplefilter("ignore", signal.BadCoefficients)
        numd, dend, _ = signal.cont2discrete((num, den), dt, method="foh")
    return np.ravel(numd), np.ravel(dend)


def filter_first_integral(sg: tuple[np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Response of ``1/den(s)`` (``sg = discretize(den, dt)``) to the input whose first integral is ``x``.

    ``x`` is sampled uniformly at ``dt`` and linear between samples (exact for
    a held input). The filter starts at rest at ``x[0]`` (shifting ``x`` by a
    constant only changes the free response, which the fits estimate anyway).
    """
    numd, dend = sg
    return signal.lfilter(numd, dend, x - x[0])


def free_responses(sg: tuple[np.ndarray, np.ndarray], n: int) -> np.ndarray:
    """A basis (``n x order``) of the free responses of ``1/den(s)`` on a uniform grid.

    Solutions of the homogeneous recursion of the discretised denominator,
    started by unit impulses at samples 0, 1, ... (independent by construction).
    """
    _, dend = sg
    order = len(dend) - 1
    out = np.empty((n, order))
    for k in range(order):
        impulse = np.zeros(n)
        impulse[min(k, n - 1)] = 1.0
        out[:, k] = signal.lfilter([1.0], dend, impulse)
    return out
