"""ArduCopter (ArduPilot multirotor): ``ATC_ANG_*_P`` -> ``ATC_RAT_*_P/I/D`` cascade at 400 Hz."""

from assistant.vehicles.arducopter.profile import ArduCopterProfile

PROFILE = ArduCopterProfile

__all__ = ["PROFILE", "ArduCopterProfile"]
