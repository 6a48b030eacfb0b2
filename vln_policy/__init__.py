"""Lookahead VLN policy: continuous environment, waypoints, topological map, policy, metrics."""

__version__ = "0.1.0"
