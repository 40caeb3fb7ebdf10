"""The generated PX4 airframe files: PX4's allocation geometry must be the plant's (autopilot-protocols.md
§1.7, §3.3; PX4 control_allocator module.yaml for the parameter meanings)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import cli
from sitl.airframe import load_airframe, resolve_airframe_path, shipped_airframes
from sitl.px4_airframe import REPO_DIR, file_name, generate

WITH_PX4 = [p.stem for p in shipped_airframes() if "px4" in load_airframe(p).sections]


def params(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line.startswith("param set-default "):
            _, _, name, value = line.split()
            out[name] = float(value)
    return out


def rotation(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


@pytest.fixture(scope="module", params=WITH_PX4)
def generated(request):
    a = load_airframe(resolve_airframe_path(request.param))
    return a, generate(a)


TUNING = ("_CT", "_KM", "MPC_THR_HOVER")     # follow the propulsion model, which may be retuned


def test_shipped_file_is_what_the_generator_writes(generated):
    """Geometry, tilt and outputs exactly; thrust and torque coefficients within 10 %."""
    a, text = generated
    path = REPO_DIR / file_name(a)
    assert path.exists(), "run: sitl px4-airframe --write"
    shipped, now = params(path.read_text()), params(text)
    assert shipped.keys() == now.keys(), f"{path} is out of date: run `sitl px4-airframe --write`"
    for k, v in now.items():
        if k.endswith(TUNING):
            assert shipped[k] == pytest.approx(v, rel=0.1), f"{path}: {k}; run `sitl px4-airframe --write`"
        else:
            assert shipped[k] == v, f"{path}: {k} is out of date: run `sitl px4-airframe --write`"


def test_rotor_geometry_spin_and_outputs_match_the_airframe(generated):
    a, text = generated
    p = params(text)
    assert p["CA_ROTOR_COUNT"] == len(a.rotors)
    for i, r in enumerate(a.rotors):
        assert [p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"], p[f"CA_ROTOR{i}_PZ"]] == \
            pytest.approx(r.position_m, abs=6e-5)
        assert math.copysign(1, p[f"CA_ROTOR{i}_KM"]) == r.spin_sign        # PX4: positive = CCW
        assert 0.005 < abs(p[f"CA_ROTOR{i}_KM"]) < 0.05
        assert p[f"CA_ROTOR{i}_CT"] * 1 ** 2 > a.mass_kg * 9.81 / len(a.rotors)   # full thrust > hover
    px4 = a.section("px4")
    for i, ch in enumerate(px4["motor_channels"]):
        assert p[f"PWM_MAIN_FUNC{ch + 1}"] == 101 + i
    for j, ch in enumerate(px4["servo_channels"]):
        assert p[f"PWM_MAIN_FUNC{ch + 1}"] == 201 + j
    assert 0.1 < p["MPC_THR_HOVER"] < 0.8


def test_tricopter_is_multirotor_with_tilt_and_px4s_tilt_sense_is_the_plants():
    a = load_airframe(resolve_airframe_path("tricopter"))
    p = params(generate(a))
    assert p["CA_AIRFRAME"] == 8 and p["MAV_TYPE"] == 15 and p["CA_SV_TL_COUNT"] == 1
    tail = next(i for i, r in enumerate(a.rotors) if r.tilt_servo >= 0)
    assert p[f"CA_ROTOR{tail}_TILT"] == 1 and p["CA_SV_TL0_CT"] == 1      # tilt 1, used for yaw
    s = a.servos[a.rotors[tail].tilt_servo]
    assert (p["CA_SV_TL0_MINA"], p["CA_SV_TL0_MAXA"]) == pytest.approx(
        (math.degrees(s.min_rad), math.degrees(s.max_rad)), abs=0.05)
    # PX4: at +1 (MAXA) the motor axis leans by MAXA towards TD. Our plant at servo angle max_rad:
    up = a.rotors[tail].thrust_axis                       # thrust direction, (0, 0, -1) = up in FRD
    tilted = rotation(s.axis, s.max_rad) @ up
    assert math.degrees(math.acos(tilted @ up)) == pytest.approx(p["CA_SV_TL0_MAXA"], abs=0.05)
    direction = math.degrees(math.atan2(tilted[1], tilted[0])) % 360
    assert direction == pytest.approx(p["CA_SV_TL0_TD"], abs=0.5)


def test_multirotors_without_servos_use_plain_allocation():
    p = params(generate(load_airframe(resolve_airframe_path("hexa_x"))))
    assert p["CA_AIRFRAME"] == 0 and p["MAV_TYPE"] == 13 and "CA_SV_TL_COUNT" not in p


def test_cli_prints_the_same_file(capsys):
    a = load_airframe(resolve_airframe_path("quad_x"))
    assert cli.main(["px4-airframe", "quad_x"]) == 0
    assert capsys.readouterr().out == generate(a)
