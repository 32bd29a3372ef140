"""What the tests and the benchmarks share: the harness around the product, not part of it.

- :mod:`testkit.faultproxy`: a seeded fault-injecting UDP proxy on loopback;
- :mod:`testkit.closedloop`: synthetic closed-loop step data with a known truth (identification);
- :mod:`testkit.cli_runs`: ``mavtune`` run as child processes, and what a clean failure is;
- :mod:`testkit.bad_files`: the bad-log corpus, built at run time;
- :mod:`testkit.fuzz`: a raw MAVLink ground station and the seeded fuzz generator;
- :mod:`testkit.fault_sessions`: tune sessions through the fault proxy, judged from the vehicle.

It is imported from the repository root (``python -m pytest``, ``python -m bench.<script>``)
and is not installed with mavtune; no product package imports it (tests/test_architecture.py).
"""
