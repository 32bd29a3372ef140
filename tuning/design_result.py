"""The result of a design (:class:`Design`): its own module so that every design method can build one.

``tuning.design`` dispatches to the methods (``paper``, ``ude-opt``); each returns a
:class:`Design`, which therefore may not live in the dispatcher's module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from identification.models import PlantModel
from tuning.assessment import Evaluation
from tuning.pid import PID2DOF
from tuning.reference import ReferenceModel
from tuning.search import SearchResult

__all__ = ["Design"]


@dataclass
class Design:
    """A design: gains, the T and reference model they came from, and their evaluation.

    Attributes
    ----------
    pid : PID2DOF
    T : float
        UDE filter time constant, s.
    ref : ReferenceModel
    model : PlantModel
    evaluation : Evaluation
        Exactly what ``evaluate(model, pid, delta=...)`` reports for these gains.
    iae_d_predicted : float
        Eq. (25), ``|b0| T / a0m``.
    search : SearchResult or None
        The automatic choice of T (``method="paper"``, ``T="auto"`` only).
    notes : list of str
    method : str
        ``"paper"`` or ``"ude-opt"``.
    optimization : dict or None
        ``ude-opt`` only: structure used (``table1`` or ``free``), constraints met, relaxation,
        binding constraints and corner, per-corner margins, set-point fit, solver figures,
        every seed tried.
    seed : str or None
        ``ude-opt`` only: the starting point the design came from (``table1``, a rule ``zn``,
        ``amigo``, ``simc``, ``imc``, a global-stage point ``grid<i>``, or a given seed's name).
    """

    pid: PID2DOF
    T: float
    ref: ReferenceModel
    model: PlantModel
    evaluation: Evaluation
    iae_d_predicted: float
    search: SearchResult | None = None
    notes: list[str] = field(default_factory=list)
    method: str = "paper"
    optimization: dict | None = None
    seed: str | None = None

    @property
    def margins(self):
        return self.evaluation.margins

    @property
    def mu_bar(self) -> float | None:
        return self.evaluation.mu_bar

    @property
    def delta(self) -> float:
        return self.evaluation.delta

    @property
    def predicted(self) -> dict:
        """Predicted indices: ``IAE_d`` of eq. (25) and the simulated ones."""
        return {"IAE_d": self.iae_d_predicted, **self.evaluation.sim.to_dict()}

    def to_dict(self) -> dict:
        """The design fields of the JSON contract (docs/architecture.md) and extras.

        ``Kp Ti Td beta gamma N alpha tau T a0m a1m IAE_d GM PM_deg DM_s mu_bar delta``.

        ``IAE_d`` is eq. (25)'s prediction; ``IAE_d_sim`` the simulated value; the other
        fields are those of ``evaluate`` for the same gains.
        """
        ev = self.evaluation.to_dict()
        out = {k: ev[k] for k in ("Kp", "Ti", "Td", "beta", "gamma", "N", "alpha", "tau")}
        out.update(T=self.T, a0m=self.ref.a0m, a1m=self.ref.a1m, IAE_d=self.iae_d_predicted)
        for k, v in ev.items():
            if k == "IAE_d":
                out["IAE_d_sim"] = v
            elif k not in out:
                out[k] = v
        out["method"] = self.method
        if self.optimization is not None:
            out["binding"] = list(self.optimization["binding"])
            out["structure"] = self.optimization["structure"]
            out["feasible"] = self.optimization["feasible"]
            out["relaxed"] = list(self.optimization["relaxed"])
            out["seed"] = self.seed
            out["optimization"] = self.optimization
        else:
            out["binding"] = None if self.search is None else self.search.binding
        out["search"] = None if self.search is None else self.search.to_dict()
        out["reference"] = self.ref.to_dict()
        out["notes"] = list(self.notes)
        return out
