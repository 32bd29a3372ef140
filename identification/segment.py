"""Segmentation: find the step tests in a long log."""

from __future__ import annotations

import numpy as np

from identification.data import StepData
from identification.exceptions import IdentificationError

__all__ = ["find_steps", "informative_windows", "setpoint_steps"]


def setpoint_steps(t: np.ndarray, r: np.ndarray, threshold: float | None, settle: float) -> list[int]:
    """Indices where ``r`` starts to leave its held level by more than ``threshold``."""
    span = float(np.ptp(r))
    if span <= 0.0:
        return []
    thr = threshold if threshold is not None else max(0.2 * span, 1e-4)
    dt = float(np.median(np.diff(t)))
    horizon = max(1, int(round(settle / dt)))
    starts: list[int] = []
    k, level = 0, r[0]
    for _ in range(r.size):  # bounded: every pass moves k forward
        away = np.nonzero(np.abs(r[k:] - level) > thr)[0]
        if away.size == 0:
            break
        hit = k + int(away[0])
        # the step began where r last sat on the old level
        back = np.nonzero(np.abs(r[k : hit + 1] - level) <= 0.05 * thr)[0]
        starts.append(k + int(back[-1]) if back.size else hit)
        # new level: where r stops moving (change over `settle` below a tenth of the threshold)
        moving = np.abs(r[hit + horizon :] - r[hit : r.size - horizon]) >= 0.1 * thr if r.size - horizon > hit else np.array([])
        still = np.nonzero(~moving)[0] if moving.size else np.array([], dtype=int)
        if still.size == 0:
            break
        k = hit + int(still[0]) + horizon
        if k >= r.size:
            break
        level = r[k]
    return starts


def _excited_regions(t: np.ndarray, u: np.ndarray, settle: float) -> list[tuple[int, int]]:
    """Index ranges where the rolling spread of ``u`` is well above its quiet level."""
    dt = float(np.median(np.diff(t)))
    w = max(3, int(round(settle / dt)))
    if u.size < 2 * w:
        return []
    csum = np.concatenate([[0.0], np.cumsum(u)])
    csq = np.concatenate([[0.0], np.cumsum(u * u)])
    mean = (csum[w:] - csum[:-w]) / w
    spread = np.sqrt(np.maximum((csq[w:] - csq[:-w]) / w - mean * mean, 0.0))
    quiet = float(np.percentile(spread, 10))
    active = spread > 5.0 * quiet + 1e-12 * max(1.0, float(np.abs(u).max()))
    edges = np.diff(np.concatenate([[0], active.astype(int), [0]]))
    begins, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return [(int(b), int(min(int(e) + w, u.size - 1))) for b, e in zip(begins, ends)]


def find_steps(
    data: StepData,
    *,
    threshold: float | None = None,
    pre: float = 0.5,
    min_length: float = 1.0,
    max_length: float = 20.0,
    settle: float = 0.5,
) -> list[tuple[float, float]]:
    """Windows ``(t0, t1)`` (s) holding one step test each.

    With a set-point ``r`` a step is a change of its held level by more than
    ``threshold``; each window runs from ``pre`` before the step to ``pre``
    before the next (the last as long as the median spacing of the steps;
    at most ``max_length``). Without ``r``, windows are the
    stretches where the rolling spread of ``u`` (over ``settle`` s) exceeds
    five times its quiet (10th percentile) level, padded by ``pre``.

    Parameters
    ----------
    data : StepData
    threshold : float or None, optional
        Set-point change (rad) that counts as a step. Default ``None``: 20 %
        of the set-point's range.
    pre : float, optional
        Lead before each step, s. Default 0.5.
    min_length, max_length : float, optional
        Windows shorter than ``min_length`` s are dropped; longer than
        ``max_length`` s are cut. Defaults 1 and 20.
    settle : float, optional
        Time scale of "held" and of the rolling spread, s. Default 0.5.

    Returns
    -------
    list of (float, float)
        Possibly empty (no steps found).
    """
    for name, value in (("pre", pre), ("min_length", min_length), ("max_length", max_length), ("settle", settle)):
        if not (np.isfinite(value) and value >= 0):
            raise IdentificationError(f"{name} must be a finite number >= 0, got {value!r}")
    if threshold is not None and not threshold > 0:
        raise IdentificationError(f"threshold must be > 0 rad, got {threshold!r}")
    t = data.t
    if data.r is not None and np.ptp(data.r) > 0:
        starts = [float(t[i]) for i in setpoint_steps(t, data.r, threshold, settle)]
        # the last test lasts as long as the others (else it runs into whatever the log does next)
        last = float(np.median(np.diff(starts))) if len(starts) > 1 else max_length
        ends = [s - pre for s in starts[1:]] + [starts[-1] + last - pre] if starts else []
        bounds = [(s - pre, e) for s, e in zip(starts, ends)]
    else:
        return informative_windows(data, settle=settle, min_length=min_length)
    out = []
    for t0, t1 in bounds:
        t0, t1 = max(t0, float(t[0])), min(t1, t0 + max_length, float(t[-1]))
        if t1 - t0 >= min_length:
            out.append((t0, t1))
    if data.segments:  # keep to the usable spans (armed, in the air, one mode)
        out = [w for w in (_clip_to_segments(w, data.segments) for w in out) if w and w[1] - w[0] >= min_length]
    return out


def _clip_to_segments(window: tuple[float, float], segments) -> tuple[float, float] | None:
    t0, t1 = window
    best = None
    for a, b in segments:
        lo, hi = max(t0, a), min(t1, b)
        if hi > lo and (best is None or hi - lo > best[1] - best[0]):
            best = (lo, hi)
    return best


def informative_windows(
    data: StepData, *, settle: float = 0.5, min_length: float = 1.0, u_limit: float | None = None
) -> list[tuple[float, float]]:
    """Windows to fit when the log has no set-point column: the usable spans of the data (its ``segments``,
    or all of it), less stretches where the input sits at ``u_limit``, kept if the effort moves in them.

    The quiet stretches between manoeuvres are kept: they are what pins down a bias and the
    disturbances, and the fit models unrecorded input changes anywhere in a window.
    """
    t, u = data.t, data.plant_input
    spans = list(data.segments) or [(float(t[0]), float(t[-1]))]
    if u_limit is not None:
        sat = np.abs(data.u) >= u_limit * (1.0 - 1e-9)
        cut = []
        for a, b in spans:
            sel = np.flatnonzero((t >= a) & (t <= b))
            edges = np.diff(np.concatenate([[0], sat[sel].astype(int), [0]]))
            start = a
            for i0, i1 in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
                if t[sel[i1 - 1]] - t[sel[i0]] > settle:  # a long saturation: the plant input is unknown there
                    cut.append((start, float(t[sel[i0]])))
                    start = float(t[sel[i1 - 1]])
            cut.append((start, b))
        spans = cut
    excited = _excited_regions(t, u, settle)
    out = []
    for a, b in spans:
        if b - a < min_length:
            continue
        if any(t[i0] < b and t[i1] > a for i0, i1 in excited) or not excited and np.ptp(u[(t >= a) & (t <= b)]) > 0:
            out.append((float(a), float(b)))
    return out
