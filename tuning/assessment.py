"""Evaluate any 2-DOF PID on a model: margins (true delay), mu_bar (Theorem 1), simulated indices."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from identification.models import PlantModel
from tuning.errors import InfeasibleError, LmiSolveError
from tuning.lmi import LmiResult, Uncertainty, mu_bar
from tuning.margins import DEFAULT_QUANTIZATION_DEG, Margins, loop_margins
from tuning.pid import PID2DOF
from tuning.simulate import Scenario, SimIndices, default_scenario, indices, simulate_closed_loop

__all__ = ["Evaluation", "evaluate", "DEFAULT_TAU_MIN"]

#: Below this phase margin (deg) or above this Ms a design is flagged in ``warnings``.
WARN_PM_DEG = 30.0
WARN_MS = 2.0
#: Lag given to an improper lead (alpha > 0, tau = 0): the on-board control period, as the SITL does.
DEFAULT_TAU_MIN = 0.01


@dataclass
class Evaluation:
    """Everything mavtune reports about one controller on one model.

    Attributes
    ----------
    model : PlantModel
    pid : PID2DOF
        The controller evaluated (after realising an improper F, see ``warnings``).
    margins : Margins
    lmi : LmiResult or None
        ``None`` when Theorem 1 gave no certificate; ``lmi_error`` says why.
    delta : float
    sim : SimIndices
    scenario : Scenario
    warnings : list of str
    """

    model: PlantModel
    pid: PID2DOF
    margins: Margins
    lmi: LmiResult | None
    lmi_error: str | None
    delta: float
    sim: SimIndices
    scenario: Scenario
    warnings: list[str] = field(default_factory=list)

    @property
    def mu_bar(self) -> float | None:
        return None if self.lmi is None else self.lmi.mu_bar

    def to_dict(self) -> dict:
        """The JSON contract (docs/architecture.md) for ``evaluate`` (plus extras)."""
        m, s = self.margins, self.sim
        out: dict[str, Any] = dict(self.pid.to_dict())
        out.update(
            IAE=s.IAE, ITAE=s.ITAE, RMSE=s.RMSE, TV=s.TV, IAE_d=s.IAE_d,
            GM=m.gm_paper, PM_deg=m.pm_deg, DM_s=m.dm_s, mu_bar=self.mu_bar, delta=self.delta,
            GM_lower=m.gm_lower, GM_upper=m.gm_upper, GM_lower_dB=m.gm_lower_db, GM_upper_dB=m.gm_upper_db,
            Ms=m.ms, Mt=m.mt, noise_gain=m.noise_gain,
            hf_gain=m.hf_gain, effort_noise_V=m.effort_noise_V, quantization_deg=m.quantization_deg,
            stable=m.stable, wc=m.wc,
            ITAE_d=s.ITAE_d, RMSE_d=s.RMSE_d, TV_setpoint=s.TV_setpoint, TV_disturbance=s.TV_disturbance,
            overshoot_pct=s.overshoot_pct, settling_s=s.settling_s, u_peak=s.u_peak,
            lmi_error=self.lmi_error, scenario=self.scenario.to_dict(), model=self.model.to_dict(),
            warnings=list(self.warnings),
        )
        return out


def evaluate(
    model: PlantModel,
    pid: PID2DOF,
    *,
    delta: float = 1.0,
    scenario: Scenario | None = None,
    quantization_deg: float = DEFAULT_QUANTIZATION_DEG,
    uncertainty: Uncertainty | None = None,
    tau_min: float = DEFAULT_TAU_MIN,
    margins: Margins | None = None,
) -> Evaluation:
    """Margins with the true delay, ``mu_bar`` at ``delta`` and the simulated indices of ``pid``.

    Parameters
    ----------
    model : PlantModel
    pid : PID2DOF
        A lead with ``tau = 0`` is realised with ``tau = tau_min`` (noted in ``warnings``).
    delta : float, optional
        H-infinity level of Theorem 1. Default 1.
    scenario : Scenario or None, optional
        Simulation; default :func:`tuning.simulate.default_scenario`.
    quantization_deg : float, optional
        Sensor step for the effort noise, deg. Default 0.04.
    uncertainty : Uncertainty or None, optional
        LMI uncertainty structure; default the paper's.
    tau_min : float, optional
        Lag for an improper F, s. Default 0.01 (the on-board period, as the SITL).
    margins : Margins or None, optional
        ``loop_margins(model, pid, quantization_deg=...)`` when the caller has it already (a proper
        ``pid``); default ``None`` computes it.

    Returns
    -------
    Evaluation
    """
    warnings: list[str] = []
    if not pid.proper:
        pid = pid.realised(tau_min)
        margins = None  # the caller's were for the unrealised controller
        warnings.append(f"F(s) = (alpha s + 1) with tau = 0 is improper: evaluated with tau = {tau_min:g} s")
    if margins is None or margins.quantization_deg != quantization_deg:
        margins = loop_margins(model, pid, quantization_deg=quantization_deg)
    lmi, lmi_error = None, None
    try:
        lmi = mu_bar(model, pid, delta, uncertainty=uncertainty)
    except (InfeasibleError, LmiSolveError) as exc:
        lmi_error = str(exc)
        warnings.append(f"mu_bar not available: {exc}")
    if not margins.stable:
        warnings.append(f"closed loop UNSTABLE with the true delay ({margins.rhp_closed_loop_poles} RHP poles): "
                        "margins, Ms and the simulated indices are not meaningful")
    else:
        if margins.pm_deg < WARN_PM_DEG:
            warnings.append(f"low phase margin {margins.pm_deg:.3g} deg (< {WARN_PM_DEG:g}) with the true delay")
        if margins.ms > WARN_MS:
            warnings.append(f"high maximum sensitivity Ms = {margins.ms:.3g} (> {WARN_MS:g}): poor robustness")
    scenario = scenario or default_scenario(model, pid)
    sim = indices(simulate_closed_loop(model, pid, scenario=scenario))
    return Evaluation(model=model, pid=pid, margins=margins, lmi=lmi, lmi_error=lmi_error, delta=float(delta),
                      sim=sim, scenario=scenario, warnings=warnings)
