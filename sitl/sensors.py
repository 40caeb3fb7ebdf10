"""Sensor models for the autopilot links: IMU, magnetometer, barometer, GPS, and PX4's map projection.

Everything is computed from the plant's :class:`~sitl.types.Truth` in SI units (NED, FRD); the links
convert to wire units. Every noise source draws from its own stream of one seeded
``numpy.random.SeedSequence``, so a run is reproducible and adding a GPS sample never changes the IMU
noise.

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
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from sitl.atmosphere import STANDARD_GRAVITY_M_S2, isa, pressure_altitude_m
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
        """(lat, lon) in degrees of a local point (PX4 MapProjection::reproject)."""
        x = north_m / EARTH_RADIUS_M
        y = east_m / EARTH_RADIUS_M
        c = math.hypot(x, y)
        if c == 0.0:
            return math.degrees(self.lat_rad), math.degrees(self.lon_rad)
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * self._sin_lat + x * sin_c * self._cos_lat / c)
        lon = self.lon_rad + math.atan2(y * sin_c, c * self._cos_lat * cos_c - x * self._sin_lat * sin_c)
        return math.degrees(lat), math.degrees(lon)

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


@njit(cache=True)
def gauss_markov_read(true_value, rows, row, state, scale, offset, full_scale, out, at):
    """One 3-axis reading: out[at:at+3] = true + scale (b + b0 + sigma_w w) + offset, saturated at
    +-full_scale, after the bias step b <- phi b + sigma_b w' (module docstring). ``rows[row]``
    are this sample's six standard normal draws (three for the bias, three for the white noise);
    state = (b 3, turn-on bias b0 3, phi, sigma_b, sigma_w)."""
    phi, sigma_b, sigma_w = state[6], state[7], state[8]
    for i in range(3):
        b = state[i]
        if sigma_b > 0.0:
            b = phi * b + sigma_b * rows[row, i]
            state[i] = b
        v = true_value[i] + scale * (b + state[3 + i] + sigma_w * rows[row, 3 + i]) + offset
        out[at + i] = min(full_scale, max(-full_scale, v))


class _GaussMarkov3:
    """White noise plus a first-order Gauss-Markov bias, discretised exactly for the sample interval
    (``gauss_markov_read``, compiled: this runs twice in every step of the daemon). Normal draws come
    in blocks of BLOCK samples; the sequence is fixed by the seed."""

    BLOCK = 1024
    _ZERO = np.zeros(3)

    def __init__(self, model: NoiseModel, rng: np.random.Generator):
        self.model = model
        self.rng = rng
        self.state = np.zeros(9)
        if model.turn_on_bias_sigma > 0:
            self.state[3:6] = rng.normal(0.0, model.turn_on_bias_sigma, 3)
        self._rows = np.empty((0, 6))
        self._next = 0
        self._dt = None

    def white_sigma(self, dt_s: float) -> float:
        return self.model.noise_density / math.sqrt(dt_s)

    def _coefficients(self, dt_s: float) -> None:
        m = self.model
        self._dt = dt_s
        phi = math.exp(-dt_s / m.bias_correlation_time_s)
        sigma_b = math.sqrt(m.random_walk ** 2 * m.bias_correlation_time_s / 2.0 * (1.0 - phi ** 2))
        self.state[6:9] = phi, sigma_b, self.white_sigma(dt_s)

    def read(self, dt_s: float, true_value: np.ndarray, scale: float, offset: float, full_scale: float,
             out: np.ndarray, at: int) -> None:
        """out[at:at+3]: the reading of true_value, taken dt_s after the previous one."""
        if dt_s != self._dt:
            self._coefficients(dt_s)
        if self._next == len(self._rows):
            self._rows = self.rng.standard_normal((self.BLOCK, 6))
            self._next = 0
        gauss_markov_read(true_value, self._rows, self._next, self.state, scale, offset, full_scale, out, at)
        self._next += 1

    def sample(self, dt_s: float) -> np.ndarray:
        """The noise alone (bias plus white noise) of one sample."""
        out = np.empty(3)
        self.read(dt_s, self._ZERO, 1.0, 0.0, math.inf, out, 0)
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


@dataclass
class SensorFault:
    """One sensor's fault: ``off`` (no samples at all), ``stuck`` (repeats its last sample), a ``bias``
    added to every axis (m/s^2, rad/s, gauss, Pa; GPS: metres on north, east and down) and a
    ``noise_scale`` on its noise. The defaults are a healthy sensor."""

    off: bool = False
    stuck: bool = False
    bias: float = 0.0
    noise_scale: float = 1.0


@dataclass
class SensorFaults:
    accel: SensorFault = field(default_factory=SensorFault)
    gyro: SensorFault = field(default_factory=SensorFault)
    mag: SensorFault = field(default_factory=SensorFault)
    baro: SensorFault = field(default_factory=SensorFault)
    gps: SensorFault = field(default_factory=SensorFault)      # off = GPS loss (no fix)

    def any_off_or_stuck(self) -> bool:
        a, g, m, b, p = self.accel, self.gyro, self.mag, self.baro, self.gps       # every step: no generator
        return a.off or a.stuck or g.off or g.stuck or m.off or m.stuck or b.off or b.stuck or p.off or p.stuck


_FIRST_SAMPLE = -2 ** 62                  # a sample clock's due time before its first sample


def _next_due(due_us: int, interval_us: int, t_us: int) -> int:
    """The next sample time of a clock due at due_us that fired at t_us (re-anchored after a gap)."""
    return t_us + interval_us if due_us + interval_us <= t_us else due_us + interval_us


class SensorSuite:
    """All sensors of one vehicle; ``sample(truth)`` once per step, in order of increasing time."""

    def __init__(self, home: Home, config: SensorConfig = SensorConfig(), imu_interval_us: int = 4000):
        config.check(imu_interval_us)
        home.check()
        self.home = home
        self.config = config
        self.imu_interval_us = imu_interval_us
        self.projection = MapProjection(home.lat_deg, home.lon_deg)
        self.ranges = config.ranges or SensorRanges()
        year = config.magnetic_year
        if year is None:
            year = decimal_year(_dt.datetime.now(_dt.timezone.utc))
        self.field_ned_gauss = wmm_field_ned_gauss(home, year)
        self.faults = SensorFaults()          # kept across reset(): a fault is the user's setting
        # compile (or load) the noise step now, not in the first step an autopilot waits for
        gauss_markov_read(np.zeros(3), np.zeros((1, 6)), 0, np.zeros(9), 1.0, 0.0, 1.0, np.empty(3), 0)
        self.reset()

    def reset(self) -> None:
        """Back to the state at construction: same seed, same noise sequence, empty GPS delay line."""
        c = self.config
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(c.seed).spawn(6)]
        self._gyro = _GaussMarkov3(c.gyro, streams[0])
        self._accel = _GaussMarkov3(c.accel, streams[1])
        self._mag = _GaussMarkov3(c.mag, streams[2])
        self._baro_rng = streams[3]
        self._gps_rng = streams[4]
        self._gps_error = np.zeros(3)
        self._gps_error_time_us: int | None = None
        self._delay_line: deque[Truth] = deque()
        self._last_time_us: int | None = None
        self._mag_next_us = self._baro_next_us = self._gps_next_us = _FIRST_SAMPLE
        self._held: dict[int, np.ndarray] = {}
        self._held_gps: GpsFix | None = None

    # -- one step ------------------------------------------------------------------------------
    def sample(self, truth: Truth) -> SensorSample:
        t = truth.time_us
        dt_s = (t - self._last_time_us) * 1e-6 if self._last_time_us is not None and t > self._last_time_us \
            else self.imu_interval_us * 1e-6
        self._last_time_us = t
        f = self.faults
        values = np.zeros(12)
        r = self.ranges
        self._accel.read(dt_s, truth.specific_force_frd_m_s2, f.accel.noise_scale, f.accel.bias, r.accel_m_s2,
                         values, 0)
        self._gyro.read(dt_s, truth.angular_velocity_frd_rad_s, f.gyro.noise_scale, f.gyro.bias, r.gyro_rad_s,
                        values, 3)
        has = HAS_ACCEL | HAS_GYRO
        if t >= self._mag_next_us:
            self._mag_next_us = _next_due(self._mag_next_us, self.config.mag_interval_us, t)
            body = rotation_body_to_ned(truth.quaternion_wxyz).T @ self.field_ned_gauss
            self._mag.read(self.config.mag_interval_us * 1e-6, body, f.mag.noise_scale, f.mag.bias, math.inf,
                           values, 6)
            has |= HAS_MAG
        if t >= self._baro_next_us:
            self._baro_next_us = _next_due(self._baro_next_us, self.config.baro_interval_us, t)
            temperature_k, pressure_pa, _ = isa(truth.altitude_amsl_m)
            p = pressure_pa + f.baro.noise_scale * self.config.baro_noise_pa * self._baro_rng.standard_normal() \
                + f.baro.bias
            p = min(r.baro_max_pa, max(r.baro_min_pa, p))
            values[9:12] = p, temperature_k - 273.15, pressure_altitude_m(p)
            has |= HAS_BARO
        self._delay_line.append(truth)
        gps = None
        if t >= self._gps_next_us:
            self._gps_next_us = _next_due(self._gps_next_us, self.config.gps_interval_us, t)
            gps = self._gps_fix(t)
        if f.any_off_or_stuck():
            has, gps = self._apply_off_and_stuck(values, has, gps)
        held = self._held                  # every group's latest sample, for a stuck fault
        held[HAS_ACCEL] = held[HAS_GYRO] = values
        if has & HAS_MAG:
            held[HAS_MAG] = values
        if has & HAS_BARO:
            held[HAS_BARO] = values
        if gps is not None:
            self._held_gps = gps
        return SensorSample(t, values, has, gps)

    def _apply_off_and_stuck(self, values: np.ndarray, has: int, gps: GpsFix | None):
        """A sensor that is off has no sample; a stuck one repeats its last sample (before the fault)."""
        for fault, bit, cols in ((self.faults.accel, HAS_ACCEL, slice(0, 3)), (self.faults.gyro, HAS_GYRO, slice(3, 6)),
                                 (self.faults.mag, HAS_MAG, slice(6, 9)), (self.faults.baro, HAS_BARO, slice(9, 12))):
            if not has & bit:
                continue
            if fault.off:
                has &= ~bit
            elif fault.stuck and bit in self._held:
                values[cols] = self._held[bit][cols]
        gps_fault = self.faults.gps
        if gps is not None and gps_fault.off:
            gps = None
        elif gps is not None and gps_fault.stuck and self._held_gps is not None:
            gps = self._held_gps
        return has, gps

    def _gps_fix(self, t_us: int) -> GpsFix | None:
        """The truth of delay_us ago with its position error; None until the delay line has filled."""
        c = self.config
        target = t_us - c.gps_delay_us
        old = None
        while self._delay_line and self._delay_line[0].time_us <= target:
            old = self._delay_line.popleft()
        if old is None:
            return None
        self._delay_line.appendleft(old)     # keep it: it may serve the next fix too
        dt = (old.time_us - self._gps_error_time_us) * 1e-6 if self._gps_error_time_us is not None else 0.0
        self._gps_error_time_us = old.time_us
        phi = math.exp(-dt / c.gps_correlation_time_s)
        sig = self.faults.gps.noise_scale * np.array([c.gps_horizontal_sigma_m, c.gps_horizontal_sigma_m,
                                                      c.gps_vertical_sigma_m])
        if dt == 0.0:
            self._gps_error = sig * self._gps_rng.standard_normal(3)
        else:
            self._gps_error = phi * self._gps_error + sig * math.sqrt(1 - phi * phi) * self._gps_rng.standard_normal(3)
        pos = old.position_ned_m + self._gps_error + self.faults.gps.bias
        lat, lon = self.projection.reproject(float(pos[0]), float(pos[1]))
        vel = old.velocity_ned_m_s + self.faults.gps.noise_scale * c.gps_velocity_sigma_m_s * self._gps_rng.standard_normal(3)
        speed = float(np.linalg.norm(vel))
        if speed > self.ranges.gps_max_speed_m_s:
            vel = vel * (self.ranges.gps_max_speed_m_s / speed)
        alt = min(self.home.alt_m - float(pos[2]), self.ranges.gps_max_altitude_m)
        return GpsFix(time_us=old.time_us, lat_deg=lat, lon_deg=lon, alt_m=alt,
                      velocity_ned_m_s=vel, eph_m=c.gps_horizontal_sigma_m, epv_m=c.gps_vertical_sigma_m,
                      satellites=c.gps_satellites)
