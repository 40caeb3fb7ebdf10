"""ISA atmosphere (ICAO Doc 7488 / ISO 2533): temperature, pressure and density with geopotential
altitude, layer by layer up to 84.852 km; above that the last temperature is held (an isothermal
extension past the standard, so that no altitude gives a NaN)."""
from __future__ import annotations

import math

from numba import njit

SEA_LEVEL_TEMPERATURE_K = 288.15
SEA_LEVEL_PRESSURE_PA = 101325.0
LAPSE_RATE_K_M = 0.0065
GAS_CONSTANT_J_KG_K = 287.05287
STANDARD_GRAVITY_M_S2 = 9.80665
_EXPONENT = STANDARD_GRAVITY_M_S2 / (GAS_CONSTANT_J_KG_K * LAPSE_RATE_K_M)

# the layers above the troposphere: base geopotential altitude (m) and temperature gradient (K/m)
_LAYER_BASE_M = (11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0, 84852.0)
_LAYER_LAPSE_K_M = (0.0, 0.001, 0.0028, 0.0, -0.0028, -0.002, 0.0)


def _layer_bases() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Temperature and pressure at each layer's base, carried up from sea level with the same laws."""
    t = SEA_LEVEL_TEMPERATURE_K - LAPSE_RATE_K_M * _LAYER_BASE_M[0]
    p = SEA_LEVEL_PRESSURE_PA * (t / SEA_LEVEL_TEMPERATURE_K) ** _EXPONENT
    temps, pressures = [t], [p]
    for k in range(len(_LAYER_BASE_M) - 1):
        t, p = _in_layer(_LAYER_BASE_M[k + 1] - _LAYER_BASE_M[k], temps[-1], pressures[-1], _LAYER_LAPSE_K_M[k])
        temps.append(t)
        pressures.append(p)
    return tuple(temps), tuple(pressures)


@njit(cache=True, _nrt=False, error_model="numpy")
def _in_layer(height_above_base_m, base_temperature_k, base_pressure_pa, lapse_k_m):
    """Hydrostatic law of one layer: linear temperature, or isothermal (exponential pressure)."""
    t = base_temperature_k + lapse_k_m * height_above_base_m
    if lapse_k_m == 0.0:
        return t, base_pressure_pa * math.exp(-STANDARD_GRAVITY_M_S2 * height_above_base_m /
                                              (GAS_CONSTANT_J_KG_K * base_temperature_k))
    return t, base_pressure_pa * (base_temperature_k / t) ** (STANDARD_GRAVITY_M_S2 / (GAS_CONSTANT_J_KG_K * lapse_k_m))


_LAYER_BASE_K, _LAYER_BASE_PA = _layer_bases()


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def isa(altitude_m):
    """(temperature K, static pressure Pa, density kg/m^3) at a geopotential altitude."""
    if altitude_m < _LAYER_BASE_M[0]:          # the troposphere (and below sea level): every flight
        t = SEA_LEVEL_TEMPERATURE_K - LAPSE_RATE_K_M * altitude_m
        p = SEA_LEVEL_PRESSURE_PA * (t / SEA_LEVEL_TEMPERATURE_K) ** _EXPONENT
        return t, p, p / (GAS_CONSTANT_J_KG_K * t)
    k = len(_LAYER_BASE_M) - 1
    while altitude_m < _LAYER_BASE_M[k]:
        k -= 1
    t, p = _in_layer(altitude_m - _LAYER_BASE_M[k], _LAYER_BASE_K[k], _LAYER_BASE_PA[k], _LAYER_LAPSE_K_M[k])
    return t, p, p / (GAS_CONSTANT_J_KG_K * t)


@njit(cache=True, _nrt=False, error_model="numpy")
def pressure_altitude_m(pressure_pa):
    """Inverse of the ISA pressure law (what a barometric altimeter computes)."""
    if not pressure_pa < _LAYER_BASE_PA[0]:
        return (SEA_LEVEL_TEMPERATURE_K / LAPSE_RATE_K_M) * (
            1.0 - (pressure_pa / SEA_LEVEL_PRESSURE_PA) ** (1.0 / _EXPONENT))
    k = 0
    while k + 1 < len(_LAYER_BASE_PA) and pressure_pa < _LAYER_BASE_PA[k + 1]:
        k += 1
    t0, p0, lapse = _LAYER_BASE_K[k], _LAYER_BASE_PA[k], _LAYER_LAPSE_K_M[k]
    if lapse == 0.0:
        return _LAYER_BASE_M[k] + GAS_CONSTANT_J_KG_K * t0 / STANDARD_GRAVITY_M_S2 * math.log(p0 / pressure_pa)
    return _LAYER_BASE_M[k] + t0 / lapse * ((p0 / pressure_pa) ** (GAS_CONSTANT_J_KG_K * lapse / STANDARD_GRAVITY_M_S2) - 1.0)
