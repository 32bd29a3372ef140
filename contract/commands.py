"""Custom MAVLink commands of the hover simulator."""

from __future__ import annotations

# Disturbance injection (simulator only): COMMAND_LONG MAV_CMD_USER_1 with param1 = axis
# number (contract.axes.AXIS_NUMBER), param2 = volts added to that axis's plant input
# (the d(t) of the paper's eq. (1)), param3 = duration in s (0 = until replaced).
# COMMAND_ACK accepted echoes the axis number in result_param2 (docs/interfaces.md).
MAV_CMD_DISTURBANCE = 31010  # MAV_CMD_USER_1
