"""The Hover SITL: a simulated 3-DOF hover rig that is a MAVLink vehicle.

Imports nothing of the project; it is reached only over MAVLink.
"""
