"""The vehicle-profile interface: everything mavtune knows that is specific to one kind of vehicle.

The tune session (:mod:`assistant.session`) is one state machine for every vehicle;
what differs between the hover rig and an ArduCopter — parameter names, units and
bounds, how a design maps onto the firmware's controller, the loop the firmware
really runs, how an axis is excited and where the data comes from — lives behind
:class:`VehicleProfile`. A profile is chosen from the vehicle's ``HEARTBEAT``
(:func:`assistant.vehicles.detect`) or by name (``--vehicle``).

Gains
-----
A profile speaks of an axis's *gains* as a ``dict[str, float]`` in its own
vocabulary (the hover rig: the ``tuning.PID2DOF`` fields ``Kp, Ti, ...``);
:meth:`VehicleProfile.gains_to_params` turns them into parameter values and
:meth:`VehicleProfile.controller` into the controller the firmware will run, on
which the gate and the prediction are computed.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from assistant.vehicles.tune_options import GENERIC_DEFAULTS, OptionRefused, option
from contract import AXES, check_axis

__all__ = ["ProfileError", "FailsafeRefused", "LinkFailsafe", "VehicleProfile", "SessionParts", "OptionRefused"]


class ProfileError(ValueError):
    """A design cannot be expressed by the vehicle's controller, or a profile is unknown."""


class FailsafeRefused(RuntimeError):
    """The vehicle's own GCS failsafe would not land or return it after a lost link: mavtune does not fly it.

    The message names the parameter, its value and the command that sets it.
    """


@dataclass(frozen=True)
class LinkFailsafe:
    """A vehicle's own reaction to a lost GCS link, as its parameters set it.

    Attributes
    ----------
    action_param : str
        The parameter that chooses the reaction (ArduPilot ``FS_GCS_ENABLE``, PX4 ``NAV_DLL_ACT``).
    value : int
        Its value.
    timeout_param : str
        The parameter of the delay (``FS_GCS_TIMEOUT``, ``COM_DL_LOSS_T``).
    timeout_s : float
        Its value: s of vehicle time without the link before the vehicle acts.
    action : str
        What the vehicle does then, in words.
    lands : bool
        True when that lands or returns the vehicle.
    """

    action_param: str
    value: int
    timeout_param: str
    timeout_s: float
    action: str
    lands: bool

    @classmethod
    def from_params(cls, params: Mapping[str, float], action_param: str, timeout_param: str,
                    actions: Mapping[int, tuple[str, bool]]) -> "LinkFailsafe":
        """Read it from ``params``; ``actions`` maps each value to (what it does, whether it lands or returns)."""
        value = int(params[action_param])
        action, lands = actions.get(value, (f"unknown value {value}", False))
        return cls(action_param, value, timeout_param, float(params[timeout_param]), action, lands)

    def to_dict(self) -> dict[str, Any]:
        return {self.action_param: self.value, self.timeout_param: self.timeout_s, "action": self.action,
                "lands": self.lands}

    def check(self, *, pilot_on_sticks: bool, say: Callable[[str], None], url: str, advice: str) -> None:
        """Say what the vehicle will do on a lost link, or refuse to fly (:class:`FailsafeRefused`).

        ``pilot_on_sticks`` flies anyway, and says so; ``advice`` is the value to set with its meaning
        (e.g. ``"5 land, 1 RTL"``: the first number goes into the printed command).
        """
        name = f"{self.action_param} {self.value}"
        if self.lands:
            say(f"link-loss failsafe: {self.action} after {self.timeout_s:g} s without the link "
                f"({name}, {self.timeout_param} {self.timeout_s:g})")
        elif pilot_on_sticks:
            say(f"link-loss failsafe does not land ({name}): flying because a pilot is on the sticks "
                "(--pilot-on-sticks)")
        else:
            raise FailsafeRefused(
                f"not flying: {self.action_param} is {self.value} ({self.action}), so a lost link would not land or "
                f"return the vehicle; set it with `mavtune params set {self.action_param}={advice.split()[0]} "
                f"--connect {url}` ({advice}; {self.timeout_param} {self.timeout_s:g} s), or give --pilot-on-sticks "
                "if a pilot is on the sticks")


@dataclass
class SessionParts:
    """What a profile builds for one tune session (:meth:`VehicleProfile.session_parts`).

    Attributes
    ----------
    vehicle : object
        The ``assistant.session.VehicleLike`` of this vehicle (not connected yet).
    pipeline : object
        The ``assistant.session.Pipeline`` (identify, design, assess, predict, measure).
    config : object
        The ``assistant.session.SessionConfig`` the session runs with.
    summary : callable
        ``summary() -> dict``: the vehicle's own figures for the JSON (flight time...), after the run.
    """

    vehicle: Any
    pipeline: Any
    config: Any
    summary: Callable[[], dict[str, Any]] = field(default=lambda: {})


class VehicleProfile(ABC):
    """What is vehicle-specific, behind one interface.

    Attributes
    ----------
    name : str
        Short name used by ``--vehicle`` (``hover``...).
    description : str
        One line for the user.
    axes : tuple of str
        Axes the profile can tune.
    structure : str
        Identification structure of the plant the design is made on
        (``identification.fit_axis``: ``di``, ``foptd``...).
    concurrent_tests : bool
        True when one test may excite every axis at once (decoupled axes).
    disturbance_injection : bool
        True when the vehicle accepts the disturbance-injection command
        (``contract.MAV_CMD_DISTURBANCE``): the test then measures load rejection.
    proposes_from_logs : bool
        True when ``mavtune analyze`` proposes this vehicle's gains in its own parameters
        (:meth:`propose_from_log`), so a log of it gets no design in the hover's 2-DOF PID fields.
    """

    name: str = ""
    proposes_from_logs: bool = False
    description: str = ""
    axes: tuple[str, ...] = AXES
    structure: str = "di"
    concurrent_tests: bool = True
    disturbance_injection: bool = False
    #: This vehicle's defaults of tune options whose generic default does not fit it (dest -> value).
    tune_defaults: Mapping[str, Any] = {}
    #: Tune options this vehicle cannot honour when given (dest -> the reason, one clause).
    refused_options: Mapping[str, str] = {}
    #: What ``--disturbance`` means on this vehicle (its unit), for the help and messages.
    disturbance_unit: str = "V"
    #: Why this vehicle cannot take ``--ms-max``/``--noise-max`` per axis (``AXIS=VALUE``; ``options[dest + "_axes"]``),
    #: or ``None`` when it honours them (``config.axis_constraints``, and its gate's per axis).
    per_axis_refused: str | None = "its session holds one rule set for every axis"

    # --- the one factory of a tune session ---------------------------------------------------
    def resolve_options(self, given: Mapping[str, Any]) -> dict[str, Any]:
        """The options a session on this vehicle runs with.

        Parameters
        ----------
        given : mapping
            ``dest -> value`` of the tune options (:data:`assistant.vehicles.tune_options.TUNE_OPTIONS`);
            ``None`` means the user did not give it.

        Returns
        -------
        dict
            Every option: the user's value where given, else this vehicle's default, else the
            generic one.

        Raises
        ------
        OptionRefused
            An option the user gave is one this vehicle cannot honour.
        """
        for dest, value in given.items():
            if value is not None and dest in self.refused_options:
                raise OptionRefused(f"{option(dest).flag}: not available on {self.name} ({self.refused_options[dest]})")
            if value and dest.endswith("_axes") and self.per_axis_refused is not None:
                flag = option(dest[: -len("_axes")]).flag
                raise OptionRefused(f"{flag} AXIS=VALUE: not available on {self.name} ({self.per_axis_refused}); "
                                    f"give one {flag} for every axis")
        out = {**GENERIC_DEFAULTS, **self.tune_defaults}
        out.update({k: v for k, v in given.items() if v is not None})
        return out

    @abstractmethod
    def session_parts(self, link: Any, options: Mapping[str, Any], config: Any, settings: Any, *,
                      backup_path: Path, log_path: Path | None,
                      on_phase: Callable[[str], None] | None = None) -> SessionParts:
        """The vehicle, pipeline and session config of one tune on this vehicle.

        Parameters
        ----------
        link : assistant.link.Link
            The link (open or not).
        options : mapping
            :meth:`resolve_options`'s result.
        config : assistant.session.SessionConfig
            The generic config built from ``options``; the profile may adapt it (and says so).
        settings : assistant.pipeline.DesignSettings
            Design settings built from ``options``.
        backup_path, log_path : Path
            The parameter backup (JSON) and the session log (MCAP; ``None``: none).
        on_phase : callable or None
            Progress lines inside a phase.
        """

    @classmethod
    def writes_log(cls, source: str) -> bool:
        """True if ``source`` is a log file in this vehicle's on-board format (by name/format)."""
        return False

    def propose_from_log(self, source: str, progress: Callable[[str], None] | None = None,
                         identified: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
        """Offline: this vehicle's own parameter proposal for the log file ``source`` (``None``: not its log).

        ``identified``: the rate-loop models ``mavtune analyze`` fitted on the same log, per axis
        (``IdentifiedAxis``); a profile that designs on them shows one model and one delay. Default None.
        """
        return None

    # --- recognising the vehicle ---------------------------------------------------------
    @classmethod
    @abstractmethod
    def matches(cls, autopilot: int, vehicle_type: int) -> bool:
        """True if a ``HEARTBEAT`` with ``autopilot`` (MAV_AUTOPILOT) and ``vehicle_type`` (MAV_TYPE) is this vehicle."""

    # --- parameters ----------------------------------------------------------------------
    @abstractmethod
    def param_names(self, axis: str) -> tuple[str, ...]:
        """Every parameter mavtune may change for ``axis`` (all of them are backed up first)."""

    @abstractmethod
    def bounds(self, name: str) -> tuple[float, float]:
        """Inclusive documented range of parameter ``name``; ``(-inf, inf)`` when it has none."""

    @abstractmethod
    def gains_to_params(self, axis: str, gains: Mapping[str, float]) -> dict[str, float]:
        """Parameter values of ``axis`` for ``gains`` (missing gains are left out)."""

    @abstractmethod
    def params_to_gains(self, axis: str, params: Mapping[str, float]) -> dict[str, float]:
        """The gains of ``axis`` that ``params`` hold (the inverse of :meth:`gains_to_params`)."""

    # --- design --------------------------------------------------------------------------
    @abstractmethod
    def gains_from_design(self, axis: str, design: Any) -> dict[str, float]:
        """Gains that realise ``design`` (a ``tuning.Design``) on this vehicle.

        Raises
        ------
        ProfileError
            The firmware's controller cannot express the design.
        """

    @abstractmethod
    def controller(self, axis: str, gains: Mapping[str, float]) -> Any:
        """The controller (a ``tuning.PID2DOF``) that the firmware runs with ``gains`` on ``axis``.

        Margins, the gate and the predicted response are computed on it, so that
        what is checked is the loop the vehicle will really fly.
        """

    # --- shared helpers ------------------------------------------------------------------
    def all_param_names(self, axes: Iterable[str]) -> list[str]:
        """:meth:`param_names` of every axis in ``axes``, in order."""
        return [name for axis in axes for name in self.param_names(self.check_axis(axis))]

    def check_axis(self, axis: str) -> str:
        """``axis`` if this profile tunes it; ValueError naming the argument otherwise."""
        check_axis(axis)
        if axis not in self.axes:
            raise ValueError(f"axis must be one of {', '.join(self.axes)} on a {self.name} vehicle, got {axis!r}")
        return axis

    def check_params(self, params: Mapping[str, float]) -> list[str]:
        """Problems of ``params`` against the documented bounds (empty list: all finite and in bounds)."""
        problems = []
        for name, value in params.items():
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                problems.append(f"{name}={value!r} is not finite")
                continue
            lo, hi = self.bounds(name)
            if not lo <= value <= hi:
                problems.append(f"{name}={value:.6g} is outside the vehicle bounds [{lo:g}, {hi:g}]")
        return problems

    def check_gains(self, axis: str, gains: Mapping[str, float]) -> list[str]:
        """Problems of ``gains`` for ``axis``: non-finite values, then the parameters' bounds."""
        bad = [f"{k}={v!r} is not finite" for k, v in gains.items()
               if not isinstance(v, (int, float)) or not math.isfinite(v)]
        return bad or self.check_params(self.gains_to_params(axis, gains))
