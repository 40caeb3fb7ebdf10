"""ArduPilot parameter files and the [ardupilot] section: generated, checked against ArduPilot's motor
numbering (AP_MotorsMatrix / AP_MotorsTri), and consistent with the plant's thrust curve."""
from __future__ import annotations

import copy
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.fake_ardupilot import FakeArduPilot
from sitl.airframe import AirframeError, load_airframe, parse_airframe, resolve_airframe_path, shipped_airframes
from sitl.ardupilot_params import (MOTOR_LAYOUTS, ardupilot_outputs, generate_params, parm_path, read_parm,
                                   stale_params, thrust_curve)

ROOT = Path(__file__).resolve().parent.parent
FLYABLE = [p.stem for p in shipped_airframes()]


def raw(name: str) -> dict:
    with open(resolve_airframe_path(name), "rb") as f:
        return tomllib.load(f)


def problems(data: dict) -> list[str]:
    with pytest.raises(AirframeError) as e:
        ardupilot_outputs(parse_airframe(data, "test.toml"))
    assert e.value.path == "test.toml"
    return e.value.problems


def test_shipped_parameter_files_are_generated_from_the_airframes():
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "ardupilot-params", "--check"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    for name in FLYABLE:
        assert f"{name}.parm: up to date" in out.stdout


@pytest.mark.parametrize("name", FLYABLE)
def test_motor_channels_match_arducopter_positions_and_spins(name):
    a = load_airframe(resolve_airframe_path(name))
    o = ardupilot_outputs(a)
    key = (7, 0) if o.is_tricopter else (o.frame_class, o.frame_type)
    for rotor, ch in zip(a.rotors, o.motor_channels):
        angle, spin = MOTOR_LAYOUTS[key][ch]
        ours = math.degrees(math.atan2(rotor.position_m[1], rotor.position_m[0]))
        assert (ours - angle + 180) % 360 - 180 == pytest.approx(0, abs=1e-6)
        if spin is not None:
            assert spin == ("ccw" if rotor.spin_sign > 0 else "cw")


def test_tricopter_parameters_follow_the_reference():
    p = read_parm(parm_path(load_airframe(resolve_airframe_path("tricopter"))).read_text())
    # autopilot-protocols.md 2.5 / notes section 4: SERVO1, 2, 4 motors, SERVO7 = Motor7 (39), SERVO3 unused
    assert (p["FRAME_CLASS"], p["SERVO1_FUNCTION"], p["SERVO2_FUNCTION"], p["SERVO3_FUNCTION"],
            p["SERVO4_FUNCTION"], p["SERVO7_FUNCTION"]) == (7, 33, 34, 0, 36, 39)
    assert (p["SERVO7_MIN"], p["SERVO7_TRIM"], p["SERVO7_MAX"], p["SERVO7_REVERSED"]) == (1000, 1500, 2000, 0)
    assert 5 <= p["MOT_YAW_SV_ANGLE"] <= 35          # within ArduPilot's range and our +-35 deg mount
    assert (p["MOT_PWM_MIN"], p["MOT_PWM_MAX"], p["BATT_MONITOR"]) == (1000, 2000, 4)


@pytest.mark.parametrize("name", ["tricopter", "quad_x"])
def test_hover_thrust_through_arducopters_linearisation_gives_the_trim_throttle(name):
    """MOT_THST_HOVER and MOT_THST_EXPO, fed through ArduPilot's thrust_to_actuator and output_to_pwm
    (as the fake ArduCopter does), give back the plant's hover trim throttle."""
    from sitl.trim import find_hover
    a = load_airframe(resolve_airframe_path(name))
    p = read_parm(parm_path(a).read_text())
    ap = FakeArduPilot(p, ("127.0.0.1", 9))
    ap.close()
    pwm = ap._thrust_to_pwm(p["MOT_THST_HOVER"])
    throttle = (pwm - p["MOT_PWM_MIN"]) / (p["MOT_PWM_MAX"] - p["MOT_PWM_MIN"])
    assert throttle == pytest.approx(float(np.mean(find_hover(a).throttles)), abs=0.01)


def test_thrust_curve_fit_and_dead_band_of_the_first_order_quad():
    """quad_x is first order: w = C_R u + w_b, T = C_T w^2, so the rotors start at u = -w_b / C_R."""
    a = load_airframe(resolve_airframe_path("quad_x"))
    pro, prop = a.section("propulsion"), a.propeller
    u0 = -pro["throttle_to_speed_offset_rad_s"] / pro["throttle_to_speed_slope_rad_s"]
    c = thrust_curve(a)
    exact = 4 * prop["thrust_coefficient_n_s2"] * np.maximum(
        pro["throttle_to_speed_slope_rad_s"] * c.throttle + pro["throttle_to_speed_offset_rad_s"], 0) ** 2
    assert c.thrust_n == pytest.approx(exact, rel=0.02, abs=0.02)
    assert u0 < c.start_throttle <= u0 + 0.0125 and c.spin_min >= c.start_throttle + 0.02
    # ArduPilot's curve (1 - e) a + e a^2 reproduces the normalised thrust between spin_min and spin_max
    inside = (c.throttle >= c.spin_min) & (c.throttle <= 0.95)
    t_lo, t_hi = np.interp([c.spin_min, 0.95], c.throttle, c.thrust_n)
    y = (c.thrust_n[inside] - t_lo) / (t_hi - t_lo)
    x = (c.throttle[inside] - c.spin_min) / (0.95 - c.spin_min)
    assert np.abs((1 - c.expo) * x + c.expo * x * x - y).max() < 0.03


def test_swapped_motor_channels_are_reported():
    d = raw("quad_x")
    d["ardupilot"]["motor_channels"] = [2, 4, 1, 3]
    found = problems(d)
    assert any("rotor 'm1'" in p and "ardupilot.motor_channels" in p for p in found)


def test_mirrored_spins_are_reported():
    d = raw("quad_x")
    d["ardupilot"]["frame_type"] = 1                   # QUAD X, whose spins are the mirror of ours
    d["ardupilot"]["motor_channels"] = [3, 1, 4, 2]    # right positions, wrong spins
    found = problems(d)
    assert len([p for p in found if "spins" in p]) == 4


def test_tricopter_servo_mistakes_are_reported_with_key_and_expectation():
    d = raw("tricopter")
    ap = d["ardupilot"]
    ap["servo_channels"] = [6]
    ap["yaw_servo_angle_deg"] = 40.0                   # more than the +-35 deg travel
    ap["servo_pwm_trim_us"] = [2100]
    del ap["servo_reversed"]
    found = "\n".join(problems(d))
    assert "ardupilot.servo_channels: the tricopter yaw servo is SERVO7" in found
    assert "ardupilot.yaw_servo_angle_deg: expected at most the travel" in found
    assert "ardupilot.servo_pwm_trim_us: expected min < trim < max" in found
    assert "ardupilot.servo_reversed: missing" in found


def test_tilt_sign_comes_from_the_geometry():
    """Turning the tail servo's axis around flips our angle for the same ArduPilot pivot."""
    d = raw("tricopter")
    sign = ardupilot_outputs(parse_airframe(d, "a.toml")).servo_sign[0]
    flipped = copy.deepcopy(d)
    flipped["servo"][0]["axis"] = [-v for v in d["servo"][0]["axis"]]
    assert ardupilot_outputs(parse_airframe(flipped, "b.toml")).servo_sign[0] == -sign


def test_unknown_frame_is_reported():
    d = raw("quad_x")
    d["ardupilot"]["frame_type"] = 13
    assert any("ardupilot.frame_class/frame_type: expected one of" in p for p in problems(d))


def test_read_parm_reads_what_arducopter_reads():
    assert read_parm("# comment\nA 1\nB,2.5\nC=3\tx\n\nD\n") == {"A": 1.0, "B": 2.5, "C": 3.0}


def test_generated_parameters_have_no_duplicates():
    for name in FLYABLE:
        names = [p.name for p in generate_params(load_airframe(resolve_airframe_path(name)))]
        assert len(names) == len(set(names))


def test_stale_check_is_exact_for_the_outputs_and_lenient_for_fitted_values():
    new = {"SERVO7_FUNCTION": 39.0, "MOT_THST_HOVER": 0.30}
    assert stale_params({"SERVO7_FUNCTION": 39.0, "MOT_THST_HOVER": 0.31}, new) == []
    assert stale_params({"SERVO7_FUNCTION": 38.0, "MOT_THST_HOVER": 0.30}, new) == ["SERVO7_FUNCTION"]
    assert stale_params({"SERVO7_FUNCTION": 39.0, "MOT_THST_HOVER": 0.35}, new) == ["MOT_THST_HOVER"]
    assert stale_params({"SERVO7_FUNCTION": 39.0}, new) == ["MOT_THST_HOVER"]
