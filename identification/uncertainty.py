"""Parameter covariance of a least-squares fit whose residuals are correlated.

Closed-loop residuals are not white (quantization of a slowly moving angle,
unmodelled dynamics), so the textbook ``s² (JᵀJ)⁻¹`` is too optimistic. The
Newey-West (Bartlett-kernel HAC) sandwich estimate stays honest: its lag
window follows the measured residual autocorrelation.

Under a structural misfit (a step test of a process the structure misses) the residual is not noise at all, and the
sandwich measures how the misfit could move the estimate rather than the noise: the SOPTD of the inverse response
``(1 - 2s)/(s+1)^3`` has ``b0`` 51 % uncertain by it while over six noise seeds ``b0`` stays within 0.44-0.47. It is kept: such a
``b0`` is what the structure cannot pin down (docs/identification.md, Limits).
"""

from __future__ import annotations

import numpy as np

__all__ = ["residual_correlation_length", "hac_covariance", "effective_samples"]


def _autocorrelation(e: np.ndarray, max_lag: int) -> np.ndarray:
    e = e - e.mean()
    n = e.size
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(e, nfft)
    acov = np.fft.irfft(spec * np.conj(spec), nfft)[: max_lag + 1]
    return acov / acov[0] if acov[0] > 0 else np.zeros(max_lag + 1)


def residual_correlation_length(e: np.ndarray) -> int:
    """Lags (samples) until the residual autocorrelation first drops below 0.05 (>= 1)."""
    n = e.size
    max_lag = max(1, n // 4)
    rho = _autocorrelation(e, max_lag)
    below = np.nonzero(rho[1:] < 0.05)[0]
    return int(below[0] + 1) if below.size else max_lag


def effective_samples(e: np.ndarray) -> float:
    """``n / (1 + 2 Σ ρ_k)`` over the lags before the autocorrelation first crosses zero."""
    n = e.size
    rho = _autocorrelation(e, max(1, n // 4))
    first_neg = np.nonzero(rho[1:] <= 0.0)[0]
    stop = int(first_neg[0]) + 1 if first_neg.size else rho.size
    return float(n / max(1.0, 1.0 + 2.0 * rho[1:stop].sum()))


def hac_covariance(
    jac: np.ndarray, resid: np.ndarray, rows: list[int] | None = None, bandwidth: int | None = None
) -> tuple[np.ndarray, int]:
    """Newey-West covariance of least-squares parameters.

    Parameters
    ----------
    jac : ndarray, shape (n, p)
        Jacobian of the model output with respect to the parameters at the optimum.
    resid : ndarray, shape (n,)
        Residuals ``y - model`` at the optimum.
    rows : list of int or None, optional
        Parameters whose covariance is wanted. Default ``None``: all.
    bandwidth : int or None, optional
        Lag window in samples. Default ``None``: twice the residual
        correlation length, at least the Newey-West rule ``4 (n/100)^(2/9)``,
        at most ``n/5``.

    Returns
    -------
    cov : ndarray, shape (q, q)
        Covariance of the parameters in ``rows`` (small-sample factor ``n/(n-p)`` included).
    bandwidth : int
        The lag window used.
    """
    n, p = jac.shape
    rows = list(range(p)) if rows is None else list(rows)
    if bandwidth is None:
        rule = int(np.floor(4.0 * (n / 100.0) ** (2.0 / 9.0)))
        bandwidth = min(max(rule, 2 * residual_correlation_length(resid)), max(1, n // 5))
    # (J^T J)^-1 with the columns scaled to unit norm first: unscaled, pinv's cut (1e-15 of the largest eigenvalue)
    # drops a direction the data leave open whenever the columns' units differ enough (an SOPTD's b0, a0 and delay
    # in seconds of a 330 s process: cond(J) 3e7), and reports its parameters as determined (b0 0.1 % for 2400 %)
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0.0] = 1.0
    js = jac / scale
    bread = (np.linalg.pinv(js.T @ js) / scale[:, None] / scale[None, :])[rows]  # (q, p)
    # Sandwich restricted to `rows`: project the scores first, then a lag-weighted sum of their covariances.
    h = (jac * resid[:, None]) @ bread.T  # (n, q)
    if bandwidth <= 64:  # a few lags: products of the shifted scores (BLAS) beat q^2 FFTs of the whole series
        cross = np.stack([h[lag:].T @ h[: n - lag] for lag in range(bandwidth + 1)])
    else:
        nfft = 1 << int(np.ceil(np.log2(2 * n)))
        spec = np.fft.rfft(h, nfft, axis=0)
        cross = np.fft.irfft(spec[:, :, None] * np.conj(spec[:, None, :]), nfft, axis=0)[: bandwidth + 1]
    weights = 1.0 - np.arange(bandwidth + 1) / (bandwidth + 1.0)
    lagged = np.tensordot(weights[1:], cross[1:], axes=(0, 0))
    cov = cross[0] + lagged + lagged.T
    return cov * (n / max(1, n - p)), int(bandwidth)
