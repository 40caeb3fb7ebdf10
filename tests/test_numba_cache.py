"""numba's cache must live in the folder keyed by the compiled sources (sitl/__init__.py), whichever
package a program imports first: numba reads NUMBA_CACHE_DIR once, when it is first imported, and
its own cache beside the sources checks only the timestamp of the file of the function it loads."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _probe(code: str) -> str:
    """What a fresh interpreter running code prints (it must succeed)."""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.parametrize("first_import", ["mavlink_bridge.px4_wire", "mavlink_bridge.px4", "sitl.kernel"])
def test_numba_cache_dir_is_the_keyed_folder_whatever_is_imported_first(first_import, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-c", f"import {first_import}, numba.core.config as c; print(c.CACHE_DIR)"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    cache_dir = Path(out.stdout.strip())
    assert cache_dir.parent == tmp_path / "sitl-multicopter" and cache_dir.name.startswith("numba-")


def test_px4_link_has_its_per_step_code_compiled_before_it_listens():
    """A PX4 that connects and then hears nothing for a second prints "poll timeout" (a cold
    compile of the codec took 4 s): everything a step runs is compiled by the time the port is open,
    the exchange of the plant's level with it, and no other level's."""
    probe = ("from mavlink_bridge import px4_exchange, px4_wire; from sitl import sensors;"
             "from mavlink_bridge.px4 import Px4Link; from sitl.plant import Plant;"
             "from sitl.airframe import load_airframe, resolve_airframe_path;"
             "airframe = load_airframe(resolve_airframe_path('tricopter'));"
             "link = Px4Link(airframe, port=0, plant=Plant(airframe), log=lambda s: None);"
             "fs = [px4_wire.encode_hil_sensor, px4_wire.encode_hil_state_quaternion,"
             "      px4_wire.decode_actuator_controls, px4_wire.map_actuators, px4_wire.encode_hil_gps,"
             "      px4_wire.frames_from_plant, sensors.sensor_step, sensors.readings_finite,"
             "      px4_exchange.serve_switching, px4_exchange.set_sensor_records, px4_exchange._new_records];"
             "print([f.__name__ for f in fs if not f.signatures],"
             "      sorted(k for k, f in px4_exchange.SERVES.items() if f.signatures)); link.close()")
    assert _probe(probe) == "[] ['switching']"


def test_the_codec_a_cold_main_process_compiles_is_the_one_the_link_uses():
    """A cold PX4 run's main process compiles the frame codec while the second core compiles the
    sensors (px4.compile_codec, sitl.compile_ahead): for the link's very argument types, so that
    the link then adds no signature of its own to any of them."""
    probe = ("from mavlink_bridge import px4_wire; from mavlink_bridge.px4 import Px4Link, compile_codec;"
             "from sitl.airframe import load_airframe, resolve_airframe_path;"
             "airframe = load_airframe(resolve_airframe_path('tricopter'));"
             "fs = [px4_wire.decode_actuator_controls, px4_wire.map_actuators, px4_wire.encode_hil_sensor,"
             "      px4_wire.encode_hil_state_quaternion, px4_wire.encode_hil_gps];"
             "compile_codec(airframe); before = [len(f.signatures) for f in fs];"
             "Px4Link(airframe, port=0, log=lambda s: None).close();"
             "print(before, [len(f.signatures) for f in fs])")
    assert _probe(probe) == "[1, 1, 1, 1, 1] [1, 1, 1, 1, 1]"


def test_the_sensors_a_cold_main_process_compiles_are_the_ones_the_link_uses():
    """A cold PX4 run's main process compiles the link's sensors (a SensorSuite of the home) while
    the second core compiles the propulsion and then the codec (sitl.daemon, sitl.compile_ahead): for
    the link's very argument types, so that the link then adds no signature of its own."""
    probe = ("from mavlink_bridge.px4 import Px4Link; from sitl import sensors;"
             "from sitl.airframe import load_airframe, resolve_airframe_path;"
             "airframe = load_airframe(resolve_airframe_path('tricopter'));"
             "fs = [sensors.sensor_step, sensors.readings_finite, sensors.gather_sensor_inputs];"
             "sensors.SensorSuite(sensors.Home.from_env()); before = [len(f.signatures) for f in fs];"
             "Px4Link(airframe, port=0, log=lambda s: None).close();"
             "print(before, [len(f.signatures) for f in fs])")
    assert _probe(probe) == "[1, 1, 1] [1, 1, 1]"


def test_ardupilot_link_has_its_per_step_code_compiled_before_it_listens():
    """ArduCopter waits 100 ms for each reply: the decoder and both reply writers are compiled (or
    loaded from the cache) for the very argument types of a run by the time the port is open, so
    that 20 exchanges through the daemon loop compile nothing more."""
    probe = """
import socket, threading
from mavlink_bridge import ardupilot_wire as w
from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, encode_servo_packet
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.daemon import Pacer, run_loop
from sitl.plant import Plant
airframe = load_airframe(resolve_airframe_path('tricopter'))
plant = Plant(airframe)
plant.warm_up()
link = ArduPilotJsonLink(airframe, port=0)
fs = [w.decode_servo_packet, w.write_reply, w.write_reply_from_plant, w.saturate_imu]
before = [len(f.signatures) for f in fs]
def arducopter():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(10)
        for frame in range(20):
            s.sendto(encode_servo_packet(1200, frame, [1500] * 16), link.address)
            s.recv(65000)
threading.Thread(target=arducopter).start()
run_loop(plant, link, Pacer(None), max_steps=20)
print(before, [len(f.signatures) for f in fs])
link.close()
"""
    assert _probe(probe) == "[1, 1, 1, 1] [1, 1, 1, 1]"


def test_a_cold_compile_of_the_links_compiles_each_function_once(tmp_path):
    """numba compiles a function again for every literal constant a compiled caller passes it
    (``f(out, 0)`` gives f a Literal[int](0) signature beside its int64 one): the links' helpers
    that take constants are inlined (inline="always") and their callers pass non-literal starts,
    and the PX4 decoder sees writable buffers only. With an empty cache, building both links (the
    sensors, the frame codec, frames_from_plant, the JSON writers) leaves every function of the
    links' modules with one signature, none of them literal: each compiled once (a cold first run
    spent about 2.5 s of CPU on the copies)."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    code = """
import sys
from numba.core.registry import CPUDispatcher
from mavlink_bridge.ardupilot_json import ArduPilotJsonLink
from mavlink_bridge.px4 import Px4Link
from sitl.airframe import load_airframe, resolve_airframe_path
airframe = load_airframe(resolve_airframe_path('tricopter'))
Px4Link(airframe, port=0, log=lambda s: None).close()
ArduPilotJsonLink(airframe, port=0).close()
modules = ('mavlink_bridge.px4_wire', 'mavlink_bridge.ardupilot_wire', 'sitl.sensors', 'sitl.rotations')
for name in modules:
    for fname, f in vars(sys.modules[name]).items():
        if isinstance(f, CPUDispatcher) and f.__module__ == name and (len(f.signatures) > 1 or
                                                                      any('Literal' in str(s) for s in f.signatures)):
            print(name, fname, f.signatures)
print('checked', sum(len(f.signatures) for name in modules for f in vars(sys.modules[name]).values()
                     if isinstance(f, CPUDispatcher) and f.__module__ == name))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[-1].startswith("checked") and int(lines[-1].split()[1]) >= 8, lines
    assert lines[:-1] == []
