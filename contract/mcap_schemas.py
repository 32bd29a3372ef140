"""MCAP topics and their JSON schemas, written by the simulator's on-board log and the assistant.

JSON message encoding with ``jsonschema`` schemas (so that Foxglove can plot them),
``log_time`` = ``publish_time`` = vehicle time in integer ns, and a ``t`` field
(vehicle time, s) in every message. A reader can rely on these definitions whichever
side wrote the file.
"""

from __future__ import annotations

import json
from typing import Any, Protocol

_NUM: dict[str, Any] = {"type": "number"}
_NUM_OR_NULL: dict[str, Any] = {"type": ["number", "null"]}
_STR: dict[str, Any] = {"type": "string"}

# schema name -> properties. Values the sender could not give as a finite number are null.
SCHEMAS: dict[str, dict[str, dict[str, Any]]] = {
    "mavtune.Attitude": {"t": _NUM, "roll": _NUM_OR_NULL, "pitch": _NUM_OR_NULL, "yaw": _NUM_OR_NULL,
                         "rollspeed": _NUM_OR_NULL, "pitchspeed": _NUM_OR_NULL, "yawspeed": _NUM_OR_NULL},
    "mavtune.AttitudeSetpoint": {"t": _NUM, "roll": _NUM_OR_NULL, "pitch": _NUM_OR_NULL, "yaw": _NUM_OR_NULL},
    "mavtune.AxisControl": {"t": _NUM, "desired": _NUM_OR_NULL, "achieved": _NUM_OR_NULL, "u": _NUM_OR_NULL,
                            "P": _NUM_OR_NULL, "I": _NUM_OR_NULL, "D": _NUM_OR_NULL, "FF": _NUM_OR_NULL,
                            "d": _NUM_OR_NULL},
    # value: the number asked for; a non-finite request is recorded as its text ("nan", "inf").
    "mavtune.ParamSet": {"t": _NUM, "name": _STR, "value": {"type": ["number", "string"]},
                         "previous": _NUM_OR_NULL, "accepted": {"type": "boolean"}},
    "mavtune.Disturbance": {"t": _NUM, "axis": {"type": "string", "enum": ["roll", "pitch", "yaw"]}, "volts": _NUM},
    "mavtune.Event": {"t": _NUM, "source": _STR, "text": _STR},
    "mavtune.Truth": {"t": _NUM, "roll": _NUM, "pitch": _NUM, "yaw": _NUM},
}
# topic -> schema name
SCHEMA_OF_TOPIC: dict[str, str] = {
    "/attitude": "mavtune.Attitude",
    "/setpoint": "mavtune.AttitudeSetpoint",
    "/pid/roll": "mavtune.AxisControl",
    "/pid/pitch": "mavtune.AxisControl",
    "/pid/yaw": "mavtune.AxisControl",
    "/params": "mavtune.ParamSet",
    "/disturbance": "mavtune.Disturbance",
    "/events": "mavtune.Event",
    "/truth": "mavtune.Truth",  # the simulator's true angles (its log only)
}
TOPICS: tuple[str, ...] = tuple(SCHEMA_OF_TOPIC)


def json_schema(name: str) -> bytes:
    """The JSON schema document of schema ``name``, as registered in an MCAP file."""
    try:
        props = SCHEMAS[name]
    except KeyError:
        raise ValueError(f"schema name must be one of {', '.join(SCHEMAS)}, got {name!r}") from None
    return json.dumps({"title": name, "type": "object", "properties": props, "required": ["t"]}).encode("utf-8")


class _McapWriter(Protocol):
    """The two methods of ``mcap.writer.Writer`` that :func:`register_topics` calls."""

    def register_schema(self, name: str, encoding: str, data: bytes) -> int: ...

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int: ...


def register_topics(writer: _McapWriter) -> dict[str, int]:
    """Register every schema and topic on a started MCAP ``writer``; returns topic -> channel id.

    Both the simulator's log and the assistant's recorder call this, so a file from
    either side has the same schemas under the same names.
    """
    schema_ids: dict[str, int] = {}
    channels: dict[str, int] = {}
    for topic, name in SCHEMA_OF_TOPIC.items():
        if name not in schema_ids:
            schema_ids[name] = writer.register_schema(name=name, encoding="jsonschema", data=json_schema(name))
        channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_ids[name])
    return channels
