"""Table 1 of the paper: the 2-DOF PID equivalent to the UDE controller, per plant structure."""

from __future__ import annotations

from identification.models import PlantModel
from tuning.errors import SpecError, positive_number
from tuning.pid import PID2DOF
from tuning.reference import ReferenceModel

__all__ = ["table1_gains", "iae_d_predicted", "T_from_iae_d"]


def _check_T(T: float) -> float:
    return positive_number("T", T, "T (UDE filter time constant) must be > 0 s")


def table1_gains(model: PlantModel, ref: ReferenceModel, T: float, *, N: float = 0.1, tau: float | None = None) -> PID2DOF:
    """Gains of Table 1 (with gamma = 0) for the model's row.

    Parameters
    ----------
    model : PlantModel
        First order, FOPTD, second order or SOPTD (the double integrator is the SOPTD row).
    ref : ReferenceModel
        Its order must match the plant's.
    T : float
        UDE filter time constant of Q(s) = 1/(Ts + 1), in s, > 0.
    N : float, optional
        Derivative filter factor of eq. (38). Default 0.1 (the paper's hover choice).
    tau : float or None, optional
        Lag of F(s). ``None`` keeps Table 1's ``tau = b1/b0`` (0 for the double
        integrator, which leaves F improper: see ``design``). Default ``None``.

    Returns
    -------
    PID2DOF
    """
    T = _check_T(T)
    if ref.order != model.order:
        raise SpecError(f"reference model order {ref.order} does not match plant order {model.order}")
    b0, a0, L, a0m = model.b0, model.a0, model.L, ref.a0m
    row = model.structure.table1_row
    if row in (1, 2):
        if row == 1:
            Kp = (a0m - a0 + 1.0 / T) / b0
            Td = 0.0
        else:
            Kp = (a0m - a0 + 1.0 / T + L * a0m / T) / b0
            Td = (a0m - a0 + 1.0 / T) * L / (b0 * Kp)
        f_tau, alpha = 0.0, 0.0
    else:
        assert model.a1 is not None and ref.a1m is not None  # second order (orders checked equal above)
        a1, a1m = float(model.a1), float(ref.a1m)
        Kp = (a0m - a0 + a1m / T) / b0
        Td = (a1m - a1 + 1.0 / T) / (b0 * Kp)
        f_tau = model.b1 / b0
        alpha = L if row == 4 else 0.0
    if Kp == 0.0 or Td < 0.0:
        raise SpecError(f"Table 1 gives Kp={Kp:.4g}, Td={Td:.4g} for T={T:g}: choose another T or reference model")
    Ti = Kp * T * b0 / a0m
    if Ti <= 0.0:
        raise SpecError(f"Table 1 gives Ti={Ti:.4g} <= 0 for T={T:g}: choose a smaller T or a faster reference model")
    beta = a0m / (b0 * Kp)
    return PID2DOF(Kp=Kp, Ti=Ti, Td=Td, beta=beta, gamma=0.0, N=N, alpha=alpha, tau=f_tau if tau is None else tau)


def iae_d_predicted(model: PlantModel, ref: ReferenceModel, T: float) -> float:
    """Eq. (25): IAE of the output for a unit step disturbance, ``|b0| T / a0m`` (output units x s)."""
    return abs(model.b0) * _check_T(T) / ref.a0m


def T_from_iae_d(model: PlantModel, ref: ReferenceModel, iae_d: float) -> float:
    """Inverse of eq. (25): the T giving a target ``IAE_d``."""
    return positive_number("iae_d", iae_d) * ref.a0m / abs(model.b0)
