"""What the session's vehicle of every cascade autopilot does alike: verified pushes, read-back, restore, the log.

:class:`CascadeVehicle` is the shared part of ``ArduCopterVehicle`` and ``Px4Vehicle``: the gains
are the profile's parameter values, pushed and restored through :class:`assistant.params.GainSets`
and recorded in the session's MCAP log. A subclass sets ``link``, ``backup_path``, ``profile``,
``flight`` (its flight object: ``params``, ``telemetry.t``, ``make_safe()``), ``gains``, ``recorder``,
``restore_budget_s``, ``close_problems``, ``on_tick``, ``on_phase`` and ``link_report`` (empty), and flies
its own tests.

**A lost link.** The vehicle's own GCS failsafe lands or returns it (the subclass checks before
take-off that it will). The restore then first waits, within ``restore_budget_s``, for the link
to come back; once back, it restores only if :meth:`CascadeVehicle.safe_state` says the vehicle
is disarmed or landing/returning by itself, and otherwise reads back and says what the vehicle
holds. A link that never comes back ends in a :class:`~assistant.params.RestoreError` stating,
per parameter, the last value the vehicle confirmed.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, NoReturn

from assistant.link import Link, LinkError, LinkLostError, LinkTimeoutError
from assistant.params import GainSets, ParamError, RestoreError, RestoreReport, WritePlan
from assistant.recorder import McapRecorder

__all__ = ["CascadeVehicle"]


def same_value(a: float, b: float) -> bool:
    """Equal as the vehicle stores them (float32)."""
    return bool(struct.pack("<f", float(a)) == struct.pack("<f", float(b)))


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
    on_phase: Callable[[str], None] | None
    #: What happened to the link in the restore (``lost``, ``back``, the vehicle's state then); the subclass
    #: starts it empty, :meth:`restore` fills it.
    link_report: dict[str, Any]

    def safe_state(self, heartbeat: Any) -> tuple[bool, str]:
        """``(safe, words)``: whether the vehicle of ``heartbeat`` is disarmed or landing/returning by itself.

        The subclass decodes its own flight modes; the default trusts nothing but disarmed.
        """
        armed = bool(heartbeat.base_mode & 128)
        return (not armed, "armed" if armed else "disarmed")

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
        lost, heartbeat = self._await_link()
        if lost:
            safe_now, state = self.safe_state(heartbeat)
            self.link_report.update(back=True, vehicle=state, restored_after_loss=safe_now)
            self.event(f"link back: the vehicle is {state}")
            if not safe_now:
                self._refuse_in_flight(state)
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

    # --- a lost link ------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        self.event(text)
        if self.on_phase is not None:
            self.on_phase(text)

    def _await_link(self) -> tuple[bool, Any]:
        """``(was_lost, heartbeat)``: a fresh HEARTBEAT, waiting within the restore budget if the link is lost.

        Raises
        ------
        RestoreError
            The link did not come back within the budget (the per-parameter state, by the last
            confirmed values, is in the message and the report).
        """
        end = time.monotonic() + self.restore_budget_s
        lost, told = self.link.lost, False
        probe = (self.link.lost_after + 1.0) * self.link.heartbeat_period  # silent this long: the link counts as lost
        while True:
            if lost and not told:
                told = True
                self.link_report.update(lost=True, back=False)
                self._say(f"link lost: waiting up to {self.restore_budget_s:g} s (--restore-budget) for it to come "
                          "back, while the vehicle's own failsafe acts")
            left = end - time.monotonic()
            if left <= 0:
                break
            if self.link.lost:
                lost = True
                try:
                    self.link.wait_alive(left)
                except LinkLostError:
                    if end - time.monotonic() > 0.1:  # closed, or the transport failed: it never comes back
                        break
                    continue
            try:
                return lost, self.link.wait("HEARTBEAT", timeout=min(max(left, 0.01), probe))
            except (LinkLostError, LinkTimeoutError):
                lost = True
        self.link_report.update(lost=True, back=False)
        self._raise_state(f"the link did not come back within the {self.restore_budget_s:g} s restore budget", None)

    def _refuse_in_flight(self, state: str) -> NoReturn:
        """The link is back but the vehicle flies on its own: read back what it holds and stop there."""
        names = list(self.parameter_state())
        try:
            now = self._flight().params.get_many(names)
        except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
            self.close_problems.append(f"read back after the link came back: {exc}")
            now = None
        self._raise_state(f"the link is back but the vehicle is {state}, not landing or returning by itself: "
                          "no parameter written in flight", now)

    def parameter_state(self, actual: Mapping[str, float] | None = None) -> dict[str, dict[str, Any]]:
        """Per backed-up parameter: ``original``, ``value`` (``actual``, else the last confirmed), ``state``.

        ``state`` is ``original``, ``changed`` or ``unknown`` (no confirmed value).
        """
        gains = self.gains
        if gains is None or "original" not in gains.sets:
            return {}
        original: dict[str, float] = {}
        for axis in gains.axes:
            original.update(self.profile.gains_to_params(axis, gains.get("original", axis)))
        original.update(gains.extra_original)
        held = dict(gains.known) if actual is None else dict(actual)
        if actual is None and self.flight is not None:
            # a test's own parameters (SIM_ENGINE_*...) are also written by the flight: its last verified set counts
            latest = {h["name"]: h["value"] for h in self.flight.params.history}
            held.update({n: latest[n] for n in gains.extra_original if n in latest})
        out = {}
        for name, value in original.items():
            got = held.get(name)
            state = "unknown" if got is None else ("original" if same_value(got, value) else "changed")
            out[name] = {"original": value, "value": got, "state": state}
        return out

    def _raise_state(self, why: str, actual: Mapping[str, float] | None) -> NoReturn:
        """Raise the :class:`RestoreError` that says ``why`` and, per parameter, what the vehicle holds."""
        state = self.parameter_state(actual)
        source = "as read back" if actual is not None else "by the last confirmed values"
        changed = [f"{n}={s['value']:.6g} (original {s['original']:.6g})" for n, s in state.items() if s["state"] == "changed"]
        unknown = [n for n, s in state.items() if s["state"] == "unknown"]
        words = (f"{source} the vehicle holds " + (", ".join(changed) if changed else "every parameter at its original")
                 + (f"; unknown: {', '.join(unknown)}" if unknown else "")
                 + (f"; the other {len(state) - len(changed) - len(unknown)} at their original" if changed else ""))
        report = RestoreReport(original={n: s["original"] for n, s in state.items()},
                               actual={n: s["value"] for n, s in state.items()})
        self.event(f"restore not done: {why}; {words}")
        raise RestoreError(f"{why}; {words}", [n for n, s in state.items() if s["state"] != "original"], report)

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
