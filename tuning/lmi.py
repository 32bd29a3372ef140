"""Theorem 1 (robust exponential stability with H-infinity disturbance rejection) and Remark 4.

The LMI (31) is solved with the sign of its (2,2) block corrected to
``-eps delta^2 I``: that is what the proof's (36) -> (37) gives, and as printed
(``+eps delta^2 I``) it is infeasible for every controller (see docs/tuning.md).

    [ Ab'P + P Ab   P Bb           P Gb   Hb'   eps Cb' ]
    [    *          -eps d^2 I     0      HB'   0       ]
    [    *          *              -rho I 0     0       ]  < 0,  P > 0, eps > 0
    [    *          *              *      -I    0       ]
    [    *          *              *      *     -eps I  ]

Remark 4: ``mu_bar = rho_min^{-1/2}``. The plant is realised as in the paper's
examples: ``G(s)/(Ls + 1)`` in the companion form of eq. (2) (the delay replaced by
a lag), uncertainty ``(Delta_A, Delta_B) = mu G Delta (H_A, H_B)`` with, by default,
``G = [1 ... 1]^T``, ``H_A = [1 ... 1]``, ``H_B = 1``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from identification.models import PlantModel
from tuning.errors import InfeasibleError, LmiSolveError, positive_number
from tuning.pid import PID2DOF

__all__ = ["LmiResult", "Uncertainty", "lmi_plant", "mu_bar"]

# Strictness of the "< 0" and "> 0" (relative to the problem's scale).
_STRICT = 1e-9


@dataclass(frozen=True)
class Uncertainty:
    """Norm-bounded uncertainty structure of eq. (27); ``None`` fields take the paper's all-ones default.

    Parameters
    ----------
    G : array_like (n, 1) or None
    H_A : array_like (1, n) or None
    H_B : float or None
    """

    G: tuple | None = None
    H_A: tuple | None = None
    H_B: float | None = None

    def matrices(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        G = np.ones((n, 1)) if self.G is None else np.asarray(self.G, dtype=float).reshape(n, 1)
        HA = np.ones((1, n)) if self.H_A is None else np.asarray(self.H_A, dtype=float).reshape(1, n)
        HB = np.ones((1, 1)) if self.H_B is None else np.asarray(self.H_B, dtype=float).reshape(1, 1)
        return G, HA, HB


@dataclass(frozen=True)
class LmiResult:
    """Solution of Remark 4.

    Attributes
    ----------
    mu_bar : float
        Largest certified uncertainty size ``rho^{-1/2}``.
    rho, eps : float
        Optimal LMI scalars.
    delta : float
        H-infinity disturbance-rejection level used.
    status, solver : str
        cvxpy status and solver name.
    max_eig : float
        Largest eigenvalue of the LMI matrix at the solution (negative: verified).
    """

    mu_bar: float
    rho: float
    eps: float
    delta: float
    status: str
    solver: str
    max_eig: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def lmi_plant(model: PlantModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Companion-form (A, B, C) of ``G(s)/(Ls + 1)`` as in eq. (2) and the paper's examples.

    For the hover model ``0.1/s^2`` with ``L = 0.12`` this is the paper's
    ``A = [[0,1,0],[0,0,1],[0,0,-8.33]]``, ``B = [0,0,0.833]^T``, ``C = [1,0,0]``.
    """
    den = np.asarray(model.den, dtype=float)
    if model.L > 0:
        den = np.polymul(den, [model.L, 1.0])
    lead = den[0]
    den = den / lead
    n = len(den) - 1
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -den[::-1][:-1]
    B = np.zeros((n, 1))
    B[-1, 0] = model.b0 / lead
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    if model.order == 2 and model.b1 != 0.0:
        C[0, 1] = model.b1 / model.b0
    return A, B, C


def mu_bar(
    model: PlantModel,
    pid: PID2DOF,
    delta: float = 1.0,
    *,
    uncertainty: Uncertainty | None = None,
    solver: str = "CLARABEL",
) -> LmiResult:
    """Remark 4: the largest uncertainty size mu certified by Theorem 1 for ``pid`` on ``model``.

    Parameters
    ----------
    model : PlantModel
    pid : PID2DOF
        Must be proper; its feedback part ``PID_y F`` is the controller (28).
    delta : float, optional
        Prescribed L2 gain from d to y, > 0. Default 1.
    uncertainty : Uncertainty or None, optional
        Structure of eq. (27). Default: the paper's all-ones matrices.
    solver : str, optional
        cvxpy SDP solver. Default ``"CLARABEL"``.

    Returns
    -------
    LmiResult

    Raises
    ------
    InfeasibleError
        The closed loop of the LMI model is unstable, or no mu > 0 is certified at this delta.
    LmiSolveError
        The solver failed or its solution does not satisfy the LMI.
    """
    delta = positive_number("delta", delta)
    A, B, C = lmi_plant(model)
    K = pid.feedback_ss()  # from y to -u: u = -(Cc xc + Dc y), eq. (28) with the sign of (12)
    Ac, Bc, Cc, Dc = (np.asarray(M, dtype=float) for M in (K.A, K.B, K.C, K.D))
    n, nc = A.shape[0], Ac.shape[0]
    G, HA, HB = (uncertainty or Uncertainty()).matrices(n)
    Ab = np.block([[A - B @ Dc @ C, -B @ Cc], [Bc @ C, Ac]])
    Bb = np.vstack([B, np.zeros((nc, 1))])
    Gb = np.vstack([G, np.zeros((nc, 1))])
    Hb = np.hstack([HA - HB @ Dc @ C, -HB @ Cc])
    Cb = np.hstack([C, np.zeros((1, nc))])
    eig = np.linalg.eigvals(Ab)
    if np.max(eig.real) >= 0:
        raise InfeasibleError(
            f"the closed loop of the LMI model (delay as a lag) is unstable (pole {eig[np.argmax(eig.real)]:.3g}): no mu"
        )
    t0 = 1.0 / float(np.sqrt(np.min(np.abs(eig)) * np.max(np.abs(eig))))
    failures = []
    for scaling, strict in _ATTEMPTS:
        try:
            return _solve(Ab, Bb, Gb, Hb, Cb, HB, n, delta, t0, scaling, strict, solver)
        except LmiSolveError as exc:
            failures.append(f"{scaling}: {exc}")
    raise LmiSolveError(f"LMI solver {solver} failed with every scaling ({'; '.join(failures)})")


# Equivalent reformulations tried in turn (the SDP is badly scaled: P reaches 1e6-1e8).
# "full": diagonal state similarity balancing the closed-loop matrices plus a balance of the
# uncertainty channel (G c, H/c); "controller": only the controller states. Both leave the
# problem unchanged mathematically; time is rescaled by t0 in all.
_ATTEMPTS = (("full", _STRICT), ("controller", _STRICT), ("controller", 1e-7), ("none", 0.0))


def _solve(Ab, Bb, Gb, Hb, Cb, HB, n, delta, t0, scaling, strict, solver) -> LmiResult:
    import cvxpy as cp
    import scipy.linalg

    m = Ab.shape[0]
    if scaling == "full":
        big = np.zeros((m + 2, m + 2))
        big[:m, :m], big[:m, m:m + 1], big[:m, m + 1:] = Ab, Bb, Gb
        big[m:m + 1, :m], big[m + 1:, :m] = Cb, Hb
        _, (scale, _perm) = scipy.linalg.matrix_balance(big, permute=False, separate=True)
        d = scale[:m]
    elif scaling == "controller":
        _, (scale, _perm) = scipy.linalg.matrix_balance(Ab, permute=False, separate=True)
        d = np.ones(m)
        d[n:] = scale[n:]
    else:
        d = np.ones(m)
    # x = D x_hat: A -> D^-1 A D, B, G -> D^-1 (.), C, H -> (.) D (mu and delta unchanged).
    Ab = (Ab / d[:, None]) * d[None, :]
    Bb, Gb = Bb / d[:, None], Gb / d[:, None]
    Hb, Cb = Hb * d[None, :], Cb * d[None, :]
    if scaling == "full":
        c = math.sqrt(np.linalg.norm(Hb) / np.linalg.norm(Gb))  # G Delta H = (G c) Delta (H / c)
        Gb, Hb, HB = Gb * c, Hb / c, HB / c
    # Rescale time by t0 (closed-loop speed ~ 1): A, B and G scale by t0, mu and delta do not.
    Ab, Bb, Gb = Ab * t0, Bb * t0, Gb * t0

    k = m + 4

    def lmi(P: np.ndarray, eps: float, rho: float) -> np.ndarray:
        """The matrix of LMI (31), sign corrected, for numeric P, eps, rho."""
        M = np.zeros((k, k))
        M[:m, :m] = Ab.T @ P + P @ Ab
        M[:m, m:m + 1] = P @ Bb
        M[:m, m + 1:m + 2] = P @ Gb
        M[:m, m + 2:m + 3] = Hb.T
        M[:m, m + 3:m + 4] = eps * Cb.T
        M[m, m] = -eps * delta**2
        M[m, m + 2] = HB[0, 0]
        M[m + 1, m + 1] = -rho
        M[m + 2, m + 2] = -1.0
        M[m + 3, m + 3] = -eps
        upper = np.triu(M, 1)
        return np.diag(np.diag(M)) + upper + upper.T

    # M is affine in x = (upper triangle of P, eps, rho): build it as M0 + sum_i x_i M_i so that
    # cvxpy canonicalises one matrix product instead of a block expression (5x faster).
    iu = np.triu_indices(m)
    n_p = len(iu[0])

    def unpack(x: np.ndarray) -> tuple[np.ndarray, float, float]:
        P = np.zeros((m, m))
        P[iu] = x[:n_p]
        return P + np.triu(P, 1).T, float(x[n_p]), float(x[n_p + 1])

    M0 = lmi(*unpack(np.zeros(n_p + 2)))
    basis = np.stack([(lmi(*unpack(e)) - M0).ravel() for e in np.eye(n_p + 2)], axis=1)
    p_basis = np.stack([unpack(e)[0].ravel() for e in np.eye(n_p + 2)], axis=1)
    x = cp.Variable(n_p + 2)
    M_expr = M0 + cp.reshape(basis @ x, (k, k), order="C")
    P_expr = cp.reshape(p_basis @ x, (m, m), order="C")
    prob = cp.Problem(
        cp.Minimize(x[n_p + 1]),
        [(M_expr + M_expr.T) / 2 << -strict * np.eye(k), (P_expr + P_expr.T) / 2 >> strict * np.eye(m), x[n_p] >= strict],
    )
    try:
        with warnings.catch_warnings():
            # "Solution may be inaccurate": the solution is verified below instead.
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=solver)
    except cp.error.SolverError as exc:
        raise LmiSolveError(f"solver failed: {str(exc).split('.')[0]}") from None
    if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        raise InfeasibleError(f"Theorem 1 is infeasible for this controller at delta={delta:g}: no robustness certificate")
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or x.value is None:
        raise LmiSolveError(f"status {prob.status!r}")
    P_val, eps_val, rho_val = unpack(np.asarray(x.value))
    if not rho_val > 0:
        raise LmiSolveError(f"status {prob.status!r} with rho = {rho_val:.3g}")
    Mv = lmi(P_val, eps_val, rho_val)
    max_eig = float(np.max(np.linalg.eigvalsh(Mv)))
    p_min = float(np.min(np.linalg.eigvalsh(P_val)))
    if max_eig > 1e-6 * max(1.0, float(np.max(np.abs(Mv)))) or p_min <= 0 or not eps_val > 0:
        raise LmiSolveError(f"solution not verified (largest LMI eigenvalue {max_eig:.3g}, min eig P {p_min:.3g}, status {prob.status})")
    return LmiResult(mu_bar=rho_val**-0.5, rho=rho_val, eps=eps_val, delta=delta, status=prob.status, solver=f"{solver} ({scaling} scaling)", max_eig=max_eig)
