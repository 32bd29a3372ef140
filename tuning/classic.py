"""Classic PID tuning rules from the same model: Ziegler–Nichols, AMIGO, SIMC, IMC.

Each rule applies only to the process classes it was derived for; otherwise the result has
``applicable=False`` and the reason, never invented numbers. Rules give a 1-DOF PID
(``beta = 1``, derivative on the measurement, ``gamma = 0``) with the same derivative filter
``N`` as the proposed design. Series-form rules (SIMC) are converted to the parallel form.

- Ziegler–Nichols (1942): reaction-curve rule for FOPTD and integrating processes
  (``Kp = 1.2 T/(K L)``, ``Ti = 2L``, ``Td = L/2``); ultimate-gain rule
  (``0.6 Ku``, ``Pu/2``, ``Pu/8``, Ku/Pu with the true delay) for stable second-order
  and integrating-plus-lag processes.
- AMIGO (Åström & Hägglund, 2004): FOPTD ``Kp = (0.2 + 0.45 T/L)/K``,
  ``Ti = (0.4L + 0.8T) L/(L + 0.1T)``, ``Td = 0.5 L T/(0.3L + T)``; integrating
  ``Kp = 0.45/(k L)``, ``Ti = 8L``, ``Td = 0.5L``; second order via Skogestad's half rule.
- SIMC (Skogestad, 2003) with ``tau_c = theta``: FOPTD PI, SOPTD PID, integrating PI,
  integrating-plus-lag PID and the double-integrating rule ``Kc = 1/(4 k'' (tau_c + theta)^2)``,
  ``tau_I = tau_D = 4 (tau_c + theta)``.
- IMC (Rivera, Morari & Skogestad, 1986), ``lambda = max(theta, 0.1 T)``: FOPTD
  ``Kp = (2T + L)/(K (2 lambda + L))``, ``Ti = T + L/2``, ``Td = T L/(2T + L)``; SOPTD
  ``Kp = (T1 + T2)/(K (lambda + L))``, ``Ti = T1 + T2``, ``Td = T1 T2/(T1 + T2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from identification.models import PlantModel
from tuning.errors import SpecError
from tuning.pid import PID2DOF

__all__ = ["ClassicTuning", "classic_tunings", "imc_at", "METHODS", "process_class", "simc_at"]

METHODS = ("zn", "amigo", "simc", "imc")
_N = 0.1


@dataclass(frozen=True)
class ClassicTuning:
    """One rule's result.

    Attributes
    ----------
    method : str
    applicable : bool
    reason : str
        Why not applicable, or which form of the rule was used.
    pid : PID2DOF or None
    """

    method: str
    applicable: bool
    reason: str
    pid: PID2DOF | None = None

    def to_dict(self) -> dict:
        return {"method": self.method, "applicable": self.applicable, "reason": self.reason,
                "pid": None if self.pid is None else self.pid.to_dict()}


def process_class(model: PlantModel) -> tuple[str, dict]:
    """Classify the model: ``foptd``, ``integrating``, ``soptd``, ``integrating_lag``, ``double_integrator``,
    ``unstable``, ``oscillatory`` or ``zero`` (second order with a numerator zero), with its parameters."""
    L = model.L
    if model.order == 1:
        if model.a0 > 0:
            return "foptd", {"K": model.b0 / model.a0, "T": 1.0 / model.a0, "L": L}
        if model.a0 == 0:
            return "integrating", {"k": model.b0, "L": L}
        return "unstable", {}
    if model.b1 != 0.0:
        return "zero", {}
    assert model.a1 is not None  # second order
    a0, a1 = model.a0, float(model.a1)
    if a0 == 0 and a1 == 0:
        return "double_integrator", {"k": model.b0, "L": L}
    if a0 == 0 and a1 > 0:
        return "integrating_lag", {"k": model.b0 / a1, "T2": 1.0 / a1, "L": L}
    if a0 > 0 and a1 > 0:
        disc = a1 * a1 - 4 * a0
        if disc < -1e-9 * a1 * a1:  # relative tolerance: a double pole must not read as complex by rounding
            return "oscillatory", {}
        root = math.sqrt(max(disc, 0.0))
        p1, p2 = (a1 - root) / 2, (a1 + root) / 2
        return "soptd", {"K": model.b0 / a0, "T1": 1.0 / p1, "T2": 1.0 / p2, "L": L}
    return "unstable", {}


def _ultimate(model: PlantModel) -> tuple[float, float] | None:
    """Ultimate gain and period of P control with the true delay (first phase crossing of -180 deg), or None."""
    from scipy.optimize import brentq

    def response(w):
        return np.polyval(model.num, 1j * w) / np.polyval(model.den, 1j * w)

    w = np.logspace(-4, 4, 4000)
    ph = np.unwrap(np.angle(response(w))) - w * model.L
    idx = np.nonzero((ph[:-1] > -math.pi) & (ph[1:] <= -math.pi))[0]
    if not len(idx):
        return None
    i = idx[0]
    offset = ph[i] - (np.angle(response(w[i])) - w[i] * model.L)  # the unwrapping's 2 pi k

    def phase_plus_pi(x: float) -> float:
        return float(np.angle(response(x)) - x * model.L + offset + math.pi)

    w180 = brentq(phase_plus_pi, w[i], w[i + 1])
    return 1.0 / abs(response(w180)), 2 * math.pi / w180


def _pid(Kp: float, Ti: float, Td: float = 0.0) -> PID2DOF:
    return PID2DOF(Kp=Kp, Ti=Ti, Td=Td, beta=1.0, gamma=0.0, N=_N)


def _series_to_parallel(Kc: float, tI: float, tD: float) -> PID2DOF:
    return _pid(Kc * (1 + tD / tI), tI + tD, tI * tD / (tI + tD))


def _na(method: str, why: str) -> ClassicTuning:
    return ClassicTuning(method, False, why)


def _zn(cls: str, p: dict, model: PlantModel) -> ClassicTuning:
    if cls in ("foptd", "integrating"):
        if p["L"] <= 0:
            return _na("zn", "the reaction-curve rule needs a delay (L > 0)")
        a = p["K"] * p["L"] / p["T"] if cls == "foptd" else p["k"] * p["L"]
        return ClassicTuning("zn", True, "reaction-curve rule", _pid(1.2 / a, 2 * p["L"], 0.5 * p["L"]))
    if cls in ("soptd", "integrating_lag"):
        u = _ultimate(model)
        if u is None:
            return _na("zn", "P control has no ultimate gain on this model")
        Ku, Pu = u
        return ClassicTuning("zn", True, f"ultimate-gain rule (Ku={Ku:.4g}, Pu={Pu:.4g} s)", _pid(0.6 * Ku, Pu / 2, Pu / 8))
    if cls == "double_integrator":
        return _na("zn", "a double integrator has phase <= -180 deg at every frequency: no ultimate gain, "
                         "and there is no reaction-curve rule for it")
    return _na("zn", f"Ziegler-Nichols rules need a stable or integrating process (this one is {cls})")


def _amigo(cls: str, p: dict) -> ClassicTuning:
    if cls == "soptd":
        cls, p = "foptd", {"K": p["K"], "T": p["T1"] + p["T2"] / 2, "L": p["L"] + p["T2"] / 2}
        how = "FOPTD rule on the half-rule reduction"
    elif cls == "integrating_lag":
        cls, p = "integrating", {"k": p["k"], "L": p["L"] + p["T2"]}
        how = "integrating rule with the lag counted as delay"
    else:
        how = f"{cls} rule"
    if cls == "foptd" and p["L"] > 0:
        K, T, L = p["K"], p["T"], p["L"]
        return ClassicTuning("amigo", True, how, _pid((0.2 + 0.45 * T / L) / K, (0.4 * L + 0.8 * T) / (L + 0.1 * T) * L,
                                                       0.5 * L * T / (0.3 * L + T)))
    if cls == "integrating" and p["L"] > 0:
        return ClassicTuning("amigo", True, how, _pid(0.45 / (p["k"] * p["L"]), 8 * p["L"], 0.5 * p["L"]))
    if cls in ("foptd", "integrating"):
        return _na("amigo", "AMIGO needs a delay (L > 0)")
    return _na("amigo", f"AMIGO covers stable and integrating FOPTD processes only (this one is {cls.replace('_', ' ')})")


def _simc(cls: str, p: dict, tc_factor: float = 1.0) -> ClassicTuning:
    L = p.get("L", 0.0)
    if cls in ("unstable", "oscillatory", "zero"):
        return _na("simc", f"no SIMC rule for this process class ({cls})")
    if L <= 0:
        return _na("simc", "SIMC's default tau_c = theta needs a delay (L > 0)")
    tc = L * tc_factor
    if cls == "foptd":
        K, T = p["K"], p["T"]
        return ClassicTuning("simc", True, "FOPTD PI rule, tau_c = theta", _pid(T / (K * (tc + L)), min(T, 4 * (tc + L))))
    if cls == "soptd":
        K, T1, T2 = p["K"], p["T1"], p["T2"]
        return ClassicTuning("simc", True, "SOPTD PID rule, tau_c = theta",
                             _series_to_parallel(T1 / (K * (tc + L)), min(T1, 4 * (tc + L)), T2))
    if cls == "integrating":
        return ClassicTuning("simc", True, "integrating PI rule, tau_c = theta", _pid(1 / (p["k"] * (tc + L)), 4 * (tc + L)))
    if cls == "integrating_lag" and p["T2"] <= 8 * L:
        return ClassicTuning("simc", True, "integrating-plus-lag PID rule, tau_c = theta",
                             _series_to_parallel(1 / (p["k"] * (tc + L)), 4 * (tc + L), p["T2"]))
    k2 = p["k"] if cls == "double_integrator" else p["k"] / p["T2"]
    how = "double-integrating rule" + ("" if cls == "double_integrator" else " (lag > 8 theta)") + ", tau_c = theta"
    t = 4 * (tc + L)
    return ClassicTuning("simc", True, how, _series_to_parallel(1 / (4 * k2 * (tc + L) ** 2), t, t))


def _imc(cls: str, p: dict, lam_factor: float = 1.0) -> ClassicTuning:
    if cls == "foptd":
        K, T, L = p["K"], p["T"], p["L"]
        lam = max(L, 0.1 * T) * lam_factor
        return ClassicTuning("imc", True, f"FOPTD PID rule, lambda={lam:.4g} s",
                             _pid((2 * T + L) / (K * (2 * lam + L)), T + L / 2, T * L / (2 * T + L)))
    if cls == "soptd":
        K, T1, T2, L = p["K"], p["T1"], p["T2"], p["L"]
        lam = max(L, 0.1 * T1) * lam_factor
        return ClassicTuning("imc", True, f"SOPTD PID rule, lambda={lam:.4g} s",
                             _pid((T1 + T2) / (K * (lam + L)), T1 + T2, T1 * T2 / (T1 + T2)))
    return _na("imc", f"the IMC-PID rules cover stable FOPTD/SOPTD processes only (this one is {cls.replace('_', ' ')})")


def simc_at(model: PlantModel, tc_factor: float) -> PID2DOF:
    """SIMC's PID with ``tau_c = tc_factor * theta`` (1: the rule's default); ``SpecError`` where SIMC does not apply."""
    cls, p = process_class(model)
    c = _simc(cls, p, tc_factor)
    if c.pid is None:
        raise SpecError(c.reason)
    return c.pid


def imc_at(model: PlantModel, lam_factor: float) -> PID2DOF:
    """IMC's PID with ``lambda = lam_factor * max(theta, 0.1 T)`` (1: the default); ``SpecError`` where IMC does not apply."""
    cls, p = process_class(model)
    c = _imc(cls, p, lam_factor)
    if c.pid is None:
        raise SpecError(c.reason)
    return c.pid


def classic_tunings(model: PlantModel, methods=METHODS) -> list[ClassicTuning]:
    """The classic rules ``methods`` (subset of ``zn, amigo, simc, imc``) applied to ``model``."""
    cls, p = process_class(model)
    rules = {"zn": lambda: _zn(cls, p, model), "amigo": lambda: _amigo(cls, p),
             "simc": lambda: _simc(cls, p), "imc": lambda: _imc(cls, p)}
    out = []
    for m in methods:
        if m not in METHODS:
            raise SpecError(f"unknown classic method {m!r} (known: {', '.join(METHODS)})")
        out.append(rules[m]())
    return out
