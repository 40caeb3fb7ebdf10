"""Sensor models for the autopilot links: IMU, magnetometer, barometer, GPS, and PX4's map projection.

Everything is computed in SI units (NED, FRD) from what the sensors read of the truth (the
SensorInputs record: from a :class:`~sitl.types.Truth` in ``SensorSuite.sample``, or from the plant's
arrays in compiled code on the PX4 link's per-step path); the links convert to wire units. There is
one model, the compiled ``sensor_step``, advancing flat records (SensorParams, SensorState: noise
states, GPS delay line and error, sample clocks, held samples, faults) for both callers.

Every noise source draws from its own stream of one seeded ``numpy.random.SeedSequence`` (a
``numpy.random.Generator`` per stream), so a run is reproducible and adding a GPS sample never changes
the IMU noise. The draws are taken BLOCK samples at a time into SensorState.draws (six normals a sample;
the barometer one) and the compiled step reads them in order; a stream whose block is used up is
refilled by ``SensorSuite.service`` before the next step. A Generator's normals come in the same order
whether drawn one sample or a block at a time, so a seed gives the readings it gave before the step was
compiled (to the last bit but for the order of a few floating-point sums).

Models (defaults and rates from autopilot-protocols.md §4, what PX4 accepts from px4-sitl-notes.md §3):

- IMU: white noise of the Gazebo-classic densities, sigma_d = N / sqrt(dt), plus a first-order
  Gauss-Markov bias b_k+1 = phi b_k + sigma_b w_k, phi = exp(-dt / tau),
  sigma_b = sqrt(RW^2 tau / 2 (1 - phi^2)) (the exact discretisation Gazebo's imu plugin uses, Maybeck
  4-114). Current Gazebo (2025, #1065) sets the random walk to 0; we keep its densities and take the
  random walks of its previous ADIS16448 defaults so the bias does wander. The accelerometer reads
  the specific force. Both saturate at their full-scale range (``SensorRanges``: +-16 g, +-2000 deg/s
  by default, the ranges of ICM-42688-P / BMI088 flight IMUs and PX4's id-0 FIFO; an airframe's
  ``[sensors]`` section overrides them). The truth stays unclipped.
- Magnetometer: the field of the World Magnetic Model (``pygeomag``) at the home location and date,
  rotated into the body, with Gazebo's noise density, bias random walk and correlation time. EKF2
  checks strength and inclination against its own WMM tables at the GPS position
  (px4-sitl-notes.md §3), which is why this must not be a hand-typed vector.
- Barometer: the ISA pressure at the truth altitude (sitl.atmosphere) with 1 Pa RMS noise (Gazebo),
  clipped to the range the part reports (MS5611: 10-1200 mbar), the ISA temperature, and the
  pressure altitude computed from that pressure.
- GPS: the truth delayed by ``delay_us`` (Gazebo: 120 ms), with a first-order Gauss-Markov position
  error (tau 60 s as Gazebo's correlation time) and white velocity noise; lat/lon by PX4's
  MapProjection (azimuthal equidistant, R = 6 371 000 m, autopilot-protocols.md §6.7) so that PX4's
  ground-truth local position equals our truth position. The velocity is limited to the receiver's
  largest speed and the altitude to its largest altitude (u-blox M8/M9: 500 m/s, 50 km).

Every noise must stay above one PX4 quantisation step, or PX4's validator marks the sensor STALE
after 100 equal samples (px4-sitl-notes.md §3, "Add noise"); ``SensorSuite`` refuses such a config.
"""
from __future__ import annotations

import datetime as _dt
import math
import os
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from numba import njit

from sitl.atmosphere import STANDARD_GRAVITY_M_S2, isa, pressure_altitude_m
from sitl.rotations import dcm_body_to_ned, specific_force_frd, unit_quaternion
from sitl.types import Truth

EARTH_RADIUS_M = 6371000.0            # PX4 lib/geo CONSTANTS_RADIUS_OF_EARTH
GAUSS_PER_NANOTESLA = 1e-5
ACCEL_STEP_M_S2 = STANDARD_GRAVITY_M_S2 / 2048.0                 # PX4 FIFO quantisation
GYRO_STEP_RAD_S = math.radians(2000.0) / 32768.0
MAG_STEP_GAUSS = 1e-6                                           # PX4 validator's "equal" threshold
BARO_STEP_PA = 1e-6 * 100.0


@dataclass(frozen=True)
class Home:
    """Geodetic origin of the NED frame. Defaults are PX4's (Zurich Irchel)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    @classmethod
    def from_env(cls, env: dict | None = None) -> "Home":
        """PX4_HOME_LAT / PX4_HOME_LON / PX4_HOME_ALT override the defaults, as in Gazebo's gps plugin."""
        env = os.environ if env is None else env
        home = cls()
        values = {}
        for key, name in (("lat_deg", "PX4_HOME_LAT"), ("lon_deg", "PX4_HOME_LON"), ("alt_m", "PX4_HOME_ALT")):
            if env.get(name, "").strip():
                try:
                    values[key] = float(env[name])
                except ValueError:
                    raise ValueError(f"{name}={env[name]!r}: expected a number") from None
        home = replace(home, **values)
        home.check()
        return home

    def check(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"home latitude {self.lat_deg!r}: expected a number in (-90, 90) degrees")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"home longitude {self.lon_deg!r}: expected a number in [-180, 180] degrees")
        if not (math.isfinite(self.alt_m) and -500.0 <= self.alt_m <= 10000.0):
            raise ValueError(f"home altitude {self.alt_m!r}: expected metres AMSL in [-500, 10000]")


class MapProjection:
    """PX4's ``MapProjection`` (src/lib/geo): azimuthal equidistant projection about a reference."""

    def __init__(self, lat_deg: float, lon_deg: float):
        self.lat_rad = math.radians(lat_deg)
        self.lon_rad = math.radians(lon_deg)
        self._sin_lat = math.sin(self.lat_rad)
        self._cos_lat = math.cos(self.lat_rad)

    def reproject(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat, lon) in degrees of a local point (PX4 MapProjection::reproject; compiled: ``reproject``)."""
        lat, lon = reproject(self.lat_rad, self.lon_rad, float(north_m), float(east_m))
        return float(lat), float(lon)

    def project(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) in metres of a geodetic point (PX4 MapProjection::project)."""
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        cos_dlon = math.cos(lon - self.lon_rad)
        arg = min(1.0, max(-1.0, self._sin_lat * sin_lat + self._cos_lat * cos_lat * cos_dlon))
        c = math.acos(arg)
        k = c / math.sin(c) if c != 0.0 else 1.0
        north = k * (self._cos_lat * sin_lat - self._sin_lat * cos_lat * cos_dlon) * EARTH_RADIUS_M
        east = k * cos_lat * math.sin(lon - self.lon_rad) * EARTH_RADIUS_M
        return north, east


def rotation_body_to_ned(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of the body->NED quaternion (w, x, y, z)."""
    w, x, y, z = q_wxyz
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def decimal_year(utc: _dt.datetime) -> float:
    start = _dt.datetime(utc.year, 1, 1, tzinfo=_dt.timezone.utc)
    end = _dt.datetime(utc.year + 1, 1, 1, tzinfo=_dt.timezone.utc)
    return utc.year + (utc - start).total_seconds() / (end - start).total_seconds()


def wmm_field_ned_gauss(home: Home, year: float) -> np.ndarray:
    """Geomagnetic field (north, east, down) in gauss from the WMM at the home location."""
    from pygeomag import GeoMag

    r = GeoMag().calculate(glat=home.lat_deg, glon=home.lon_deg, alt=home.alt_m / 1000.0, time=year,
                           allow_date_outside_lifespan=True)
    return np.array([r.x, r.y, r.z]) * GAUSS_PER_NANOTESLA


@dataclass(frozen=True)
class SensorRanges:
    """What the parts can report (module docstring); ``from_airframe`` reads ``[sensors]``."""

    accel_m_s2: float = 16.0 * STANDARD_GRAVITY_M_S2
    gyro_rad_s: float = math.radians(2000.0)
    baro_min_pa: float = 1000.0
    baro_max_pa: float = 120000.0
    gps_max_speed_m_s: float = 500.0
    gps_max_altitude_m: float = 50000.0

    @classmethod
    def from_airframe(cls, airframe) -> "SensorRanges":
        from sitl.airframe import SCHEMA
        sec = airframe.sections.get("sensors") or {}
        value = {k: sec.get(k, key.default) for k, key in SCHEMA["sensors"].items()}
        return cls(accel_m_s2=value["accel_full_scale_g"] * STANDARD_GRAVITY_M_S2,
                   gyro_rad_s=math.radians(value["gyro_full_scale_deg_s"]),
                   baro_min_pa=value["baro_min_pressure_pa"], baro_max_pa=value["baro_max_pressure_pa"],
                   gps_max_speed_m_s=value["gps_max_speed_m_s"], gps_max_altitude_m=value["gps_max_altitude_m"])

    def clip_imu(self, specific_force_frd_m_s2, rates_frd_rad_s) -> tuple[np.ndarray, np.ndarray]:
        """An ideal IMU of these ranges: each axis saturated (for links that send the truth's IMU)."""
        return (np.clip(specific_force_frd_m_s2, -self.accel_m_s2, self.accel_m_s2),
                np.clip(rates_frd_rad_s, -self.gyro_rad_s, self.gyro_rad_s))


@dataclass(frozen=True)
class NoiseModel:
    """White noise density and Gauss-Markov bias of a 3-axis sensor (units per sqrt(Hz))."""

    noise_density: float
    random_walk: float
    bias_correlation_time_s: float
    turn_on_bias_sigma: float = 0.0


# One 3-axis noise process (gyro, accel, mag) as a flat array: bias b (3), turn-on bias b0 (3), then
# the coefficients of the sample interval GM_DT (phi, sigma_b, sigma_w) and the model.
GM_BIAS, GM_TURN_ON, GM_PHI, GM_SIGMA_B, GM_SIGMA_W, GM_DT, GM_DENSITY, GM_RANDOM_WALK, GM_TAU = 0, 3, 6, 7, 8, 9, 10, 11, 12
GM_SIZE = 13


def gauss_markov_state(model: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    """A process at its start: zero bias, its turn-on bias drawn from rng, coefficients not yet computed."""
    state = np.zeros(GM_SIZE)
    if model.turn_on_bias_sigma > 0:
        state[GM_TURN_ON:GM_TURN_ON + 3] = rng.normal(0.0, model.turn_on_bias_sigma, 3)
    state[GM_DT] = math.nan
    state[GM_DENSITY:GM_TAU + 1] = model.noise_density, model.random_walk, model.bias_correlation_time_s
    return state


@njit(cache=True)
def gauss_markov_coefficients(state, dt_s):
    """phi = exp(-dt / tau), sigma_b = sqrt(RW^2 tau / 2 (1 - phi^2)), sigma_w = N / sqrt(dt) for a
    sample interval dt_s (module docstring), recomputed only when the interval changes."""
    if state[GM_DT] == dt_s:
        return
    tau = state[GM_TAU]
    phi = math.exp(-dt_s / tau)
    state[GM_DT] = dt_s
    state[GM_PHI] = phi
    state[GM_SIGMA_B] = math.sqrt(state[GM_RANDOM_WALK] ** 2 * tau / 2.0 * (1.0 - phi ** 2))
    state[GM_SIGMA_W] = state[GM_DENSITY] / math.sqrt(dt_s)


@njit(cache=True, inline="always")
def gauss_markov_read(true_value, rows, row, state, scale, offset, full_scale, out, at):
    """One 3-axis reading: out[at:at+3] = true + scale (b + b0 + sigma_w w) + offset, saturated at
    +-full_scale (NaN stays NaN: the links refuse it), after the bias step b <- phi b + sigma_b w'
    (module docstring). ``rows[row]``
    are this sample's six standard normal draws (three for the bias, three for the white noise)."""
    phi, sigma_b, sigma_w = state[GM_PHI], state[GM_SIGMA_B], state[GM_SIGMA_W]
    for i in range(3):
        b = state[i]
        if sigma_b > 0.0:
            b = phi * b + sigma_b * rows[row, i]
            state[i] = b
        v = true_value[i] + scale * (b + state[GM_TURN_ON + i] + sigma_w * rows[row, 3 + i]) + offset
        out[at + i] = min(full_scale, max(-full_scale, v)) if not math.isnan(v) else v


class _GaussMarkov3:
    """One noise process on its own (the suite keeps its three in SensorState.noise): the same
    compiled step, normal draws in blocks of BLOCK samples."""

    _ZERO = np.zeros(3)

    def __init__(self, model: NoiseModel, rng: np.random.Generator):
        self.rng = rng
        self.state = gauss_markov_state(model, rng)
        self._rows = np.empty((0, 6))
        self._next = 0

    def sample(self, dt_s: float) -> np.ndarray:
        """The noise alone (bias plus white noise) of one sample taken dt_s after the previous one."""
        if self._next == len(self._rows):
            self._rows = self.rng.standard_normal((BLOCK, 6))
            self._next = 0
        out = np.empty(3)
        gauss_markov_coefficients(self.state, dt_s)
        gauss_markov_read(self._ZERO, self._rows, self._next, self.state, 1.0, 0.0, math.inf, out, 0)
        self._next += 1
        return out


@dataclass(frozen=True)
class SensorConfig:
    """Noise and rates of every sensor; defaults as described in the module docstring."""

    gyro: NoiseModel = NoiseModel(8.727e-4, 3.8785e-5, 1000.0)        # rad/s/sqrt(Hz), rad/s^2/sqrt(Hz)
    accel: NoiseModel = NoiseModel(6.37e-3, 6.0e-3, 300.0)            # m/s^2/sqrt(Hz), m/s^3/sqrt(Hz)
    mag: NoiseModel = NoiseModel(4.0e-4, 6.4e-6, 600.0)               # G/sqrt(Hz), G*sqrt(Hz)
    baro_noise_pa: float = 1.0
    mag_interval_us: int = 20000           # 50 Hz (px4-sitl-notes.md §3: mag and baro every 5th step)
    baro_interval_us: int = 20000          # 50 Hz (Gazebo)
    gps_interval_us: int = 100000          # 10 Hz (px4-sitl-notes.md §3)
    gps_delay_us: int = 120000             # Gazebo's gps plugin
    gps_horizontal_sigma_m: float = 0.3    # stationary sigma of the position error (also sent as eph)
    gps_vertical_sigma_m: float = 0.4      # (also sent as epv); EKF2 needs eph < 3 m, epv < 5 m
    gps_velocity_sigma_m_s: float = 0.05
    gps_correlation_time_s: float = 60.0
    gps_satellites: int = 12               # >= EKF2_REQ_NSATS = 6
    seed: int = 0
    magnetic_year: float | None = None     # decimal year for the WMM; None = today's date
    ranges: SensorRanges | None = None     # None: the defaults (links pass the airframe's)

    def check(self, imu_interval_us: int) -> None:
        """Refuse noise below a quantisation step: PX4 would mark the sensor STALE (px4-sitl-notes §3)."""
        problems = []
        dt = imu_interval_us * 1e-6
        for name, model, step, unit in (("accel", self.accel, ACCEL_STEP_M_S2, "m/s^2"),
                                        ("gyro", self.gyro, GYRO_STEP_RAD_S, "rad/s")):
            if model.noise_density / math.sqrt(dt) <= step:
                problems.append(f"{name} noise {model.noise_density / math.sqrt(dt):.3g} {unit} per sample is not "
                                f"above PX4's quantisation step {step:.3g}: PX4 would mark it STALE")
        if self.mag.noise_density / math.sqrt(self.mag_interval_us * 1e-6) <= MAG_STEP_GAUSS:
            problems.append("mag noise is not above 1e-6 G: PX4 would mark it STALE")
        if self.baro_noise_pa <= BARO_STEP_PA:
            problems.append("baro noise is not above 1e-4 Pa: PX4 would mark it STALE")
        for name in ("mag_interval_us", "baro_interval_us", "gps_interval_us"):
            if getattr(self, name) < imu_interval_us:
                problems.append(f"{name} = {getattr(self, name)}: expected at least the IMU interval {imu_interval_us}")
        if self.gps_delay_us < 0:
            problems.append("gps_delay_us: expected >= 0")
        if problems:
            raise ValueError("sensor config: " + "; ".join(problems))


@dataclass
class GpsFix:
    """One GPS solution (of the truth ``delay_us`` ago), SI units."""

    time_us: int                     # sim time of the measurement
    lat_deg: float
    lon_deg: float
    alt_m: float                     # AMSL
    velocity_ned_m_s: np.ndarray
    eph_m: float
    epv_m: float
    satellites: int
    fix_type: int = 3


HAS_ACCEL, HAS_GYRO, HAS_MAG, HAS_BARO = 1, 2, 4, 8      # SensorSample.has: groups with a new sample


@dataclass
class SensorSample:
    """What the sensors read after one step, as one flat array (what the links encode from):
    ``values`` = accel FRD m/s^2 (3), gyro FRD rad/s (3), mag FRD gauss (3), pressure Pa, temperature
    degC, pressure altitude m; ``has`` = the HAS_* bits of the groups with a new sample (a sensor
    that is off or not due has its bit clear). The properties read one group, None when absent."""

    time_us: int
    values: np.ndarray
    has: int
    gps: GpsFix | None = None

    @property
    def accel_frd_m_s2(self) -> np.ndarray | None:
        return self.values[0:3] if self.has & HAS_ACCEL else None

    @property
    def gyro_frd_rad_s(self) -> np.ndarray | None:
        return self.values[3:6] if self.has & HAS_GYRO else None

    @property
    def mag_frd_gauss(self) -> np.ndarray | None:
        return self.values[6:9] if self.has & HAS_MAG else None

    @property
    def pressure_pa(self) -> float | None:
        return float(self.values[9]) if self.has & HAS_BARO else None

    @property
    def temperature_c(self) -> float | None:
        return float(self.values[10]) if self.has & HAS_BARO else None

    @property
    def pressure_altitude_m(self) -> float | None:
        return float(self.values[11]) if self.has & HAS_BARO else None


# SensorFault fields, one row per sensor in SensorState.faults (FAULT_* rows; the HAS_* groups in order)
F_OFF, F_STUCK, F_BIAS, F_NOISE_SCALE, F_SIZE = 0, 1, 2, 3, 4
FAULT_ACCEL, FAULT_GYRO, FAULT_MAG, FAULT_BARO, FAULT_GPS = 0, 1, 2, 3, 4


class SensorFault:
    """One sensor's fault: ``off`` (no samples at all), ``stuck`` (repeats its last sample), a ``bias``
    added to every axis (m/s^2, rad/s, gauss, Pa; GPS: metres on north, east and down) and a
    ``noise_scale`` on its noise. The defaults are a healthy sensor. The fields live in a row of
    the suite's fault table (``row``), which the compiled sensor step reads."""

    __slots__ = ("row",)

    def __init__(self, off: bool = False, stuck: bool = False, bias: float = 0.0, noise_scale: float = 1.0,
                 *, row: np.ndarray | None = None):
        self.row = np.zeros(F_SIZE) if row is None else row
        self.off, self.stuck, self.bias, self.noise_scale = off, stuck, bias, noise_scale

    def _field(index: int, kind):
        def get(self):
            return kind(self.row[index])

        def put(self, value):
            self.row[index] = float(kind(value))
        return property(get, put)

    off = _field(F_OFF, bool)
    stuck = _field(F_STUCK, bool)
    bias = _field(F_BIAS, float)
    noise_scale = _field(F_NOISE_SCALE, float)
    del _field

    def __repr__(self) -> str:
        return (f"SensorFault(off={self.off}, stuck={self.stuck}, bias={self.bias!r}, "
                f"noise_scale={self.noise_scale!r})")

    def __eq__(self, other) -> bool:
        return isinstance(other, SensorFault) and np.array_equal(self.row, other.row)


class SensorFaults:
    """The five sensors' faults, views of one table (FAULT_* rows x F_* fields)."""

    NAMES = ("accel", "gyro", "mag", "baro", "gps")      # gps off = GPS loss (no fix)

    def __init__(self, table: np.ndarray | None = None):
        self.table = np.zeros((len(self.NAMES), F_SIZE)) if table is None else table
        for k, name in enumerate(self.NAMES):
            setattr(self, name, SensorFault(row=self.table[k]))

    def __repr__(self) -> str:
        return "SensorFaults(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self.NAMES) + ")"


# -- the sensor step, compiled: one model for both callers ---------------------------------------
# SensorSuite.sample(truth) (tests, monitoring, Px4Link.publish) fills the inputs from a Truth; the
# PX4 link's per-step path fills them from the plant's arrays in compiled code (gather_sensor_inputs,
# mavlink_bridge.px4_wire.frames_from_plant). Both then run sensor_step on the suite's records.

# SensorInputs: what the sensors read of the truth, one flat array
IN_FORCE, IN_RATES, IN_QUAT, IN_POS, IN_VEL, IN_ALT, IN_SIZE = 0, 3, 6, 10, 13, 16, 17
# SensorParams.ints
I_IMU_INTERVAL, I_MAG_INTERVAL, I_BARO_INTERVAL, I_GPS_INTERVAL, I_GPS_DELAY, I_SIZE = 0, 1, 2, 3, 4, 5
# SensorParams.floats
(P_BARO_NOISE, P_GPS_H_SIGMA, P_GPS_V_SIGMA, P_GPS_VEL_SIGMA, P_GPS_TAU, P_ACCEL_FS, P_GYRO_FS, P_BARO_MIN, P_BARO_MAX,
 P_GPS_MAX_SPEED, P_GPS_MAX_ALT, P_HOME_ALT, P_LAT0, P_LON0, P_SATELLITES, P_FIELD, P_SIZE) = (*range(16), 19)
# noise streams (SensorState.draws, and the order of the seed's spawned streams), noise processes
S_GYRO, S_ACCEL, S_MAG, S_BARO, S_GPS, N_STREAMS = 0, 1, 2, 3, 4, 5
# SensorState.clock (int64): sample clocks, the GPS error's time, held groups, delay line, draw cursors
(C_LAST, C_MAG_DUE, C_BARO_DUE, C_GPS_DUE, C_GPS_ERROR_TIME, C_HELD, C_RING_HEAD, C_RING_COUNT, C_FIX_TIME,
 C_HELD_FIX_TIME, C_CURSOR) = range(11)
C_SIZE = C_CURSOR + N_STREAMS
# a GPS fix (SensorState.fix, .held_fix): GpsFix's fields but time (in the clock)
G_LAT, G_LON, G_ALT, G_VEL, G_EPH, G_EPV, G_SATELLITES, G_FIX_TYPE, G_SIZE = 0, 1, 2, 3, 6, 7, 8, 9, 10
HAS_FIX = 16                          # sensor_step's result: a GPS fix in SensorState.fix
HELD_FIX = 16                         # clock[C_HELD]: a fix is held (for a stuck GPS)
REFILL = 32                           # result bit REFILL << stream: that stream's block is used up
RING_FULL = 32 << N_STREAMS           # result: the delay line needs room for the next sample
NEEDS_SERVICE = RING_FULL | (((1 << N_STREAMS) - 1) * REFILL)
NO_TIME = -2 ** 62                    # a clock entry not set yet (also: a sample clock before its first sample)
BLOCK = 1024                          # normal draws per stream are drawn BLOCK samples at a time


class SensorParams(NamedTuple):
    """What the sensor step reads (built once per suite)."""

    ints: np.ndarray          # I_* layout (us)
    floats: np.ndarray        # P_* layout (SI; the WMM field in gauss at P_FIELD)


class SensorState(NamedTuple):
    """What the sensor step advances, in place (SensorSuite.reset rebuilds it, but not ``faults``)."""

    noise: np.ndarray         # [3, GM_SIZE] the gyro, accel and mag processes (S_GYRO, S_ACCEL, S_MAG)
    draws: np.ndarray         # [N_STREAMS, BLOCK, 6] standard normal draws of each stream (baro: column 0)
    clock: np.ndarray         # C_* layout, int64
    gps_error: np.ndarray     # the GPS position error (Gauss-Markov), NED m
    ring_time: np.ndarray     # the GPS delay line, a ring: sim time of each entry (int64)
    ring: np.ndarray          # [capacity, 6] position and velocity NED of each entry
    held: np.ndarray          # values of each group's latest sample (for a stuck sensor)
    fix: np.ndarray           # G_* of this step's fix (when the result has HAS_FIX)
    held_fix: np.ndarray      # G_* of the latest fix sent (for a stuck GPS)
    faults: np.ndarray        # [5, F_SIZE] SensorFaults.table
    values: np.ndarray        # this step's readings (SensorSample.values layout)
    work: np.ndarray          # scratch: the DCM (9), the field in the body (3), the GPS position (3)


@njit(cache=True)
def reproject(lat0_rad, lon0_rad, north_m, east_m):
    """(lat, lon) in degrees of a local point: PX4's MapProjection::reproject (azimuthal equidistant)."""
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = np.hypot(x, y)
    if c == 0.0:
        return np.degrees(lat0_rad), np.degrees(lon0_rad)
    sin_c, cos_c = np.sin(c), np.cos(c)
    sin_lat0, cos_lat0 = np.sin(lat0_rad), np.cos(lat0_rad)
    lat = np.arcsin(cos_c * sin_lat0 + x * sin_c * cos_lat0 / c)
    lon = lon0_rad + np.arctan2(y * sin_c, c * cos_lat0 * cos_c - x * sin_lat0 * sin_c)
    return np.degrees(lat), np.degrees(lon)


@njit(cache=True)
def _next_due(due_us, interval_us, t_us):
    """The next sample time of a clock due at due_us that fired at t_us (re-anchored after a gap)."""
    return t_us + interval_us if due_us + interval_us <= t_us else due_us + interval_us


@njit(cache=True, inline="always")
def _noisy(state, stream, dt_s, true_value, fault, full_scale, at):
    """One reading of a Gauss-Markov sensor into state.values[at:at+3], drawing the stream's next row."""
    process = state.noise[stream]
    gauss_markov_coefficients(process, dt_s)
    row = state.clock[C_CURSOR + stream]
    gauss_markov_read(true_value, state.draws[stream], row, process, fault[F_NOISE_SCALE], fault[F_BIAS], full_scale,
                      state.values, at)
    state.clock[C_CURSOR + stream] = row + 1


@njit(cache=True)
def _gps_fix(t_us, ints, p, state):
    """The truth of delay_us ago with its position error into state.fix; False until the delay line
    has filled (module docstring)."""
    clock, ring_time, ring = state.clock, state.ring_time, state.ring
    capacity = ring_time.size
    target = t_us - ints[I_GPS_DELAY]
    head, count, old = clock[C_RING_HEAD], clock[C_RING_COUNT], -1
    while count > 0 and ring_time[head] <= target:
        old, head, count = head, (head + 1) % capacity, count - 1
    if old < 0:
        return False
    clock[C_RING_HEAD], clock[C_RING_COUNT] = old, count + 1      # keep it: it may serve the next fix too
    old_time = ring_time[old]
    last = clock[C_GPS_ERROR_TIME]
    dt = (old_time - last) * 1e-6 if last != NO_TIME else 0.0
    clock[C_GPS_ERROR_TIME] = old_time
    phi = math.exp(-dt / p[P_GPS_TAU])
    fault = state.faults[FAULT_GPS]
    scale = fault[F_NOISE_SCALE]
    row = clock[C_CURSOR + S_GPS]
    n = state.draws[S_GPS, row]
    clock[C_CURSOR + S_GPS] = row + 1
    error, fix = state.gps_error, state.fix
    north_east_down = state.work[12:15]
    for i in range(3):
        sigma = scale * (p[P_GPS_V_SIGMA] if i == 2 else p[P_GPS_H_SIGMA])
        error[i] = sigma * n[i] if dt == 0.0 else phi * error[i] + sigma * math.sqrt(1 - phi * phi) * n[i]
        north_east_down[i] = ring[old, i] + error[i] + fault[F_BIAS]
    fix[G_LAT], fix[G_LON] = reproject(p[P_LAT0], p[P_LON0], north_east_down[0], north_east_down[1])
    speed2 = 0.0
    for i in range(3):
        fix[G_VEL + i] = ring[old, 3 + i] + scale * p[P_GPS_VEL_SIGMA] * n[3 + i]
        speed2 += fix[G_VEL + i] * fix[G_VEL + i]
    speed = math.sqrt(speed2)
    if speed > p[P_GPS_MAX_SPEED]:
        for i in range(3):
            fix[G_VEL + i] = fix[G_VEL + i] * (p[P_GPS_MAX_SPEED] / speed)
    fix[G_ALT] = min(p[P_HOME_ALT] - north_east_down[2], p[P_GPS_MAX_ALT])
    fix[G_EPH], fix[G_EPV] = p[P_GPS_H_SIGMA], p[P_GPS_V_SIGMA]
    fix[G_SATELLITES], fix[G_FIX_TYPE] = p[P_SATELLITES], 3.0
    clock[C_FIX_TIME] = old_time
    return True


@njit(cache=True)
def sensor_step(time_us, inputs, params, state):
    """Every sensor's reading of one step at sim time time_us (in order of increasing time) from
    ``inputs`` (IN_* layout) into state.values, the fix into state.fix: the models of the module
    docstring, then the faults (off: no sample; stuck: the last sample before the fault). Returns
    the HAS_* bits of the groups sampled, HAS_FIX, and the NEEDS_SERVICE bits that the caller must
    serve before the next step (SensorSuite.service)."""
    params, state = SensorParams(*params), SensorState(*state)
    ints, p, clock, faults, values = params.ints, params.floats, state.clock, state.faults, state.values
    t = time_us
    last = clock[C_LAST]
    dt_s = (t - last) * 1e-6 if last != NO_TIME and t > last else ints[I_IMU_INTERVAL] * 1e-6
    clock[C_LAST] = t
    values[:] = 0.0
    _noisy(state, S_ACCEL, dt_s, inputs[IN_FORCE:IN_FORCE + 3], faults[FAULT_ACCEL], p[P_ACCEL_FS], 0)
    _noisy(state, S_GYRO, dt_s, inputs[IN_RATES:IN_RATES + 3], faults[FAULT_GYRO], p[P_GYRO_FS], 3)
    has = HAS_ACCEL | HAS_GYRO
    if t >= clock[C_MAG_DUE]:
        clock[C_MAG_DUE] = _next_due(clock[C_MAG_DUE], ints[I_MAG_INTERVAL], t)
        dcm = state.work[0:9].reshape((3, 3))
        dcm_body_to_ned(inputs[IN_QUAT:IN_QUAT + 4], dcm)
        body = state.work[9:12]
        for i in range(3):             # R^T field
            body[i] = dcm[0, i] * p[P_FIELD] + dcm[1, i] * p[P_FIELD + 1] + dcm[2, i] * p[P_FIELD + 2]
        _noisy(state, S_MAG, ints[I_MAG_INTERVAL] * 1e-6, body, faults[FAULT_MAG], np.inf, 6)
        has |= HAS_MAG
    if t >= clock[C_BARO_DUE]:
        clock[C_BARO_DUE] = _next_due(clock[C_BARO_DUE], ints[I_BARO_INTERVAL], t)
        temperature_k, pressure_pa, _ = isa(inputs[IN_ALT])
        row = clock[C_CURSOR + S_BARO]
        clock[C_CURSOR + S_BARO] = row + 1
        fault = faults[FAULT_BARO]
        pb = pressure_pa + fault[F_NOISE_SCALE] * p[P_BARO_NOISE] * state.draws[S_BARO, row, 0] + fault[F_BIAS]
        pb = min(p[P_BARO_MAX], max(p[P_BARO_MIN], pb)) if not math.isnan(pb) else pb
        values[9], values[10], values[11] = pb, temperature_k - 273.15, pressure_altitude_m(pb)
        has |= HAS_BARO
    # the delay line: this sample at its end
    capacity = state.ring_time.size
    end = (clock[C_RING_HEAD] + clock[C_RING_COUNT]) % capacity
    state.ring_time[end] = t
    for i in range(3):
        state.ring[end, i] = inputs[IN_POS + i]
        state.ring[end, 3 + i] = inputs[IN_VEL + i]
    clock[C_RING_COUNT] += 1
    gps = False
    if t >= clock[C_GPS_DUE]:
        clock[C_GPS_DUE] = _next_due(clock[C_GPS_DUE], ints[I_GPS_INTERVAL], t)
        gps = _gps_fix(t, ints, p, state)
    held, bits = state.held, clock[C_HELD]
    for g in range(4):                 # off: no sample; stuck: its last sample (HAS_* bit 1 << g)
        bit = 1 << g
        if has & bit:
            if faults[g, F_OFF] != 0.0:
                has &= ~bit
            elif faults[g, F_STUCK] != 0.0 and bits & bit:
                for k in range(3 * g, 3 * g + 3):
                    values[k] = held[k]
    if gps:
        if faults[FAULT_GPS, F_OFF] != 0.0:
            gps = False
        elif faults[FAULT_GPS, F_STUCK] != 0.0 and bits & HELD_FIX:
            for k in range(state.fix.size):
                state.fix[k] = state.held_fix[k]
            clock[C_FIX_TIME] = clock[C_HELD_FIX_TIME]
    # every group's latest sample, for a stuck fault. Element loops, not slice copies: a slice copy
    # compiles numba's shape-mismatch message (3.5 s of a cold start's critical path)
    for k in range(6):
        held[k] = values[k]
    bits |= HAS_ACCEL | HAS_GYRO
    for g in (2, 3):
        if has & (1 << g):
            for k in range(3 * g, 3 * g + 3):
                held[k] = values[k]
            bits |= 1 << g
    result = has
    if gps:
        for k in range(state.fix.size):
            state.held_fix[k] = state.fix[k]
        clock[C_HELD_FIX_TIME] = clock[C_FIX_TIME]
        bits |= HELD_FIX
        result |= HAS_FIX
    clock[C_HELD] = bits
    for k in range(N_STREAMS):
        if clock[C_CURSOR + k] >= BLOCK:
            result |= REFILL << k
    if clock[C_RING_COUNT] >= capacity:
        result |= RING_FULL
    return result


@njit(cache=True)
def readings_finite(inputs, state, result):
    """Whether a step's inputs, readings and fix (when the result has one) are all finite: what a
    link checks before it sends (PX4 must never get a NaN; the clipping above keeps NaN)."""
    state = SensorState(*state)
    total = 0.0
    for i in range(inputs.size):
        total += inputs[i]
    for i in range(state.values.size):
        total += state.values[i]
    if result & HAS_FIX:
        for i in range(state.fix.size):
            total += state.fix[i]
    return np.isfinite(total)


@njit(cache=True)
def gather_sensor_inputs(x, accel_ned, gravity, home_alt, inputs):
    """The sensor inputs from the plant's arrays (Plant.outputs), as Plant.truth() computes them:
    the quaternion x[QUAT] normalised, the specific force R^T (a - g) with R of the plant's
    (unnormalised) quaternion, rates, position, velocity, altitude AMSL. Rigid state layout:
    sitl.rigid_body (POS 0, VEL 3, QUAT 6, RATE 10)."""
    unit_quaternion(x, inputs, IN_QUAT)
    specific_force_frd(x, accel_ned, gravity, inputs, IN_FORCE)
    for i in range(3):
        inputs[IN_RATES + i] = x[10 + i]
        inputs[IN_POS + i] = x[i]
        inputs[IN_VEL + i] = x[3 + i]
    inputs[IN_ALT] = home_alt - x[2]


class SensorSuite:
    """All sensors of one vehicle; ``sample(truth)`` once per step, in order of increasing time.

    The suite's state is in flat records (``params``, ``state``: SensorParams, SensorState) that the
    compiled ``sensor_step`` advances; a caller that runs it itself (the PX4 link's per-step path)
    passes ``records()`` and then calls ``service(result)``."""

    def __init__(self, home: Home, config: SensorConfig = SensorConfig(), imu_interval_us: int = 4000):
        config.check(imu_interval_us)
        home.check()
        self.home = home
        self.config = config
        self.imu_interval_us = imu_interval_us
        self.projection = MapProjection(home.lat_deg, home.lon_deg)
        self.ranges = r = config.ranges or SensorRanges()
        year = config.magnetic_year
        if year is None:
            year = decimal_year(_dt.datetime.now(_dt.timezone.utc))
        self.field_ned_gauss = wmm_field_ned_gauss(home, year)
        c = config
        floats = np.zeros(P_SIZE)
        floats[:P_FIELD] = (c.baro_noise_pa, c.gps_horizontal_sigma_m, c.gps_vertical_sigma_m, c.gps_velocity_sigma_m_s,
                            c.gps_correlation_time_s, r.accel_m_s2, r.gyro_rad_s, r.baro_min_pa, r.baro_max_pa,
                            r.gps_max_speed_m_s, r.gps_max_altitude_m, home.alt_m, self.projection.lat_rad,
                            self.projection.lon_rad, c.gps_satellites)
        floats[P_FIELD:P_FIELD + 3] = self.field_ned_gauss
        self.params = SensorParams(np.array([imu_interval_us, c.mag_interval_us, c.baro_interval_us, c.gps_interval_us,
                                             c.gps_delay_us], np.int64), floats)
        self.faults = SensorFaults()          # kept across reset(): a fault is the user's setting
        self.inputs = np.zeros(IN_SIZE)        # scratch: SensorInputs (IN_* layout) of one step
        self.reset()
        self.warm_up()

    def warm_up(self) -> None:
        """Compile (or load) the sensor step now, not in the first step an autopilot waits for; the
        suite is back at its start afterwards."""
        self._result = sensor_step(1, self.inputs, *self.records())
        self.service(self._result)
        self.last_finite()
        self.projection.reproject(0.0, 0.0)          # the monitoring stream's call, from Python
        gather_sensor_inputs(np.eye(1, 13, 6)[0], np.zeros(3), 9.8, 0.0, self.inputs)
        self.reset()

    def reset(self) -> None:
        """Back to the state at construction: same seed, same noise sequence, empty GPS delay line."""
        c = self.config
        self._rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(c.seed).spawn(6)][:N_STREAMS]
        noise = np.stack([gauss_markov_state(model, self._rngs[s])
                          for s, model in ((S_GYRO, c.gyro), (S_ACCEL, c.accel), (S_MAG, c.mag))])
        draws = np.zeros((N_STREAMS, BLOCK, 6))
        clock = np.full(C_SIZE, NO_TIME, np.int64)
        clock[[C_HELD, C_RING_HEAD, C_RING_COUNT, C_FIX_TIME, C_HELD_FIX_TIME]] = 0
        clock[C_CURSOR:] = BLOCK                 # every block to be drawn: service() below
        capacity = 2 * ((c.gps_delay_us + c.gps_interval_us) // self.imu_interval_us + 4)
        self.state = SensorState(noise, draws, clock, np.zeros(3), np.zeros(capacity, np.int64), np.zeros((capacity, 6)),
                                 np.zeros(12), np.zeros(G_SIZE), np.zeros(G_SIZE), self.faults.table, np.zeros(12),
                                 np.zeros(15))
        self.service(NEEDS_SERVICE & ~RING_FULL)
        self._records = (tuple(self.params), tuple(self.state))

    def records(self) -> tuple[tuple, tuple]:
        """(params, state) as the plain tuples sensor_step takes (valid until the next reset or service)."""
        return self._records

    def service(self, result: int) -> None:
        """After a sensor_step: draw the next block of every stream that used its block up, and
        double a full delay line (the draws are those of the stream's generator, in order)."""
        if not result & NEEDS_SERVICE:
            return
        s = self.state
        for k in range(N_STREAMS):
            if result & (REFILL << k):
                if k == S_BARO:
                    s.draws[k, :, 0] = self._rngs[k].standard_normal(BLOCK)
                else:
                    s.draws[k] = self._rngs[k].standard_normal((BLOCK, 6))
                s.clock[C_CURSOR + k] = 0
        if result & RING_FULL:
            head, count, capacity = s.clock[C_RING_HEAD], s.clock[C_RING_COUNT], s.ring_time.size
            order = (head + np.arange(count)) % capacity
            ring_time = np.zeros(2 * capacity, np.int64)
            ring = np.zeros((2 * capacity, 6))
            ring_time[:count], ring[:count] = s.ring_time[order], s.ring[order]
            s.clock[C_RING_HEAD] = 0
            self.state = s._replace(ring_time=ring_time, ring=ring)
            self._records = (tuple(self.params), tuple(self.state))

    # -- one step ------------------------------------------------------------------------------
    def sample(self, truth: Truth) -> SensorSample:
        """The readings of one step from a Truth (the reference path: the same compiled step)."""
        inputs = self.inputs
        inputs[IN_FORCE:IN_FORCE + 3] = truth.specific_force_frd_m_s2
        inputs[IN_RATES:IN_RATES + 3] = truth.angular_velocity_frd_rad_s
        inputs[IN_QUAT:IN_QUAT + 4] = truth.quaternion_wxyz
        inputs[IN_POS:IN_POS + 3] = truth.position_ned_m
        inputs[IN_VEL:IN_VEL + 3] = truth.velocity_ned_m_s
        inputs[IN_ALT] = truth.altitude_amsl_m
        result = self._result = sensor_step(int(truth.time_us), inputs, *self._records)
        self.service(result)
        return SensorSample(truth.time_us, self.state.values.copy(), result & 0xF,
                            self.last_fix() if result & HAS_FIX else None)

    def last_finite(self) -> bool:
        """Whether the last sample's inputs, readings and fix are all finite (readings_finite)."""
        return bool(readings_finite(self.inputs, self._records[1], self._result))

    def last_fix(self) -> GpsFix:
        """The fix of the latest step that had one (state.fix) as a GpsFix."""
        f = self.state.fix
        return GpsFix(time_us=int(self.state.clock[C_FIX_TIME]), lat_deg=float(f[G_LAT]), lon_deg=float(f[G_LON]),
                      alt_m=float(f[G_ALT]), velocity_ned_m_s=f[G_VEL:G_VEL + 3].copy(), eph_m=float(f[G_EPH]),
                      epv_m=float(f[G_EPV]), satellites=int(f[G_SATELLITES]), fix_type=int(f[G_FIX_TYPE]))
