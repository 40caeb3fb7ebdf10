"""Multicopter plant for PX4 and ArduPilot SITL.

Conventions, stated once for the whole project: world frame NED, body frame FRD, attitude as the
quaternion that rotates body vectors into NED, stored (w, x, y, z); SI units everywhere inside.
Simulation time is an integer count of microseconds. Bridges convert at the edge.
"""
__version__ = "0.1.0"
