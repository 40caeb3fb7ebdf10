"""Multicopter plant for PX4 and ArduPilot SITL.

Conventions, stated once for the whole project: world frame NED, body frame FRD, attitude as the
quaternion that rotates body vectors into NED, stored (w, x, y, z); SI units everywhere inside.
Simulation time is an integer count of microseconds. Bridges convert at the edge.
"""
import hashlib
import os
import re
from pathlib import Path

__version__ = "0.1.0"


_NUMBA_IMPORT = re.compile(rb"^\s*(from numba|import numba)\b", re.MULTILINE)


def _numba_cache_dir() -> Path:
    """A numba cache folder per version of the compiled modules of sitl and mavlink_bridge.

    numba's cache=True checks only the source file of the function it loads, not the functions it
    calls from other modules, so a cached kernel would keep an edited frame or propeller model; a
    folder keyed by the hash of every module that imports numba cannot go stale (and editing a module
    without compiled code, even one whose comments name numba, recompiles nothing)."""
    digest = hashlib.sha1()
    root = Path(__file__).parent.parent
    for path in sorted([*root.joinpath("sitl").glob("*.py"), *root.joinpath("mavlink_bridge").glob("*.py")]):
        source = path.read_bytes()
        if _NUMBA_IMPORT.search(source):           # a module that only names numba compiles nothing
            digest.update(path.name.encode())
            digest.update(source)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "sitl-multicopter" / f"numba-{digest.hexdigest()[:16]}"


os.environ.setdefault("NUMBA_CACHE_DIR", str(_numba_cache_dir()))
