"""The contract between the assistant and the vehicles it talks to: one source of truth.

Both ``assistant`` and ``sitl`` import this package; it imports nothing of the
project and nothing outside the standard library (``tests/test_architecture.py``
checks both). What lives here is what the two sides must agree on:

- :mod:`contract.axes` -- axis names and their MAVLink numbers;
- :mod:`contract.hover_params` -- the hover rig's ``HOV_<AX>_*`` parameters: names,
  units and bounds (the one table both the simulator and the assistant use);
- :mod:`contract.commands` -- custom MAVLink command numbers;
- :mod:`contract.mcap_schemas` -- MCAP topics and their JSON schemas;
- :mod:`contract.signing` -- MAVLink 2 signing: key files and the timestamp base;
- :mod:`contract.attitude` -- quaternion <-> Euler conversions (MAVLink's convention).

The prose of these contracts is docs/interfaces.md.
"""

from contract.attitude import euler_from_quaternion, quaternion_from_euler
from contract.axes import AXES, AXIS_NUMBER, axis_from_number, check_axis
from contract.commands import MAV_CMD_DISTURBANCE
from contract.hover_params import (
    HOVER_AXIS_PREFIX,
    HOVER_GAINS,
    HoverGainSpec,
    hover_param_name,
    hover_param_names,
    hover_spec,
)
from contract.mcap_schemas import SCHEMA_OF_TOPIC, SCHEMAS, TOPICS, json_schema, register_topics
from contract.signing import SIGNING_EPOCH_S, read_signing_key, signing_timestamp

__all__ = [
    "AXES",
    "AXIS_NUMBER",
    "HOVER_AXIS_PREFIX",
    "HOVER_GAINS",
    "HoverGainSpec",
    "MAV_CMD_DISTURBANCE",
    "SCHEMAS",
    "SCHEMA_OF_TOPIC",
    "SIGNING_EPOCH_S",
    "TOPICS",
    "axis_from_number",
    "check_axis",
    "euler_from_quaternion",
    "hover_param_name",
    "hover_param_names",
    "hover_spec",
    "json_schema",
    "quaternion_from_euler",
    "read_signing_key",
    "register_topics",
    "signing_timestamp",
]
