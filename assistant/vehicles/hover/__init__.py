"""The hover rig (mavtune's own SITL, the paper's 3-DOF hover): the 2-DOF PID on board, ``HOV_*`` gains."""

from assistant.vehicles.hover.profile import HoverProfile

PROFILE = HoverProfile

__all__ = ["PROFILE", "HoverProfile"]
