"""PX4 multicopters: the profile (light: the registry imports it), the SIH peer (``peer``), the parameter
table (``parameters``), the flight (``flight``), the ULog (``ulog``), the rate-plant fit (``ident``), the
firmware's cascade (``firmware``) and the session's vehicle (``vehicle``)."""

from assistant.vehicles.px4.profile import Px4Profile

PROFILE = Px4Profile

__all__ = ["PROFILE", "Px4Profile"]
