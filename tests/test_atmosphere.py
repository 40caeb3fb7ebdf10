"""The ISA atmosphere against the standard's own table (ICAO Doc 7488, table of the layer bases),
continuous across every layer boundary, and the barometric altimeter's inverse of it."""
from __future__ import annotations

import math

import pytest

from sitl.atmosphere import isa, pressure_altitude_m

# geopotential altitude m: (temperature K, pressure Pa), as tabulated in the standard
ISA_TABLE = {0.0: (288.15, 101325.0), 11000.0: (216.65, 22632.06), 20000.0: (216.65, 5474.889),
             32000.0: (228.65, 868.0187), 47000.0: (270.65, 110.9063), 51000.0: (270.65, 66.93887),
             71000.0: (214.65, 3.956420), 84852.0: (186.946, 0.37338)}


@pytest.mark.parametrize("altitude_m", sorted(ISA_TABLE))
def test_the_layer_bases_match_the_standard(altitude_m):
    t, p, rho = isa(altitude_m)
    assert t == pytest.approx(ISA_TABLE[altitude_m][0], abs=1e-3)
    assert p == pytest.approx(ISA_TABLE[altitude_m][1], rel=2e-5)
    assert rho == pytest.approx(p / (287.05287 * t), rel=1e-12)


@pytest.mark.parametrize("boundary_m", [11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0, 84852.0])
def test_temperature_and_pressure_are_continuous_across_each_layer_boundary(boundary_m):
    below, above = isa(math.nextafter(boundary_m, 0.0)), isa(boundary_m)
    assert above[0] == pytest.approx(below[0], abs=1e-9)
    assert above[1] == pytest.approx(below[1], rel=1e-9)


def test_every_altitude_gives_finite_values_and_pressure_falls_with_height():
    """Above 44 km the troposphere's law alone went below 0 K (a NaN); past 84.852 km the last
    temperature is held."""
    heights = [-1000.0 + 500.0 * k for k in range(400)]
    values = [isa(h) for h in heights]
    assert all(math.isfinite(v) and v > 0 for row in values for v in row)
    assert all(b[1] < a[1] for a, b in zip(values, values[1:]))


@pytest.mark.parametrize("altitude_m", [-400.0, 0.0, 488.0, 5000.0, 15000.0, 25000.0, 40000.0, 49000.0,
                                        60000.0, 80000.0, 95000.0])
def test_the_altimeter_inverts_the_pressure_law(altitude_m):
    assert pressure_altitude_m(isa(altitude_m)[1]) == pytest.approx(altitude_m, abs=1e-6)
