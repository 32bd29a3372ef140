"""Every tune option is honoured by a vehicle or refused with a reason: never ignored, never replaced.

For each vehicle and each option of ``assistant.vehicles.TUNE_OPTIONS``, the session parts the
vehicle's profile builds (``session_parts``: vehicle, pipeline, config) are built twice, with the
vehicle's defaults and with the option given a value other than its default. The option is
*honoured* when what the session runs with differs and the given value itself is found in it (no
replacement), *refused* when ``resolve_options`` raises ``OptionRefused`` naming the option and the
vehicle. A few options act in the CLI itself for every vehicle alike (``--yes``: the prompt;
``--signing-key``: the link; ``--log-dir``/``--no-report``: files): they are checked there
(``tests/test_e2e_tune.py``) and listed here, so a new option cannot slip through unlisted.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import pytest

from assistant.link import Link
from assistant.vehicles import PROFILES, TUNE_OPTIONS, OptionRefused, by_name
from assistant.vehicles.tune_options import GENERIC_DEFAULTS
from cli.cmd_tune import given_options, session_config

# Consumed by the CLI for every vehicle, before or around the session (not by the vehicle's parts).
CLI_ONLY = {"yes"}

# A value other than every vehicle's default, per option.
GIVEN: dict[str, Any] = {
    "axes": "roll,pitch", "no_fly": True, "land_between": True, "pilot_on_sticks": True, "settling": 0.77, "delta": 1.3, "T": "0.41", "method": "paper",
    "robust": False, "amplitude_deg": 3.3, "disturbance": 0.0, "disturbance_test": "engine", "envelope_deg": 17.5, "sequential": True,
    "force": True, "pm_min": 33.0, "dm_min": 0.0123, "gm_min": 2.7, "ms_max": 1.55, "noise_max": 0.66,
    "max_prediction_error": 0.31, "prefer": "tracking", "rate": 37.0, "timeout": 321.0, "connect_timeout": 4.5,
    "restore_budget": 7.5, "dry_run": True, "yes": True,
}


def _needs(dest: str) -> dict[str, Any]:
    """Options a given value needs beside it to be valid (``--T VALUE`` fixes the paper's design)."""
    return {"method": "paper"} if dest == "T" else {}


def _fingerprint(parts: Any) -> str:
    """What the session runs with: the config, the vehicle's and the pipeline's settings."""
    vehicle = {k: v for k, v in vars(parts.vehicle).items()
               if isinstance(v, (int, float, str, bool, tuple)) or k in ("plan",)}
    pipeline = getattr(parts.pipeline.design, "__self__", None)
    settings = {k: v for k, v in vars(pipeline).items() if k in ("settings", "force", "yaw_settling", "noise_max")} if pipeline else {}
    return repr((parts.config, sorted(vehicle.items(), key=lambda kv: kv[0]), settings))


def _build(profile: Any, given: dict[str, Any], tmp_path: Path) -> Any:
    options = profile.resolve_options({**{o.dest: None for o in TUNE_OPTIONS}, **given})
    options["given"] = frozenset(given)
    config, settings = session_config(options)
    link = Link("udpout:127.0.0.1:9")  # never opened: the parts are only built
    return profile.session_parts(link, options, config, settings, backup_path=tmp_path / "b.json",
                                 log_path=tmp_path / "l.mcap")


def _contains(text: str, value: Any) -> bool:
    """The given value appears in the fingerprint (as given, or in the unit the vehicle uses)."""
    if isinstance(value, bool):
        return True  # a flag: the difference is the evidence
    if isinstance(value, float):
        forms = [repr(value), repr(math.radians(value)), repr(round(value, 6))]
        return any(f in text for f in forms) or f"{value:g}" in text
    if isinstance(value, str) and "," in value:
        return all(part in text for part in value.split(","))
    try:
        return repr(float(value)) in text
    except ValueError:
        return str(value) in text


def test_every_option_has_a_test_value():
    assert set(GIVEN) == {o.dest for o in TUNE_OPTIONS}
    assert set(GENERIC_DEFAULTS) == set(GIVEN)


@pytest.mark.parametrize("name", list(PROFILES))
@pytest.mark.parametrize("dest", [o.dest for o in TUNE_OPTIONS if o.dest not in CLI_ONLY])
def test_option_honoured_or_refused(name, dest, tmp_path):
    profile = by_name(name)
    default = profile.tune_defaults.get(dest, GENERIC_DEFAULTS[dest])
    value = (not default) if isinstance(default, bool) else GIVEN[dest]
    if value == default:  # this vehicle's default is the test value: take another
        value = {"axes": "roll"}[dest]
    assert value != default
    if dest in profile.refused_options:
        with pytest.raises(OptionRefused) as info:
            profile.resolve_options({dest: value})
        text = str(info.value)
        assert next(o.flag for o in TUNE_OPTIONS if o.dest == dest) in text and name in text
        assert "(" in text and len(text.splitlines()) == 1  # a reason, one line
        return
    base = _fingerprint(_build(profile, _needs(dest), tmp_path))
    given = _fingerprint(_build(profile, {dest: value, **_needs(dest)}, tmp_path))
    assert given != base, f"{name}: {dest}={value!r} changed nothing the session runs with"
    assert _contains(given, value), f"{name}: {dest}={value!r} not found as given in what the session runs with"


@pytest.mark.parametrize("name", list(PROFILES))
def test_defaults_are_the_vehicles(name, tmp_path):
    """Without options, the vehicle's stated defaults are what the session runs with."""
    profile = by_name(name)
    options = profile.resolve_options({})
    for dest, value in profile.tune_defaults.items():
        assert options[dest] == value


def test_the_cli_parser_leaves_unset_options_unset():
    """``--envelope-deg`` not given is None (the vehicle's default applies), given is the value itself."""
    from cli.cmd_tune import add_tune_options

    p = argparse.ArgumentParser()
    add_tune_options(p)
    unset = given_options(p.parse_args([]))
    assert all(v is None for k, v in unset.items()), {k: v for k, v in unset.items() if v is not None}
    assert given_options(p.parse_args(["--envelope-deg", "15"]))["envelope_deg"] == 15.0
