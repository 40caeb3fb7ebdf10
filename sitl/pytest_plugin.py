"""pytest fixtures for flight tests against a real autopilot SITL (registered as the `sitl` plugin).

    def test_hover(sim_daemon, arducopter):
        with sim_daemon("quad_x", autopilot="ardupilot") as sim, arducopter("quad_x") as copter:
            ap = AutopilotClient(copter.gcs_url)
            ...

The autopilot fixtures skip, with the reason, unless the environment names the build:
``SITL_ARDUCOPTER`` = path of an ArduCopter SITL binary (``<ardupilot>/build/sitl/bin/arducopter``),
``SITL_PX4_BUILD`` = a PX4 ``build/px4_sitl_default`` folder; ``fake_px4`` and ``fake_arducopter``
(the stand-ins with their autopilot's ground-station behaviour) need neither. Each fixture stops
what it started.

Side by side (``pytest -n auto``, pytest-xdist): unless a test passes ``instance=``, each daemon and
autopilot gets an instance number that no other test, worker or process on the machine holds
(sitl/instances.py: a lock per port, and a bind check of each); the k-th daemon and the k-th autopilot
a test starts share one, so they find each other. Work folders are under the test's own tmp_path.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from .flight_test import ArduCopterSitl, FakeArduCopterProcess, FakePx4Process, Px4Sitl, SimDaemon
from .instances import Reservation, reserve


def _needs(variable: str, what: str) -> Path:
    value = os.environ.get(variable)
    if not value:
        pytest.skip(f"{variable} is not set: point it at {what} to fly this test against the real autopilot")
    path = Path(value)
    if not path.exists():
        pytest.fail(f"{variable}={value}: no such file or folder")
    return path


class TestInstances:
    """The instances one test holds: the k-th daemon and the k-th autopilot it starts share the k-th."""

    __test__ = False                  # not a test class, whatever its name

    def __init__(self):
        self.held: list[Reservation] = []
        self._free: list[Reservation] = []
        self._taken = {"daemon": 0, "autopilot": 0}

    def take(self, role: str, stack: str) -> int:
        k = self._taken[role]
        self._taken[role] += 1
        if k == len(self.held):
            self.held.append(reserve(stack))
        held = self.held[k]
        if held.stack != stack:
            pytest.fail(f"daemon and autopilot number {k + 1} of this test are for different stacks "
                        f"({held.stack} and {stack}): pass instance= to pair them by hand")
        return held.instance

    def free(self, stack: str, count: int = 1) -> int:
        """An instance N whose vehicles N .. N + count - 1 this test holds (for a ``sitl run`` or an
        autopilot a test starts itself, without the factories below)."""
        self._free.append(reserve(stack, count=count))
        return self._free[-1].instance

    def release(self) -> None:
        for r in [*self.held, *self._free]:
            r.release()


@pytest.fixture
def sitl_instances():
    held = TestInstances()
    try:
        yield held
    finally:
        held.release()


def _instance(kw: dict, held: TestInstances, role: str, stack: str) -> int:
    if kw.get("instance") is None:
        kw["instance"] = held.take(role, stack)
    return kw["instance"]


@pytest.fixture
def sim_daemon(tmp_path, sitl_instances):
    """Factory: sim_daemon(airframe, autopilot=..., instance=..., params=...) -> SimDaemon (a context)."""
    def make(airframe: str, **kw) -> SimDaemon:
        n = _instance(kw, sitl_instances, "daemon", {"px4": "px4"}.get(kw.get("autopilot", "px4"), "ardupilot"))
        kw.setdefault("log_dir", tmp_path / f"run-{airframe}-{n}")
        return SimDaemon(airframe, **kw)
    return make


def _factory(cls, stack: str, tmp_path: Path, held: TestInstances, *first):
    def make(airframe: str, **kw):
        n = _instance(kw, held, "autopilot", stack)
        kw.setdefault("workdir", tmp_path / f"{cls.__name__}-{airframe}-{n}")
        return cls(*first, airframe, **kw)
    return make


@pytest.fixture
def arducopter(tmp_path, sitl_instances):
    """Factory: arducopter(airframe, instance=None, speedup=1) -> ArduCopterSitl (a context)."""
    binary = _needs("SITL_ARDUCOPTER", "an ArduCopter SITL binary (build/sitl/bin/arducopter)")
    return _factory(ArduCopterSitl, "ardupilot", tmp_path, sitl_instances, binary)


@pytest.fixture
def px4(tmp_path, sitl_instances):
    """Factory: px4(airframe, instance=None) -> Px4Sitl (a context)."""
    build = _needs("SITL_PX4_BUILD", "a PX4 build/px4_sitl_default folder")
    return _factory(Px4Sitl, "px4", tmp_path, sitl_instances, build)


@pytest.fixture
def fake_px4(tmp_path, sitl_instances):
    """Factory: fake_px4(airframe, instance=None, gcs_port=14540+N) -> FakePx4Process (a context): the
    stand-in PX4 with PX4's ground-station behaviour; needs no build, never skips."""
    return _factory(FakePx4Process, "px4", tmp_path, sitl_instances)


@pytest.fixture
def fake_arducopter(tmp_path, sitl_instances):
    """Factory: fake_arducopter(airframe, instance=None, gcs_port=14550+10N) -> FakeArduCopterProcess
    (a context): the stand-in ArduCopter with ArduCopter's ground-station behaviour; never skips."""
    return _factory(FakeArduCopterProcess, "ardupilot", tmp_path, sitl_instances)
