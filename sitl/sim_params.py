"""Live simulation parameters: wind and faults as named, range-checked values with an apply callback.

One table serves three sources: the monitoring link's PARAM protocol (mavlink_bridge/monitor.py),
the command line (``--param NAME=VALUE``) and scenario files (sitl/scenario.py). Names are MAVLink
param_ids (at most 16 characters, upper case, digits and ``_``); values are floats (the MAVLink
wire type is REAL32, so integer-valued parameters such as switches are sent as floats and must be
whole numbers, below 2^24 to stay exact in float32). Motors and servos are numbered from 1 in the
airframe file's [[rotor]] / [[servo]] order.

Threads: the monitoring link's receiver thread calls :meth:`ParamTable.request` (check, store,
queue); the daemon thread calls :meth:`ParamTable.apply_pending` between plant steps, so the plant
is only ever changed between steps. :meth:`ParamTable.set` applies at once (before the loop starts).

Other helpers add their parameters with :func:`register_provider`: a provider gets the
:class:`SimContext` and returns :class:`Param` objects, e.g. battery faults acting on
``context.plant.propulsion`` or sensor faults acting on ``context.link``'s sensor suite.
"""
from __future__ import annotations

import difflib
import math
import re
import threading
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from . import propulsion
from .battery import B_CAPACITY_AS, B_RS, B_RT, B_SERIES, B_TAU
from .wind import Wind

NAME_RE = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
FLOAT32_EXACT_INT = 2 ** 24


class ParamError(ValueError):
    """A parameter name or value was refused; the message says which and what was expected."""


@dataclass(frozen=True)
class Param:
    name: str
    default: float
    min: float
    max: float
    doc: str
    apply: Callable[[float], None]
    integer: bool = False


@dataclass
class SimContext:
    """What a parameter provider may act on."""

    plant: Any
    wind: Wind
    link: Any = None


PROVIDERS: list[Callable[[SimContext], Iterable[Param]]] = []


def register_provider(provider: Callable[[SimContext], Iterable[Param]]):
    """Add a source of parameters to every table built afterwards (usable as a decorator)."""
    PROVIDERS.append(provider)
    return provider


class ParamTable:
    """Ordered parameters with their current values (the MAVLink param_index is the position)."""

    def __init__(self, params: Iterable[Param] = ()):
        self._params: dict[str, Param] = {}
        self._values: dict[str, float] = {}
        self._pending: list[tuple[str, float, float]] = []
        self._lock = threading.Lock()
        for p in params:
            self.add(p)

    def add(self, p: Param) -> None:
        if not NAME_RE.match(p.name):
            raise ParamError(f"parameter name {p.name!r}: expected 1-16 characters A-Z, 0-9, _ starting with a letter")
        if p.name in self._params:
            raise ParamError(f"parameter {p.name} defined twice")
        if not (p.min <= p.default <= p.max):
            raise ParamError(f"parameter {p.name}: default {p.default} outside its range [{p.min}, {p.max}]")
        self._params[p.name] = p
        self._values[p.name] = float(p.default)

    def __len__(self) -> int:
        return len(self._params)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    @property
    def names(self) -> list[str]:
        return list(self._params)

    def param(self, name: str) -> Param:
        try:
            return self._params[name]
        except KeyError:
            close = difflib.get_close_matches(str(name), list(self._params), n=4, cutoff=0.75)
            hint = f"; similar: {', '.join(close)}" if close else "; `sitl params` lists them"
            raise ParamError(f"unknown parameter {name!r}{hint}") from None

    def index(self, name: str) -> int:
        self.param(name)
        return self.names.index(name)

    def value(self, name: str) -> float:
        self.param(name)
        with self._lock:
            return self._values[name]

    def check(self, name: str, value: float) -> float:
        """The value as it would be stored; ParamError naming the parameter and its range if refused."""
        p = self.param(name)
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParamError(f"{name}: {value!r} is not a number") from None
        if not math.isfinite(v):
            raise ParamError(f"{name}: {v} is not a finite number")
        if not (p.min <= v <= p.max):
            raise ParamError(f"{name}: {v:g} outside [{p.min:g}, {p.max:g}] ({p.doc})")
        if p.integer and v != round(v):
            raise ParamError(f"{name}: {v:g} is not a whole number ({p.doc})")
        return v

    def set(self, name: str, value: float) -> float:
        """Check and apply now (daemon thread, or before the loop runs)."""
        v = self.check(name, value)
        with self._lock:
            old = self._values[name]
            self._values[name] = v
        try:
            self._params[name].apply(v)
        except Exception:
            with self._lock:
                self._values[name] = old
            raise
        return v

    def request(self, name: str, value: float) -> float:
        """Check and store now, apply at the next :meth:`apply_pending` (any thread)."""
        v = self.check(name, value)
        with self._lock:
            self._pending.append((name, v, self._values[name]))
            self._values[name] = v
        return v

    @property
    def has_pending(self) -> bool:
        """Whether a request waits for apply_pending."""
        return bool(self._pending)

    def apply_pending(self) -> tuple[list[tuple[str, float]], list[str]]:
        """Apply queued requests in order. Returns (applied (name, value) pairs, messages for any an
        apply callback refused; that parameter then goes back to its previous value)."""
        with self._lock:
            pending, self._pending = self._pending, []
        applied, problems = [], []
        for name, v, old in pending:
            try:
                self._params[name].apply(v)
                applied.append((name, v))
            except Exception as e:          # the callback's own check: report it, keep the old value
                with self._lock:
                    self._values[name] = old
                problems.append(f"{name}: {e}")
        return applied, problems

    def describe(self) -> list[dict]:
        return [{"name": p.name, "value": self._values[p.name], "default": p.default, "min": p.min, "max": p.max,
                 "doc": p.doc} for p in self._params.values()]


def parse_assignment(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` (command line, scenario files) -> (NAME, value); ParamError if malformed."""
    name, sep, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not sep or not name or not raw:
        raise ParamError(f"{text!r}: expected NAME=VALUE, e.g. SIM_WIND_SPD=5")
    try:
        return name, float(raw)
    except ValueError:
        raise ParamError(f"{name}: {raw!r} is not a number") from None


# --- wind ---------------------------------------------------------------------------------------
def wind_params(wind: Wind) -> list[Param]:
    s = wind.settings

    def setter(attr):
        def apply(v):
            setattr(s, attr, v)
        return apply

    return [
        Param("SIM_WIND_SPD", 0.0, 0.0, 50.0, "mean horizontal wind speed, m/s", setter("speed_m_s")),
        Param("SIM_WIND_DIR", 0.0, 0.0, 360.0, "direction the mean wind comes from, deg clockwise from north",
              setter("direction_deg")),
        Param("SIM_WIND_D", 0.0, -10.0, 10.0, "vertical mean wind, m/s, positive downward", setter("down_m_s")),
        Param("SIM_GUST_AMP", 0.0, 0.0, 30.0, "peak of the 1-cosine gusts along the mean wind, m/s (0: none)",
              setter("gust_amplitude_m_s")),
        Param("SIM_GUST_DUR", 2.0, 0.1, 60.0, "duration of one gust, s", setter("gust_duration_s")),
        Param("SIM_GUST_INT", 10.0, 0.1, 3600.0, "mean time between gusts (Poisson), s", setter("gust_interval_s")),
        Param("SIM_TURB_W20", 0.0, 0.0, 30.0, "Dryden intensity: wind speed at 20 ft, m/s (MIL-F-8785C light "
              "7.7, moderate 15.4, severe 23.2; 0: none)", setter("turbulence_w20_m_s")),
        Param("SIM_TURB_LSCALE", 1.0, 0.1, 10.0, "scale on the MIL-F-8785C turbulence scale lengths",
              setter("turbulence_scale")),
        Param("SIM_WIND_SEED", 0.0, 0.0, FLOAT32_EXACT_INT - 1, "seed of gusts and turbulence (setting it restarts them)",
              lambda v: wind.reseed(int(v)), integer=True),
    ]


# --- plant faults (sitl/faults.py) --------------------------------------------------------------
def plant_fault_params(plant) -> list[Param]:
    f = plant.faults
    params: list[Param] = []

    def fault_setter(array, i, convert=float):
        def apply(v):
            old = array[i]
            array[i] = convert(v)
            try:
                plant.update_faults()
            except ValueError:
                array[i] = old
                plant.update_faults()
                raise
        return apply

    for i, rotor in enumerate(plant.airframe.rotors):
        n = i + 1
        params += [
            Param(f"SIM_MOT{n}_FAIL", 0.0, 0.0, 1.0, f"motor {n} ({rotor.name}) failed: its ESC stops driving it (0/1)",
                  fault_setter(f.motor_failed, i, bool), integer=True),
            Param(f"SIM_MOT{n}_EFF", 1.0, 0.0, 1.0, f"motor {n} ({rotor.name}) efficiency: fraction of the throttle "
                  "the drive delivers", fault_setter(f.motor_efficiency, i)),
            Param(f"SIM_PROP{n}_CT", 1.0, 0.0, 1.0, f"propeller {n} ({rotor.name}) damage: fraction of its thrust "
                  "coefficient kept", fault_setter(f.propeller_thrust_scale, i)),
        ]
    for k, servo in enumerate(plant.airframe.servos):
        n = k + 1
        jam = {"mode": 0, "angle_rad": 0.0}

        def apply_jam(k=k, jam=jam):
            if jam["mode"] == 0:
                angle = math.nan
            elif jam["mode"] == 1:
                angle = jam["angle_rad"]
            else:
                angle = float(plant.truth().servo_angle_rad[k])
            f.servo_jam_rad[k] = angle
            plant.update_faults()

        def set_mode(v, apply_jam=apply_jam, jam=jam):
            jam["mode"] = int(v)
            apply_jam()

        def set_angle(v, apply_jam=apply_jam, jam=jam):
            jam["angle_rad"] = math.radians(v)
            if jam["mode"] == 1:
                apply_jam()

        lo, hi = math.degrees(servo.min_rad), math.degrees(servo.max_rad)
        params += [
            Param(f"SIM_SRV{n}_JAM", 0.0, 0.0, 2.0, f"servo {n} ({servo.name}) jammed: 0 free, 1 at SIM_SRV{n}_JAM_DEG, "
                  "2 where it is when set", set_mode, integer=True),
            Param(f"SIM_SRV{n}_JAM_DEG", 0.0 if lo <= 0.0 <= hi else lo, lo, hi,
                  f"angle servo {n} ({servo.name}) jams at when SIM_SRV{n}_JAM = 1, deg", set_angle),
            Param(f"SIM_SRV{n}_RATE", 1.0, 0.001, 1.0, f"servo {n} ({servo.name}) slowed: fraction of its rate limit",
                  fault_setter(f.servo_rate_scale, k)),
        ]
    return params


# --- drive faults (propulsion.set_drive_fault) ------------------------------------------------------
def drive_fault_params(plant) -> list[Param]:
    """Per motor: one open phase and an ESC desync, at the fidelity levels that represent them
    (propulsion.OPEN_PHASE_LEVELS, DESYNC_LEVELS; the others do not list them)."""
    level = propulsion.LEVELS[plant.fidelity]
    params: list[Param] = []
    for i, rotor in enumerate(plant.airframe.rotors):
        n = i + 1
        if level in propulsion.OPEN_PHASE_LEVELS:
            params.append(Param(f"SIM_MOT{n}_OPEN", 0.0, 0.0, 3.0, f"motor {n} ({rotor.name}) open phase: 0 none, "
                                "1 a, 2 b, 3 c (winding disconnected)",
                                lambda v, i=i: plant.set_drive_fault(i, open_phase=int(v)), integer=True))
        if level in propulsion.DESYNC_LEVELS:
            params.append(Param(f"SIM_MOT{n}_DESYNC", 0.0, 0.0, 1.0, f"motor {n} ({rotor.name}) ESC desync: it "
                                "loses the rotor's angle and commutates blind (0/1)",
                                lambda v, i=i: plant.set_drive_fault(i, desync=bool(v)), integer=True))
    return params


# --- battery faults (sitl/battery.py's pack parameters, read by the kernel every step) -----------------
def battery_fault_params(plant) -> list[Param]:
    """A weak, worn or damaged pack, by scaling battery.py's B_* pack parameters in place. The SOC is
    a state (eq. 38 divides by the capacity at every step), so a capacity scale set in flight makes
    the rest of the charge last that much less; a dead (shorted) cell leaves n - 1 cells to make the
    open-circuit voltage E of eq. 39 and, being a short, n - 1 cells' resistance (R_S, R_T scale
    with the cells in series; tau = R_T C_T does not, as C_T of the pack scales inversely)."""
    if plant.airframe.sections.get("battery") is None:
        return []
    bp = plant.propulsion.battery_params
    base = bp.copy()
    state = {"cap": 1.0, "res": 1.0, "dead": 0}

    def setter(key, convert=float):
        def apply(v):
            state[key] = convert(v)
            bp[B_CAPACITY_AS] = base[B_CAPACITY_AS] * state["cap"]
            bp[B_SERIES] = base[B_SERIES] - state["dead"]
            cells_left = (base[B_SERIES] - state["dead"]) / base[B_SERIES]
            for k in (B_RS, B_RT):
                bp[k] = base[k] * state["res"] * cells_left
            bp[B_TAU] = base[B_TAU] * state["res"]    # tau = R_T C_T: C_T unchanged by the scale
        return apply

    cells = int(base[B_SERIES])
    return [
        Param("SIM_BATT_CAP", 1.0, 0.05, 1.0, "battery capacity scale (a weak or cold pack)", setter("cap")),
        Param("SIM_BATT_RES", 1.0, 1.0, 20.0, "battery internal resistance scale (R_S and R_T; a worn pack)",
              setter("res")),
        Param("SIM_BATT_DEAD", 0.0, 0.0, 1.0 if cells > 1 else 0.0, f"one of the {cells} cells dead (shorted): 0/1",
              setter("dead", int), integer=True),
    ]


SENSOR_PREFIX = {"accel": "SIM_ACC", "gyro": "SIM_GYR", "mag": "SIM_MAG", "baro": "SIM_BARO", "gps": "SIM_GPS"}
SENSOR_BIAS = {"accel": (5.0, "m/s^2"), "gyro": (1.0, "rad/s"), "mag": (1.0, "gauss"), "baro": (2000.0, "Pa"),
               "gps": (100.0, "m on each of north, east, down")}


def sensor_fault_params(link) -> list[Param]:
    """Per sensor (sitl/sensors.py SensorFault): off, stuck, bias, extra noise; SIM_GPS_OFF is GPS loss.
    Only links that synthesise sensors have them (PX4's HIL_SENSOR; ArduPilot builds its own sensors
    from the JSON state and has its own SIM_* sensor faults)."""
    sensors = getattr(link, "sensors", None)
    if sensors is None or not hasattr(sensors, "faults"):
        return []
    params = []
    for name, prefix in SENSOR_PREFIX.items():
        fault = getattr(sensors.faults, name)
        limit, unit = SENSOR_BIAS[name]

        def setter(attr, fault=fault, convert=float):
            def apply(v):
                setattr(fault, attr, convert(v))
            return apply

        params += [
            Param(f"{prefix}_OFF", 0.0, 0.0, 1.0, f"{name}: 1 = no samples (GPS: loss of fix)",
                  setter("off", convert=lambda v: bool(round(v))), integer=True),
            Param(f"{prefix}_STUCK", 0.0, 0.0, 1.0, f"{name}: 1 = repeats its last sample",
                  setter("stuck", convert=lambda v: bool(round(v))), integer=True),
            Param(f"{prefix}_BIAS", 0.0, -limit, limit, f"{name}: bias added to every axis, {unit}", setter("bias")),
            Param(f"{prefix}_NOISE", 1.0, 0.0, 100.0, f"{name}: scale of its noise (1 = as configured)",
                  setter("noise_scale")),
        ]
    return params


def build_table(plant, wind: Wind, link=None) -> ParamTable:
    """Every parameter of one vehicle: wind, plant, battery, drive and sensor faults, then those of
    registered providers."""
    table = ParamTable(wind_params(wind) + plant_fault_params(plant) + battery_fault_params(plant)
                       + drive_fault_params(plant) + sensor_fault_params(link))
    context = SimContext(plant, wind, link)
    for provider in PROVIDERS:
        for p in provider(context):
            table.add(p)
    return table

