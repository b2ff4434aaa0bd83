"""Closed-loop evaluation: controllers, campaigns in the simulator (serial or on Ray), result files and
their reports."""
