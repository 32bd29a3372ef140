"""What the session's vehicle of every cascade autopilot does alike: verified pushes, read-back, restore, the log.

:class:`CascadeVehicle` is the shared part of ``ArduCopterVehicle`` and ``Px4Vehicle``: the gains
are the profile's parameter values, pushed and restored through :class:`assistant.params.GainSets`
and recorded in the session's MCAP log. A subclass sets ``link``, ``backup_path``, ``profile``,
``flight`` (its flight object: ``params``, ``telemetry.t``, ``make_safe()``), ``gains``, ``recorder``,
``restore_budget_s``, ``close_problems`` and ``on_tick``, and flies its own tests.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from assistant.link import Link, LinkError
from assistant.params import GainSets, ParamError, RestoreError, RestoreReport, WritePlan
from assistant.recorder import McapRecorder

__all__ = ["CascadeVehicle"]


class CascadeVehicle:
    """The ``VehicleLike`` methods a cascade autopilot's vehicle shares (see module doc)."""

    link: Link
    backup_path: Path
    profile: Any
    flight: Any
    gains: GainSets | None
    recorder: McapRecorder | None
    restore_budget_s: float
    close_problems: list[str]
    on_tick: Callable[[], None] | None

    def event(self, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(self._t(), text)

    def push(self, plan: WritePlan, label: str = "tuned") -> None:
        """Store ``plan.goal`` as the set ``label`` and write it in its (checked) order, each verified."""
        sets = self._gains()
        for axis, values in plan.goal.items():
            sets.store(label, axis, values)
        previous = dict(sets.known)
        self._tick()
        stored = sets.push(plan)
        self._log_params(stored, previous)
        self.event(f"pushed gain set {label!r} for {','.join(plan.goal)} in {len(plan.steps)} checked writes")

    def known_gains(self, axis: str) -> dict[str, float] | None:
        """The values of ``axis`` the vehicle last confirmed (no traffic); ``None`` when one is unknown."""
        return None if self.gains is None else self.gains.known_gains(axis)

    @property
    def restore_command(self) -> str:
        """The command that finishes a restore from this session's backup."""
        return f"mavtune params restore --file {self.backup_path} --connect {self.link.url}"

    def read_gains(self, axes: Iterable[str]) -> dict[str, dict[str, float]]:
        """The values of each axis's parameters as the vehicle reads them back."""
        client = self._flight().params
        return {axis: {n: float(v) for n, v in client.get_many(list(self.profile.param_names(axis))).items()}
                for axis in axes}

    def restore(self, safe: Any = None) -> RestoreReport:
        """Torque step off, level or hold, then every changed gain back in a safe order, read back (its own budget).

        Raises
        ------
        RestoreError
            Naming every parameter not (known to be) at its original value, with the report.
        """
        flight = self._flight()
        for p in flight.make_safe():
            self.close_problems.append(f"make safe: {p}")
        try:
            report = self._gains().restore(safe, deadline_s=self.restore_budget_s)
        except RestoreError as exc:
            self.event(f"restore incomplete: {exc}")
            raise
        self.event("original gains restored (read back)")
        return report

    def check(self) -> None:
        self.link.check()

    def _t(self) -> float:
        """The vehicle time now (its latest ATTITUDE), s; 0 before any."""
        t = self.flight.telemetry.t if self.flight is not None else None
        return float(t) if t is not None else 0.0

    def _tick(self) -> None:
        if self.on_tick is not None:
            self.on_tick()

    def _flight(self) -> Any:
        if self.flight is None:
            raise LinkError("vehicle not connected (call connect first)")
        return self.flight

    def _gains(self) -> GainSets:
        if self.gains is None:
            raise ParamError("no backup yet: call backup() before changing any parameter")
        return self.gains

    def _log_params(self, params: Mapping[str, float], previous: Mapping[str, float] | None) -> None:
        if self.recorder is None:
            return
        t = self._t()
        for name, value in params.items():
            prev = None if previous is None else previous.get(name)
            self.recorder.write("/params", t, {"name": name, "value": float(value), "previous": prev, "accepted": True})
