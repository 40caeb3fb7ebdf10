"""Propeller against the UIUC APC 10x7 SF measurements (seed 1 eq. 7-12)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.propeller import build_propeller, thrust_torque

RHO = 1.225


@pytest.fixture(scope="module")
def apc():
    return build_propeller(load_airframe(resolve_airframe_path("tricopter")))


def test_static_thrust_and_torque_match_the_uiuc_static_file_within_2_percent(apc, shared_dir):
    data = np.loadtxt(shared_dir / "data/uiuc_apc_10x7sf/apcsf_10x7_static_kt0827.txt", skiprows=1)
    d = 0.254
    for rpm, ct, cp in data:
        n = rpm / 60.0
        thrust, torque = thrust_torque(2 * math.pi * n, 0.0, RHO, apc.scalars, apc.speed_rpm, apc.advance_ratio,
                                       apc.ct, apc.cp)
        assert thrust == pytest.approx(ct * RHO * n ** 2 * d ** 4, rel=0.02), f"thrust at {rpm} rpm"
        assert torque == pytest.approx(cp / (2 * math.pi) * RHO * n ** 2 * d ** 5, rel=0.02), f"torque at {rpm} rpm"


@pytest.mark.parametrize("run", ["kt0829_4011", "kt0830_3999", "kt0833_6006", "kt0834_6014"])
def test_forward_flight_thrust_matches_the_wind_tunnel_runs(apc, shared_dir, run):
    """C_T(J) at speed: within 0.004 of C_T (absolute, as C_T crosses zero near J = 0.85)."""
    data = np.loadtxt(shared_dir / f"data/uiuc_apc_10x7sf/apcsf_10x7_{run}.txt", skiprows=1)
    rpm = float(run.split("_")[1])
    n, d = rpm / 60.0, 0.254
    for j, ct, cp, _ in data:
        if j > 0.9:
            continue
        thrust, torque = thrust_torque(2 * math.pi * n, j * n * d, RHO, apc.scalars, apc.speed_rpm,
                                       apc.advance_ratio, apc.ct, apc.cp)
        assert thrust / (RHO * n ** 2 * d ** 4) == pytest.approx(ct, abs=0.004), f"C_T at J = {j}"
        assert torque * 2 * math.pi / (RHO * n ** 2 * d ** 5) == pytest.approx(cp, abs=0.003), f"C_P at J = {j}"


def test_thrust_scales_with_air_density(apc):
    t1, q1 = thrust_torque(500.0, 0.0, 1.225, apc.scalars, apc.speed_rpm, apc.advance_ratio, apc.ct, apc.cp)
    t2, q2 = thrust_torque(500.0, 0.0, 1.0, apc.scalars, apc.speed_rpm, apc.advance_ratio, apc.ct, apc.cp)
    assert t2 / t1 == pytest.approx(1.0 / 1.225, rel=1e-12) and q2 / q1 == pytest.approx(1.0 / 1.225, rel=1e-12)


def test_climbing_rotor_loses_thrust(apc):
    args = (apc.scalars, apc.speed_rpm, apc.advance_ratio, apc.ct, apc.cp)
    static = thrust_torque(500.0, 0.0, RHO, *args)[0]
    climbing = thrust_torque(500.0, 5.0, RHO, *args)[0]
    descending = thrust_torque(500.0, -5.0, RHO, *args)[0]
    assert climbing < static and descending == pytest.approx(static)
