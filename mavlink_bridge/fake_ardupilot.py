"""A fake ArduCopter SITL for tests: the JSON backend's side of the link, over real UDP on 127.0.0.1.

It behaves like ``libraries/SITL/SIM_JSON.cpp`` (autopilot-protocols.md section 2, ardupilot-sitl-notes.md
sections 3-4): it sends binary servo packets from an unbound socket, waits for the JSON reply and
resends the same frame_count after 1 s without one, parses the reply with the same string scanner
(``SimJsonParser``: newline framing, ``strstr`` key search, value read at ``strlen(key) + 2``) and
increments frame_count only after a valid reply. Its outputs follow ArduPilot's conventions only:
motor numbering (``MOTOR_LAYOUTS`` of the FRAME_CLASS/FRAME_TYPE), SERVOn_FUNCTION, MOT_PWM_MIN/MAX,
MOT_SPIN_*, MOT_THST_EXPO, SERVO7_MIN/TRIM/MAX and MOT_YAW_SV_ANGLE, all read from an ArduPilot
parameter file, so a wrong channel map or tail-tilt sign on our side makes it crash.

The controller is a small copy of ArduCopter's structure, not of its code: position P/D -> lean
angles and climb; angle P (ATC_ANG_*_P) -> body rates; rate PID (ArduCopter's default ATC_RAT_*
gains) -> normalised roll/pitch/yaw; AP_MotorsMatrix / AP_MotorsTri mixing; thrust linearisation.
"""
from __future__ import annotations

import math
import re
import select
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from sitl.ardupilot_params import MOTOR_FUNCTION_BASE, MOTOR_LAYOUTS, TRI_CLASS, TRI_YAW_CHANNEL

from .ardupilot_json import encode_servo_packet

GRAVITY = 9.80665
RESEND_S = 1.0                   # recv_fdm: "No JSON sensor message received, resending servos"

# SIM_JSON keytables: (section, key, type, required). Master 2025-07 (SIM_JSON.h) and the 4.6-era
# layout with velocity_wind, rc, battery and the rpm patch (mcroomp fork, "bits 0-31 match 4.6.3").
_COMMON_HEAD = [("", "timestamp", "double", True), ("imu", "gyro", "vec3", True),
                ("imu", "accel_body", "vec3", True), ("", "position", "vec3", True),
                ("", "attitude", "vec3", False), ("", "quaternion", "quat", False),
                ("", "velocity", "vec3", True)] + [("", f"rng_{i}", "float", False) for i in range(1, 7)]
KEYTABLE_MASTER = _COMMON_HEAD + [("windvane", "direction", "float", False), ("windvane", "speed", "float", False),
                                  ("", "airspeed", "float", False), ("", "no_time_sync", "bool", False)]
KEYTABLE_46 = (_COMMON_HEAD + [("", "velocity_wind", "vec3", False), ("windvane", "direction", "float", False),
                               ("windvane", "speed", "float", False), ("", "airspeed", "float", False),
                               ("", "no_time_sync", "bool", False)]
               + [("rc", f"rc_{i}", "float", False) for i in range(1, 13)]
               + [("battery", "voltage", "float", False), ("battery", "current", "float", False)]
               + [("rpm", f"rpm_{i}", "float", False) for i in range(1, 5)])

_C_FLOAT = r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf(?:inity)?)"
_SCAN = {"vec3": re.compile(rf"\[\s*({_C_FLOAT}),\s*({_C_FLOAT}),\s*({_C_FLOAT})", re.I),
         "quat": re.compile(rf"\[\s*({_C_FLOAT}),\s*({_C_FLOAT}),\s*({_C_FLOAT}),\s*({_C_FLOAT})", re.I)}
_ATOF = re.compile(rf"\s*({_C_FLOAT})", re.I)


class SimJsonParser:
    """ArduPilot's receive side: ``recv_fdm`` framing and ``parse_sensors``, as a string scanner."""

    def __init__(self, keytable=KEYTABLE_46):
        self.keytable = keytable
        self.buffer = b""
        self.rejected: list[str] = []

    def feed(self, datagram: bytes) -> dict | None:
        """Append a datagram; return the fields of the line between the last two newlines, or None."""
        self.buffer += datagram.replace(b"\n", b"\0")
        p2 = self.buffer.rfind(b"\0")
        if p2 <= 0:
            return None
        p1 = self.buffer.rfind(b"\0", 0, p2)
        if p1 < 0:
            return None
        line = self.buffer[p1 + 1:p2].decode("ascii", "replace")
        self.buffer = self.buffer[p2:]
        fields = self.parse(line)
        if fields is None:
            self.rejected.append("Did not contain all mandatory fields")
        elif "attitude" not in fields and "quaternion" not in fields:
            self.rejected.append("Did not receive attitude or quaternion")
            fields = None
        return fields

    def parse(self, line: str) -> dict | None:
        out: dict = {}
        for section, key, kind, required in self.keytable:
            p = line.find(section)
            if p < 0:
                if required:
                    return None
                continue
            p = line.find(key, p + len(section) + 1)
            if p < 0:
                if required:
                    return None
                continue
            p += len(key) + 2
            name = f"{section}.{key}" if section else key
            if kind in _SCAN:
                m = _SCAN[kind].match(line, p)
                if m is None:
                    self.rejected.append(f"Failed to parse vector for {name}")
                    return out if out else None
                out[name] = [float(v) for v in m.groups()]
            else:
                m = _ATOF.match(line, p)
                value = float(m.group(1)) if m else 0.0
                out[name] = bool(int(value)) if kind == "bool" else value
        return out


@dataclass
class Gains:
    """ArduCopter defaults (AC_AttitudeControl_Multi, AC_PosControl) unless the parameter file says."""

    ang_rp: float = 4.5          # ATC_ANG_RLL_P / ATC_ANG_PIT_P
    ang_yaw: float = 4.5         # ATC_ANG_YAW_P
    rat_rp_p: float = 0.135      # ATC_RAT_RLL_P / PIT
    rat_rp_i: float = 0.135
    rat_rp_d: float = 0.0036
    rat_yaw_p: float = 0.18      # ATC_RAT_YAW_P
    rat_yaw_i: float = 0.018
    pos_xy: float = 1.0          # PSC_POSXY_P
    vel_xy: float = 2.0          # PSC_VELXY_P
    pos_z: float = 1.0           # PSC_POSZ_P
    vel_z: float = 5.0           # PSC_VELZ_P
    acc_z_i: float = 1.0         # PSC_ACCZ_I-like trim of the hover thrust
    max_lean_rad: float = math.radians(30.0)


@dataclass
class FlightRecord:
    time_s: list[float] = field(default_factory=list)
    position: list[list[float]] = field(default_factory=list)
    pwm: list[tuple[int, ...]] = field(default_factory=list)
    replies: int = 0
    resends: int = 0


class FakeArduPilot:
    """Sends servo packets to ``target`` and flies a take-off, hold and landing from the replies."""

    LOOP_RATE_HZ = 400           # SCHED_LOOP_RATE: at SIM_RATE_HZ 1200 the outputs change every 3rd frame

    def __init__(self, params: dict[str, float], target: tuple[str, int], *, frame_rate_hz: int = 1200,
                 channels: int = 16, keytable=KEYTABLE_46, gains: Gains | None = None):
        self.p = params
        self.target = target
        self.frame_rate_hz = frame_rate_hz
        self.channels = channels
        self.parser = SimJsonParser(keytable)
        self.gains = gains or Gains(rat_yaw_p=params.get("ATC_RAT_YAW_P", 0.18),
                                    rat_yaw_i=params.get("ATC_RAT_YAW_I", 0.018))
        self.frame_count = 0
        self.loop_divider = max(1, round(frame_rate_hz / self.LOOP_RATE_HZ))
        self.sock = self._new_socket()
        fc, ft = int(params["FRAME_CLASS"]), int(params["FRAME_TYPE"])
        self.tri = fc == TRI_CLASS
        self.layout = MOTOR_LAYOUTS[(fc, 0) if self.tri else (fc, ft)]
        functions = {int(v): int(k[5:-9]) for k, v in params.items() if k.endswith("_FUNCTION") and k.startswith("SERVO")}
        self.motor_channel = {n: functions[MOTOR_FUNCTION_BASE + n] for n in self.layout}
        self.yaw_channel = functions.get(MOTOR_FUNCTION_BASE + TRI_YAW_CHANNEL) if self.tri else None
        self._mixer_factors()
        self.reset_controller()

    @staticmethod
    def _new_socket() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # unbound: the OS picks the source port
        s.setblocking(False)
        return s

    def close(self) -> None:
        self.sock.close()

    def restart(self) -> None:
        """What a restarted arducopter looks like: a new source port and frame_count from 0."""
        self.sock.close()
        self.sock = self._new_socket()
        self.parser = SimJsonParser(self.parser.keytable)
        self.frame_count = 0
        self.reset_controller()

    # -- link ----------------------------------------------------------------------------------
    def exchange(self, pwm: list[int], timeout_s: float = 30.0) -> dict:
        """Send the servo packet of this frame; wait for a valid reply (resending every RESEND_S);
        frame_count advances only then (JSON::recv_fdm)."""
        pkt = encode_servo_packet(self.frame_rate_hz, self.frame_count, pwm)
        self.sock.sendto(pkt, self.target)
        deadline = time.monotonic() + timeout_s
        resend_at = time.monotonic() + RESEND_S
        while True:
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"no valid JSON reply to frame {self.frame_count} in {timeout_s} s")
            if now > resend_at:
                self.sock.sendto(pkt, self.target)
                self.record.resends += 1
                resend_at = now + RESEND_S
            try:
                data = self.sock.recv(65000)
            except BlockingIOError:
                select.select([self.sock], [], [], 0.1)
                continue
            except ConnectionRefusedError:      # nobody on the port yet: ArduPilot just keeps resending
                time.sleep(0.1)
                continue
            fields = self.parser.feed(data)
            if fields is not None:
                self.frame_count += 1
                self.record.replies += 1
                return fields

    # -- controller ----------------------------------------------------------------------------
    def _mixer_factors(self) -> None:
        """AP_MotorsMatrix::add_motor: roll = cos(angle + 90), pitch = cos(angle), yaw = +-1 (ccw = +1),
        then normalise_rpy_factors scales the largest of each to 0.5."""
        n = sorted(self.layout)
        ang = np.radians([self.layout[k][0] for k in n])
        self.motor_numbers = n
        if self.tri:    # AP_MotorsTri: right -0.5 roll + 0.5 pitch, left +0.5 roll + 0.5 pitch, rear -0.5 pitch
            self.f_roll = np.array([-0.5, 0.5, 0.0])
            self.f_pitch = np.array([0.5, 0.5, -0.5])
            self.f_yaw = np.zeros(3)
            return
        roll, pitch = np.cos(ang + np.pi / 2), np.cos(ang)
        yaw = np.array([1.0 if self.layout[k][1] == "ccw" else -1.0 for k in n])
        self.f_roll = 0.5 * roll / np.max(np.abs(roll))
        self.f_pitch = 0.5 * pitch / np.max(np.abs(pitch))
        self.f_yaw = 0.5 * yaw

    def reset_controller(self) -> None:
        self.i_rate = np.zeros(3)
        self.i_accz = 0.0
        self.d_filt = np.zeros(2)
        self.last_rate = np.zeros(3)
        self.yaw_target: float | None = None
        self.hold_xy = np.zeros(2)
        self.record = FlightRecord()

    def _thrust_to_pwm(self, thrust: float) -> int:
        """AP_Motors_Thrust_Linearization::thrust_to_actuator, then output_to_pwm."""
        e = self.p.get("MOT_THST_EXPO", 0.65)
        t = min(max(thrust, 0.0), 1.0)
        a = t if e == 0 else ((e - 1.0) + math.sqrt((1.0 - e) ** 2 + 4.0 * e * t)) / (2.0 * e)
        lo, hi = self.p["MOT_SPIN_MIN"], self.p["MOT_SPIN_MAX"]
        act = lo + (hi - lo) * a
        return int(round(self.p["MOT_PWM_MIN"] + act * (self.p["MOT_PWM_MAX"] - self.p["MOT_PWM_MIN"])))

    def _pivot_to_pwm(self, pivot_rad: float) -> int:
        """SRV_Channel angle output: +-MOT_YAW_SV_ANGLE -> MAX/MIN around TRIM (REVERSED flips)."""
        ch = self.yaw_channel
        lo, trim, hi = (self.p[f"SERVO{ch}_{k}"] for k in ("MIN", "TRIM", "MAX"))
        frac = pivot_rad / math.radians(self.p["MOT_YAW_SV_ANGLE"])
        if self.p.get(f"SERVO{ch}_REVERSED", 0):
            frac = -frac
        return int(round(trim + frac * ((hi - trim) if frac >= 0 else (trim - lo))))

    def outputs(self, fields: dict | None, t: float, z_target: float | None, dt: float) -> list[int]:
        """PWM for all channels: z_target None = disarmed."""
        pwm = [0] * self.channels
        if t < 1.0 or fields is None:           # outputs not ready yet: every channel 1000
            return [1000] * self.channels
        if self.yaw_channel is not None:
            pwm[self.yaw_channel - 1] = int(self.p[f"SERVO{self.yaw_channel}_TRIM"])
        if z_target is None:
            for n in self.motor_numbers:
                pwm[self.motor_channel[n] - 1] = int(self.p["MOT_PWM_MIN"])
            self.i_rate[:] = 0.0
            self.i_accz = 0.0
            return pwm
        w, x, y, z = fields["quaternion"]
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        if self.yaw_target is None:
            self.yaw_target = yaw
        pos, vel, gyro = np.array(fields["position"]), np.array(fields["velocity"]), np.array(fields["imu.gyro"])
        g = self.gains
        # horizontal hold: position P -> velocity P -> acceleration -> lean angles in the heading frame
        v_t = g.pos_xy * (self.hold_xy - pos[:2])
        acc = g.vel_xy * (v_t - vel[:2])
        c, s = math.cos(yaw), math.sin(yaw)
        a_fwd, a_right = c * acc[0] + s * acc[1], -s * acc[0] + c * acc[1]
        pitch_t = max(-g.max_lean_rad, min(g.max_lean_rad, -math.atan2(a_fwd, GRAVITY)))
        roll_t = max(-g.max_lean_rad, min(g.max_lean_rad, math.atan2(a_right * math.cos(pitch_t), GRAVITY)))
        # vertical: position P -> climb rate P -> acceleration -> thrust around the hover thrust
        vz_t = max(-2.5, min(1.5, g.pos_z * (z_target - pos[2])))
        err_v = vz_t - vel[2]                                    # NED: negative = climb faster
        acc_z = g.vel_z * err_v
        self.i_accz = max(-0.3, min(0.3, self.i_accz - g.acc_z_i * 0.3 * err_v * dt))
        tilt = max(0.5, math.cos(roll) * math.cos(pitch))
        throttle = max(0.0, min(0.95, (self.p["MOT_THST_HOVER"] * (1.0 - acc_z / GRAVITY) + self.i_accz) / tilt))
        # attitude: angle P -> rate targets; rate PID -> normalised roll, pitch, yaw
        yaw_err = (self.yaw_target - yaw + math.pi) % (2 * math.pi) - math.pi
        rate_t = np.array([g.ang_rp * (roll_t - roll), g.ang_rp * (pitch_t - pitch), g.ang_yaw * yaw_err])
        err = rate_t - gyro
        self.i_rate[:2] = np.clip(self.i_rate[:2] + g.rat_rp_i * err[:2] * dt, -0.5, 0.5)
        self.i_rate[2] = np.clip(self.i_rate[2] + g.rat_yaw_i * err[2] * dt, -0.5, 0.5)
        alpha = dt / (dt + 1.0 / (2 * math.pi * 20.0))           # D term on a 20 Hz filtered rate derivative
        self.d_filt += alpha * ((gyro[:2] - self.last_rate[:2]) / dt - self.d_filt)
        self.last_rate = gyro
        out_roll = g.rat_rp_p * err[0] + self.i_rate[0] - g.rat_rp_d * self.d_filt[0]
        out_pitch = g.rat_rp_p * err[1] + self.i_rate[1] - g.rat_rp_d * self.d_filt[1]
        out_yaw = g.rat_yaw_p * err[2] + self.i_rate[2]
        out_roll, out_pitch, out_yaw = (max(-1.0, min(1.0, v)) for v in (out_roll, out_pitch, out_yaw))
        thrust = throttle + out_roll * self.f_roll + out_pitch * self.f_pitch + out_yaw * self.f_yaw
        if self.tri:
            sv = math.radians(self.p["MOT_YAW_SV_ANGLE"])
            pivot = max(-sv, min(sv, math.asin(max(-1.0, min(1.0, out_yaw * math.sin(sv))))))
            thrust[2] /= math.cos(pivot)
            pwm[self.yaw_channel - 1] = self._pivot_to_pwm(pivot)
        for k, n in enumerate(self.motor_numbers):
            pwm[self.motor_channel[n] - 1] = self._thrust_to_pwm(float(thrust[k]))
        return pwm

    def fly(self, altitude_m: float = 5.0, hold_s: float = 5.0, climb_m_s: float = 1.0,
            descent_m_s: float = 0.7, arm_at_s: float = 2.0, timeout_s: float = 60.0,
            hold_move_ne_m=(0.0, 0.0), hold_turn_deg: float = 0.0) -> FlightRecord:
        """Disarmed until arm_at_s, then climb to altitude_m, hold (moving the held point by
        hold_move_ne_m and turning the heading by hold_turn_deg as it starts), descend, and disarm 1 s
        after touchdown (ArduCopter's land detector: still and near the take-off height for 1 s)."""
        dt_loop = self.loop_divider / self.frame_rate_hz
        fields, pwm = None, [1000] * self.channels
        phase, phase_t, z0, still_s = "disarmed", 0.0, 0.0, 0.0
        k = 0
        while True:
            t = fields["timestamp"] if fields else 0.0
            if t > timeout_s:
                raise TimeoutError(f"flight not finished after {timeout_s} s of sim time (phase {phase})")
            if k % self.loop_divider == 0 and fields is not None:
                z = fields["position"][2]
                if phase == "disarmed" and t >= arm_at_s:
                    phase, phase_t, z0 = "climb", t, z
                    self.hold_xy = np.array(fields["position"][:2])
                elif phase == "climb" and t - phase_t >= altitude_m / climb_m_s + 1.0:
                    phase, phase_t = "hold", t
                    self.hold_xy = self.hold_xy + np.asarray(hold_move_ne_m, float)
                    self.yaw_target += math.radians(hold_turn_deg)
                elif phase == "hold" and t - phase_t >= hold_s:
                    phase, phase_t = "land", t
                elif phase == "land":
                    still = abs(fields["velocity"][2]) < 0.1 and z > z0 - 0.1
                    still_s = still_s + dt_loop if still else 0.0
                    if still_s > 1.0:
                        phase, phase_t = "done", t
                elif phase == "done" and t - phase_t > 1.0:
                    break
                z_target = {"disarmed": None, "done": None,
                            "climb": z0 - min(altitude_m, climb_m_s * (t - phase_t)),
                            "hold": z0 - altitude_m,
                            "land": z0 - max(-0.5, altitude_m - descent_m_s * (t - phase_t))}[phase]
                pwm = self.outputs(fields, t, z_target, dt_loop)
            fields = self.exchange(pwm)
            k += 1
            self.record.time_s.append(fields["timestamp"])
            self.record.position.append(fields["position"])
            self.record.pwm.append(tuple(pwm))
        return self.record

    def serve(self, gcs, timeout_s: float = 600.0, stop=None) -> FlightRecord:
        """Fly what a ground station commands through ``gcs`` (a FakeCopterGcs: arm, GUIDED take-off
        and go-to, AUTO missions, LAND) until ``stop`` is set, it has landed after a flight, or
        timeout_s of sim time."""
        dt_loop = self.loop_divider / self.frame_rate_hz
        fields, pwm, k, flown = None, [1000] * self.channels, 0, False
        while not (stop is not None and stop.is_set()):
            t = fields["timestamp"] if fields else 0.0
            if t > timeout_s:
                raise TimeoutError(f"still serving after {timeout_s} s of sim time")
            if k % self.loop_divider == 0 and fields is not None:
                target = gcs.update(fields, t, dt_loop)
                flown = flown or target is not None
                if target is None:
                    pwm = self.outputs(fields, t, None, dt_loop)
                    if flown and stop is None:
                        break
                else:
                    self.hold_xy, z_target = target
                    pwm = self.outputs(fields, t, z_target, dt_loop)
            fields = self.exchange(pwm)
            k += 1
            self.record.time_s.append(fields["timestamp"])
            self.record.position.append(fields["position"])
            self.record.pwm.append(tuple(pwm))
        return self.record


def main(argv=None) -> int:
    """``python -m mavlink_bridge.fake_ardupilot``: the stand-in ArduCopter as a process of its own, as
    ``arducopter -I N --model JSON`` is: servo packets to UDP 127.0.0.1:9002+10N; either a scripted
    take-off, hold and landing on sim time (``--fly``, reproducible), or, with ``--gcs-port``, what a
    ground station commands (mavlink_bridge/fake_copter_gcs.py) until SIGTERM/SIGINT."""
    import argparse
    import signal
    import sys
    import threading
    from pathlib import Path

    from sitl.airframe import load_airframe, resolve_airframe_path
    from sitl.ardupilot_params import read_parm
    from sitl.px4_airframe import MAV_TYPES

    p = argparse.ArgumentParser(prog="python -m mavlink_bridge.fake_ardupilot", description=main.__doc__.split("\n")[0])
    p.add_argument("--airframe", default="quad_x", help="shipped airframe: its ardupilot_params/<name>.parm is read")
    p.add_argument("--instance", type=int, default=0, help="ArduPilot instance N (-I N): JSON port 9002+10N")
    p.add_argument("--frame-rate", type=int, default=400, help="servo packets per second of sim time")
    p.add_argument("--gcs-port", type=int, default=None, help="ground-station UDP port (SERIAL0 udpclient)")
    p.add_argument("--fly", default="5,5", metavar="ALT,HOLD",
                   help="without --gcs-port: climb to ALT m, hold HOLD s, land (default 5,5)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds of sim time")
    a = p.parse_args(argv)
    airframe = load_airframe(resolve_airframe_path(a.airframe))
    parm = Path(__file__).resolve().parent.parent / "ardupilot_params" / f"{airframe.name}.parm"
    copter = FakeArduPilot(read_parm(parm.read_text()), ("127.0.0.1", 9002 + 10 * a.instance),
                           frame_rate_hz=a.frame_rate)
    try:
        if a.gcs_port is None:
            altitude_m, hold_s = (float(v) for v in a.fly.split(","))
            print(f"fake ArduCopter {airframe.name}: JSON to udp:127.0.0.1:{copter.target[1]}, flying "
                  f"{altitude_m:g} m for {hold_s:g} s", flush=True)
            record = copter.fly(altitude_m, hold_s, timeout_s=a.timeout)
            print(f"landed: {record.replies} frames, sim_time_s={record.time_s[-1]:.2f}", flush=True)
            return 0
        from mavlink_bridge.fake_copter_gcs import FakeCopterGcs
        gcs = FakeCopterGcs(a.gcs_port, MAV_TYPES.get(len(airframe.rotors), (2, ""))[0])
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        print(f"fake ArduCopter {airframe.name}: JSON to udp:127.0.0.1:{copter.target[1]}, ground station "
              f"-> udp:127.0.0.1:{a.gcs_port}", flush=True)
        try:
            copter.serve(gcs, timeout_s=a.timeout, stop=stop)
        finally:
            gcs.close()
        return 0
    except (TimeoutError, OSError) as e:
        print(f"fake ArduCopter: {e}", file=sys.stderr, flush=True)
        return 1
    finally:
        copter.close()


if __name__ == "__main__":
    raise SystemExit(main())
