"""Choice of the derivative filter N and the lag tau of F(s) that keep measurement noise in bounds.

The paper's literal choice (``alpha = L``, ``tau = 0``, small ``N``) turns the 0.04 deg
encoder steps into volts of actuator chatter. The high-frequency gain of ``PID_y F`` is
``|Kp| (1 + 1/N) alpha/tau``; one sensor step ``q`` moves u by that times ``q``.
Rule (docs/tuning.md): keep the lead ratio ``alpha/tau`` at most 10 (the realisation
that reproduces the paper's mu_bar) and at most what the effort-noise limit allows;
if even ``alpha/tau = 1`` (no lead) exceeds the limit, raise N.
"""

from __future__ import annotations

from dataclasses import replace

from tuning.pid import PID2DOF

__all__ = ["noise_limited_filters", "PAPER_LEAD_RATIO", "DEFAULT_EFFORT_NOISE_MAX_V", "DEFAULT_N"]

PAPER_LEAD_RATIO = 10.0
#: Largest effort jump per sensor quantization step, V (1/10 of the rig's +-10 V).
DEFAULT_EFFORT_NOISE_MAX_V = 1.0
DEFAULT_N = 0.1


def noise_limited_filters(
    pid: PID2DOF,
    *,
    quantization_rad: float,
    effort_noise_max_V: float = DEFAULT_EFFORT_NOISE_MAX_V,
    N: float | None = None,
    tau: float | None = None,
) -> tuple[PID2DOF, list[str]]:
    """Set N and tau of ``pid`` (Table 1 gains) by the noise rule; user values are kept.

    Parameters
    ----------
    pid : PID2DOF
        Gains from Table 1 (``tau`` = Table 1's ``b1/b0``).
    quantization_rad : float
        Sensor step, rad.
    effort_noise_max_V : float, optional
        Limit on ``hf_gain * quantization``, V. Default 1.
    N, tau : float or None, optional
        Fixed by the user when given.

    Returns
    -------
    (PID2DOF, list of str)
        The controller and notes on what was chosen and why.
    """
    notes: list[str] = []
    n_val = DEFAULT_N if N is None else N
    kq = abs(pid.Kp) * quantization_rad
    pid_hf = kq * ((1.0 + 1.0 / n_val) if pid.Td > 0 else 1.0)
    if N is None and pid.Td > 0 and pid_hf > effort_noise_max_V:
        if kq < effort_noise_max_V:
            n_val = 1.0 / (effort_noise_max_V / kq - 1.0)
            notes.append(f"N raised to {n_val:.3g} to keep the effort noise at {effort_noise_max_V:g} V per sensor step")
        else:
            notes.append(f"effort noise {kq:.3g} V per sensor step from Kp alone exceeds the limit {effort_noise_max_V:g} V")
        pid_hf = kq * ((1.0 + 1.0 / n_val) if pid.Td > 0 else 1.0)
    out = replace(pid, N=n_val)
    if tau is not None:
        return replace(out, tau=tau), notes
    if pid.alpha > 0 and pid.tau == 0.0:
        ratio = min(PAPER_LEAD_RATIO, max(1.0, effort_noise_max_V / pid_hf))
        out = replace(out, tau=pid.alpha / ratio)
        if ratio < PAPER_LEAD_RATIO:
            notes.append(f"lead F(s) limited to alpha/tau = {ratio:.3g} by the effort-noise limit")
    return out, notes
