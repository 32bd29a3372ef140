"""The ``mavtune`` command line: one module per command (``cmd_*.py``), shared options and output helpers."""
