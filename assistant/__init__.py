"""The assistant: MAVLink link, parameters, step tests, tune session, reports and the CLI."""
