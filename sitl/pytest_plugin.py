"""pytest fixtures for flight tests against a real autopilot SITL (registered as the `sitl` plugin).

    def test_hover(sim_daemon, arducopter):
        with sim_daemon("quad_x", autopilot="ardupilot") as sim, arducopter("quad_x") as copter:
            ap = AutopilotClient(copter.gcs_url)
            ...

The autopilot fixtures skip, with the reason, unless the environment names the build:
``SITL_ARDUCOPTER`` = path of an ArduCopter SITL binary (``<ardupilot>/build/sitl/bin/arducopter``),
``SITL_PX4_BUILD`` = a PX4 ``build/px4_sitl_default`` folder; ``fake_px4`` (the stand-in PX4 with
PX4's ground-station behaviour) needs neither. Each fixture stops what it started.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from .flight_test import ArduCopterSitl, FakePx4Process, Px4Sitl, SimDaemon


def _needs(variable: str, what: str) -> Path:
    value = os.environ.get(variable)
    if not value:
        pytest.skip(f"{variable} is not set: point it at {what} to fly this test against the real autopilot")
    path = Path(value)
    if not path.exists():
        pytest.fail(f"{variable}={value}: no such file or folder")
    return path


@pytest.fixture
def sim_daemon(tmp_path):
    """Factory: sim_daemon(airframe, autopilot=..., instance=..., params=...) -> SimDaemon (a context)."""
    def make(airframe: str, **kw) -> SimDaemon:
        kw.setdefault("log_dir", tmp_path / f"run-{airframe}")
        return SimDaemon(airframe, **kw)
    return make


def _factory(cls, build: Path, tmp_path: Path):
    def make(airframe: str, **kw):
        kw.setdefault("workdir", tmp_path / f"{cls.__name__}-{airframe}")
        return cls(build, airframe, **kw)
    return make


@pytest.fixture
def arducopter(tmp_path):
    """Factory: arducopter(airframe, instance=0, speedup=1) -> ArduCopterSitl (a context)."""
    return _factory(ArduCopterSitl, _needs("SITL_ARDUCOPTER", "an ArduCopter SITL binary (build/sitl/bin/arducopter)"),
                    tmp_path)


@pytest.fixture
def px4(tmp_path):
    """Factory: px4(airframe, instance=0) -> Px4Sitl (a context)."""
    return _factory(Px4Sitl, _needs("SITL_PX4_BUILD", "a PX4 build/px4_sitl_default folder"), tmp_path)


@pytest.fixture
def fake_px4(tmp_path):
    """Factory: fake_px4(airframe, instance=0, gcs_port=14550) -> FakePx4Process (a context): the
    stand-in PX4 with PX4's ground-station behaviour; needs no build, never skips."""
    def make(airframe: str, **kw) -> FakePx4Process:
        kw.setdefault("workdir", tmp_path / f"FakePx4Process-{airframe}")
        return FakePx4Process(airframe, **kw)
    return make
