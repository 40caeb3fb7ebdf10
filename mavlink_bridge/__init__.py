"""Autopilot and ground-station links: PX4 simulator MAVLink API, ArduPilot SITL JSON, monitoring.

The links convert units and frames at the edge; the plant never imports this package.
"""
import sitl  # noqa: F401  (first: it points numba's cache at a folder keyed by the compiled sources)
