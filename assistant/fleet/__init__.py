"""Offline analysis of a fleet's logs on Dask: tasks, cache, the fleet table with outliers, the HTML fleet report.

``assistant.fleet.run`` orchestrates (``dask.distributed``), ``task`` is what a worker runs on one log,
``table`` builds the table and its outlier rules, ``fleet_report`` the HTML. Nothing here talks to a vehicle.
"""

from assistant.fleet.run import FleetError, FleetRun, expand_paths, run_fleet
from assistant.fleet.table import RULES, fleet_table, flagged_vehicles, write_table

__all__ = ["FleetError", "FleetRun", "RULES", "expand_paths", "fleet_table", "flagged_vehicles", "run_fleet", "write_table"]
