"""ISA atmosphere (troposphere, ICAO Doc 7488): temperature, pressure and density with altitude."""
from __future__ import annotations

import math

from numba import njit

SEA_LEVEL_TEMPERATURE_K = 288.15
SEA_LEVEL_PRESSURE_PA = 101325.0
LAPSE_RATE_K_M = 0.0065
GAS_CONSTANT_J_KG_K = 287.05287
STANDARD_GRAVITY_M_S2 = 9.80665
_EXPONENT = STANDARD_GRAVITY_M_S2 / (GAS_CONSTANT_J_KG_K * LAPSE_RATE_K_M)


@njit(cache=True, _nrt=False, error_model="numpy")
def isa(altitude_m):
    """(temperature K, static pressure Pa, density kg/m^3) at a geopotential altitude below 11 km."""
    t = SEA_LEVEL_TEMPERATURE_K - LAPSE_RATE_K_M * altitude_m
    p = SEA_LEVEL_PRESSURE_PA * (t / SEA_LEVEL_TEMPERATURE_K) ** _EXPONENT
    return t, p, p / (GAS_CONSTANT_J_KG_K * t)


@njit(cache=True, _nrt=False, error_model="numpy")
def pressure_altitude_m(pressure_pa):
    """Inverse of the ISA pressure law (what a barometric altimeter computes)."""
    return (SEA_LEVEL_TEMPERATURE_K / LAPSE_RATE_K_M) * (1.0 - (pressure_pa / SEA_LEVEL_PRESSURE_PA) ** (1.0 / _EXPONENT))
