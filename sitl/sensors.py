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
  the specific force. Both saturate at PX4's id-0 FIFO ranges (+-16 g, +-2000 deg/s).
- Magnetometer: the field of the World Magnetic Model (``pygeomag``) at the home location and date,
  rotated into the body, with Gazebo's noise density, bias random walk and correlation time. EKF2
  checks strength and inclination against its own WMM tables at the GPS position
  (px4-sitl-notes.md §3), which is why this must not be a hand-typed vector.
- Barometer: the ISA pressure at the truth altitude (sitl.atmosphere) with 1 Pa RMS noise (Gazebo),
  the ISA temperature, and the pressure altitude computed from the noisy pressure.
- GPS: the truth delayed by ``delay_us`` (Gazebo: 120 ms), with a first-order Gauss-Markov position
  error (tau 60 s as Gazebo's correlation time) and white velocity noise; lat/lon by PX4's
  MapProjection (azimuthal equidistant, R = 6 371 000 m, autopilot-protocols.md §6.7) so that PX4's
  ground-truth local position equals our truth position.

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

from sitl.atmosphere import STANDARD_GRAVITY_M_S2, isa, pressure_altitude_m
from sitl.types import Truth

EARTH_RADIUS_M = 6371000.0            # PX4 lib/geo CONSTANTS_RADIUS_OF_EARTH
GAUSS_PER_NANOTESLA = 1e-5
ACCEL_RANGE_M_S2 = 16.0 * STANDARD_GRAVITY_M_S2                 # PX4 id-0 FIFO, update_sensors()
GYRO_RANGE_RAD_S = math.radians(2000.0)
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
class NoiseModel:
    """White noise density and Gauss-Markov bias of a 3-axis sensor (units per sqrt(Hz))."""

    noise_density: float
    random_walk: float
    bias_correlation_time_s: float
    turn_on_bias_sigma: float = 0.0


class _GaussMarkov3:
    """White noise plus a first-order Gauss-Markov bias, discretised exactly for the sample interval.
    Normal draws come in blocks (one per sample: three for the bias, three for the white noise), which
    keeps the per-step cost of the daemon low and the sequence fixed by the seed."""

    BLOCK = 1024

    def __init__(self, model: NoiseModel, rng: np.random.Generator):
        self.model = model
        self.rng = rng
        self.turn_on = rng.normal(0.0, model.turn_on_bias_sigma, 3) if model.turn_on_bias_sigma > 0 else np.zeros(3)
        self.bias = np.zeros(3)
        self._draws = np.empty((0, 6))
        self._next = 0
        self._dt = None

    def white_sigma(self, dt_s: float) -> float:
        return self.model.noise_density / math.sqrt(dt_s)

    def _coefficients(self, dt_s: float) -> None:
        m = self.model
        self._dt = dt_s
        self._sigma_w = self.white_sigma(dt_s)
        self._phi = math.exp(-dt_s / m.bias_correlation_time_s)
        self._sigma_b = math.sqrt(m.random_walk ** 2 * m.bias_correlation_time_s / 2.0 * (1.0 - self._phi ** 2))

    def sample(self, dt_s: float) -> np.ndarray:
        if dt_s != self._dt:
            self._coefficients(dt_s)
        if self._next == len(self._draws):
            self._draws = self.rng.standard_normal((self.BLOCK, 6))
            self._next = 0
        row = self._draws[self._next]
        self._next += 1
        if self.model.random_walk > 0.0:
            self.bias = self._phi * self.bias + self._sigma_b * row[:3]
        return self.bias + self.turn_on + self._sigma_w * row[3:]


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


@dataclass
class SensorSample:
    """What the sensors read after one step; ``None`` for a sensor that has no new sample (or is off)."""

    time_us: int
    accel_frd_m_s2: np.ndarray | None
    gyro_frd_rad_s: np.ndarray | None
    mag_frd_gauss: np.ndarray | None = None
    pressure_pa: float | None = None
    temperature_c: float | None = None
    pressure_altitude_m: float | None = None
    gps: GpsFix | None = None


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


@dataclass
class _Due:
    """A sample clock: due at the first call, then every interval_us of sim time."""

    interval_us: int
    next_us: int | None = None

    def take(self, t_us: int) -> bool:
        if self.next_us is not None and t_us < self.next_us:
            return False
        self.next_us = t_us + self.interval_us if self.next_us is None or self.next_us + self.interval_us <= t_us \
            else self.next_us + self.interval_us
        return True


class SensorSuite:
    """All sensors of one vehicle; ``sample(truth)`` once per step, in order of increasing time."""

    def __init__(self, home: Home, config: SensorConfig = SensorConfig(), imu_interval_us: int = 4000):
        config.check(imu_interval_us)
        home.check()
        self.home = home
        self.config = config
        self.imu_interval_us = imu_interval_us
        self.projection = MapProjection(home.lat_deg, home.lon_deg)
        year = config.magnetic_year
        if year is None:
            year = decimal_year(_dt.datetime.now(_dt.timezone.utc))
        self.field_ned_gauss = wmm_field_ned_gauss(home, year)
        self.faults = SensorFaults()          # kept across reset(): a fault is the user's setting
        self._held: dict[str, object] = {}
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
        self._mag_due = _Due(c.mag_interval_us)
        self._baro_due = _Due(c.baro_interval_us)
        self._gps_due = _Due(c.gps_interval_us)

    # -- one step ------------------------------------------------------------------------------
    def sample(self, truth: Truth) -> SensorSample:
        t = truth.time_us
        dt_s = (t - self._last_time_us) * 1e-6 if self._last_time_us is not None and t > self._last_time_us \
            else self.imu_interval_us * 1e-6
        self._last_time_us = t
        f = self.faults
        accel = truth.specific_force_frd_m_s2 + f.accel.noise_scale * self._accel.sample(dt_s) + f.accel.bias
        gyro = truth.angular_velocity_frd_rad_s + f.gyro.noise_scale * self._gyro.sample(dt_s) + f.gyro.bias
        if np.abs(accel).max() > ACCEL_RANGE_M_S2:
            accel = np.clip(accel, -ACCEL_RANGE_M_S2, ACCEL_RANGE_M_S2)
        if np.abs(gyro).max() > GYRO_RANGE_RAD_S:
            gyro = np.clip(gyro, -GYRO_RANGE_RAD_S, GYRO_RANGE_RAD_S)
        out = SensorSample(t, self._faulted("accel", accel), self._faulted("gyro", gyro))
        if self._mag_due.take(t):
            r_bn = rotation_body_to_ned(truth.quaternion_wxyz)
            noise = self._mag.sample(self.config.mag_interval_us * 1e-6)
            out.mag_frd_gauss = self._faulted("mag", r_bn.T @ self.field_ned_gauss + f.mag.noise_scale * noise
                                              + f.mag.bias)
        if self._baro_due.take(t):
            temperature_k, pressure_pa, _ = isa(truth.altitude_amsl_m)
            p = self._faulted("baro", pressure_pa + f.baro.noise_scale * self.config.baro_noise_pa
                              * self._baro_rng.standard_normal() + f.baro.bias)
            if p is not None:
                out.pressure_pa = p
                out.temperature_c = temperature_k - 273.15
                out.pressure_altitude_m = pressure_altitude_m(p)
        self._delay_line.append(truth)
        if self._gps_due.take(t):
            fix = self._gps_fix(t)
            out.gps = None if fix is None else self._faulted("gps", fix)
        return out

    def _faulted(self, name: str, value):
        """The sample as the faulty sensor gives it: None when off, its last sample when stuck."""
        fault = getattr(self.faults, name)
        if fault.off:
            return None
        if fault.stuck and name in self._held:
            return self._held[name]
        self._held[name] = value
        return value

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
        return GpsFix(time_us=old.time_us, lat_deg=lat, lon_deg=lon, alt_m=self.home.alt_m - float(pos[2]),
                      velocity_ned_m_s=vel, eph_m=c.gps_horizontal_sigma_m, epv_m=c.gps_vertical_sigma_m,
                      satellites=c.gps_satellites)
