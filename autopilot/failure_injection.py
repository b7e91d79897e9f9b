"""MAV_CMD_INJECT_FAILURE as PX4's: sensor faults applied where the simulator's samples enter the
autopilot (sim_link.py, as PX4's simulator_mavlink does), motor faults at the mixer's output
(mixer_node.py, as PX4's control allocator does). Refused (DENIED) unless SYS_FAILURE_EN is 1.

param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance (0: all). Supported here:
- GPS, baro, mag: OFF (no samples), STUCK (the last sample repeated), GARBAGE (random values);
- gyro, accel: STUCK, GARBAGE. OFF is UNSUPPORTED: the IMU sample is the estimator's clock here, and
  with one IMU and none to switch to PX4 has nothing to fly on either;
- motor (instance 1..4, 0: all): OFF (the motor stops);
- OK clears the unit's failure. Anything else is UNSUPPORTED, as PX4 answers for what it lacks.
Each accepted injection is said on /events (a STATUSTEXT and the log).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.msgs import ActuatorCommand, Event, ImuSample
from autopilot.param_store import INT, ParamSpec

PARAMS = (
    ParamSpec("SYS_FAILURE_EN", 0, 0, 1, INT, "", "failure_injection",
              "1: MAV_CMD_INJECT_FAILURE is obeyed (for tests in simulation); 0: it is DENIED"),
)
GPS, BARO, MAG = mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_UNIT_SENSOR_BARO, mavlink.FAILURE_UNIT_SENSOR_MAG
GYRO, ACCEL, MOTOR = mavlink.FAILURE_UNIT_SENSOR_GYRO, mavlink.FAILURE_UNIT_SENSOR_ACCEL, mavlink.FAILURE_UNIT_SYSTEM_MOTOR
OK, OFF, STUCK, GARBAGE = (mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_STUCK,
                           mavlink.FAILURE_TYPE_GARBAGE)
TOPICS = {GPS: "/sensors/gnss", BARO: "/sensors/baro", MAG: "/sensors/mag"}
IMU_FIELDS = {GYRO: "gyro_rad_s", ACCEL: "accel_m_s2"}
SUPPORTED = {GPS: (OFF, STUCK, GARBAGE), BARO: (OFF, STUCK, GARBAGE), MAG: (OFF, STUCK, GARBAGE),
             GYRO: (STUCK, GARBAGE), ACCEL: (STUCK, GARBAGE), MOTOR: (OFF,)}
MOTORS = 4
# GARBAGE: uniform noise within each field's sensor range (+-), so that it reads as a broken sensor, not NaN
GARBAGE_RANGE = {"lat_deg": 90.0, "lon_deg": 180.0, "alt_m": 1000.0, "velocity": 50.0, "eph_m": 10.0, "epv_m": 10.0,
                 "pressure_hpa": 1100.0, "altitude_m": 1000.0, "field_gauss": 1.0, "accel_m_s2": 160.0,
                 "gyro_rad_s": 35.0}


def _name(enum: str, value: int) -> str:
    entry = mavlink.enums[enum].get(value)
    return entry.name.split("_", 3 if enum == "FAILURE_UNIT" else 2)[-1].lower() if entry else str(value)


class FailureInjector:
    def __init__(self, bus, params, seed: int = 0):
        self.bus, self.params = bus, params
        self.failures: dict[int, int] = {}  # unit -> FAILURE_TYPE (sensors)
        self.motors_off: set[int] = set()  # motor index 0..3
        self._stuck: dict[int, object] = {}  # unit -> the sample it is stuck at
        self._rng = np.random.default_rng(seed)

    def inject(self, unit: int, kind: int, instance: int) -> int:
        """MAV_CMD_INJECT_FAILURE; returns its MAV_RESULT."""
        if int(self.params["SYS_FAILURE_EN"]) != 1:
            self._say("warning", "Failure injection refused: SYS_FAILURE_EN is 0")
            return mavlink.MAV_RESULT_DENIED
        if unit not in SUPPORTED or (kind != OK and kind not in SUPPORTED[unit]):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if unit == MOTOR:
            if not 0 <= instance <= MOTORS:
                return mavlink.MAV_RESULT_DENIED
            motors = set(range(MOTORS)) if instance == 0 else {instance - 1}
            self.motors_off = self.motors_off - motors if kind == OK else self.motors_off | motors
        elif kind == OK:
            self.failures.pop(unit, None)
            self._stuck.pop(unit, None)
        else:
            self.failures[unit] = kind
            self._stuck.pop(unit, None)
        what = f"motor {instance}" if unit == MOTOR and instance else _name("FAILURE_UNIT", unit)
        self._say("warning" if kind != OK else "info", f"Failure injected: {what} {_name('FAILURE_TYPE', kind)}")
        return mavlink.MAV_RESULT_ACCEPTED

    # -- the sensor pipeline --
    def sensor(self, topic: str, msg):
        """The sample as the autopilot gets it under the injected failures; None: not at all."""
        if not self.failures:  # every sample of every step passes here, nearly always untouched
            return msg
        if topic == "/sensors/imu":
            for unit, field in IMU_FIELDS.items():
                if unit in self.failures:
                    msg = dataclasses.replace(msg, **{field: self._fault(unit, msg, field)})
            return msg
        unit = next((u for u, t in TOPICS.items() if t == topic), None)
        kind = self.failures.get(unit)
        if kind is None:
            return msg
        if kind == OFF:
            return None
        if kind == STUCK:
            return dataclasses.replace(self._stuck.setdefault(unit, msg), t=msg.t)
        return dataclasses.replace(msg, **{name: self._garbage(name, getattr(msg, name))
                                           for name in GARBAGE_RANGE if hasattr(msg, name)})

    def _fault(self, unit: int, imu: ImuSample, field: str):
        if self.failures[unit] == STUCK:
            return getattr(self._stuck.setdefault(unit, imu), field)
        return self._garbage(field, getattr(imu, field))

    def _garbage(self, name: str, value):
        span = GARBAGE_RANGE[name]
        if isinstance(value, tuple):
            return tuple(float(v) for v in self._rng.uniform(-span, span, len(value)))
        return float(self._rng.uniform(-span, span))

    # -- the mixer's output --
    def actuators(self, command: ActuatorCommand) -> ActuatorCommand:
        if not self.motors_off:
            return command
        motors = tuple(0.0 if i in self.motors_off else u for i, u in enumerate(command.motors))
        return dataclasses.replace(command, motors=motors)

    def _say(self, level: str, text: str) -> None:
        imu = self.bus.latest.get("/sensors/imu")
        self.bus.publish("/events", Event(imu.t if imu is not None else 0.0, level, text))
