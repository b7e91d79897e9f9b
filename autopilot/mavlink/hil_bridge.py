"""The autopilot's end of the simulator link: HIL messages <-> typed messages, NED/FRD <-> ENU/FLU.

The only place on the autopilot side where simulator frames are converted (DESIGN.md conventions).
"""

from __future__ import annotations

import math
import struct

from autopilot.estimation.synthetic import Truth
from autopilot.geometry import (LocalProjection, enu_ned_floats, flu_frd_floats, quat_frames_floats,
                                quat_ned_frd_to_enu_flu, yaw_of)
from autopilot.mavlink.link import Encoder, mavlink
from autopilot.msgs import ActuatorCommand, BaroSample, ExternalPosition, GnssFix, ImuSample, MagSample, VehicleState

LOCKSTEP = 1  # HIL_ACTUATOR_CONTROLS.flags bit 0, as PX4's simulator_mavlink sets it
HIL_SENSOR_MAG = mavlink.HIL_SENSOR_UPDATED_XMAG | mavlink.HIL_SENSOR_UPDATED_YMAG | mavlink.HIL_SENSOR_UPDATED_ZMAG


def _tuple(v) -> tuple:
    return tuple(float(a) for a in v)


# The conversions of every step's messages work on plain floats (geometry's *_floats, no arrays: a
# few microseconds each); the swaps are exact, so the figures are those of the array versions.
def _quat_enu_flu(q_ned_frd) -> tuple[float, float, float, float]:
    """Attitude NED/FRD -> ENU/FLU with w >= 0."""
    w, x, y, z = q_ned_frd
    q = quat_frames_floats((float(w), float(x), float(y), float(z)))
    return (-q[0], -q[1], -q[2], -q[3]) if q[0] < 0 else q


def truth_from_hil_state(msg, projection: LocalProjection, rates_flu) -> VehicleState:
    """HIL_STATE_QUATERNION (NED/FRD, degE7, mm, cm/s) -> VehicleState (ENU/FLU, m, m/s). The body rates
    come from elsewhere (`rates_flu`): simulators disagree on the frame of this message's (RotorPy
    sends FLU), so the link takes them from the step's gyro."""
    position = projection.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
    velocity = enu_ned_floats(msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2)
    return VehicleState(msg.time_usec * 1e-6, _tuple(position), velocity,
                        _quat_enu_flu(msg.attitude_quaternion), _tuple(rates_flu))


def synthetic_truth(msg) -> Truth:
    """HIL_STATE_QUATERNION -> what sensor synthesis (estimation/synthetic.py) reads."""
    return Truth(msg.time_usec * 1e-6, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                 enu_ned_floats(msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2), _quat_enu_flu(msg.attitude_quaternion))


def precise_truth(t: float, local, attitude, origin_enu, datum: float = 0.0) -> VehicleState:
    """The float-precision truth of sitl/vehicle's simulator: LOCAL_POSITION_NED (from its origin,
    GPS_GLOBAL_ORIGIN, at `origin_enu` in our frame) and ATTITUDE_QUATERNION (quaternion, FRD rates),
    heights from `datum` (sim_link.py). PX4's simulator link ignores both messages, so any simulator
    may send them (or not)."""
    # enu_ned_floats and flu_frd_floats written out (the same operations): this runs every step
    e, n, u = float(local.y), float(local.x), -float(local.z)
    up = float(u + origin_enu[2])
    position = (float(e + origin_enu[0]), float(n + origin_enu[1]), up - datum if datum else up)
    q = _quat_enu_flu((attitude.q1, attitude.q2, attitude.q3, attitude.q4))
    return VehicleState(t, position, (float(local.vy), float(local.vx), -float(local.vz)), q,
                        (float(attitude.rollspeed), -float(attitude.pitchspeed), -float(attitude.yawspeed)))


def imu_from_hil_sensor(msg) -> ImuSample:
    # flu_frd_floats written out (every step)
    return ImuSample(msg.time_usec * 1e-6, (float(msg.xacc), -float(msg.yacc), -float(msg.zacc)),
                     (float(msg.xgyro), -float(msg.ygyro), -float(msg.zgyro)))


def mag_from_hil_sensor(msg) -> MagSample | None:
    """The magnetometer part of HIL_SENSOR (gauss, FRD -> FLU), None if not updated this time."""
    if not msg.fields_updated & HIL_SENSOR_MAG:
        return None
    return MagSample(msg.time_usec * 1e-6, flu_frd_floats(msg.xmag, msg.ymag, msg.zmag))


def baro_from_hil_sensor(msg) -> BaroSample | None:
    if not msg.fields_updated & mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE:
        return None
    return BaroSample(msg.time_usec * 1e-6, float(msg.abs_pressure), float(msg.pressure_alt))


def gnss_from_hil_gps(msg) -> GnssFix:
    """HIL_GPS -> GnssFix. eph/epv are read as cm of standard deviation, as PX4's simulator link does."""
    velocity = enu_ned_floats(msg.vn * 1e-2, msg.ve * 1e-2, msg.vd * 1e-2)
    eph = msg.eph * 1e-2 if msg.eph != 0xFFFF else float("nan")
    epv = msg.epv * 1e-2 if msg.epv != 0xFFFF else float("nan")
    return GnssFix(msg.time_usec * 1e-6, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                   velocity, msg.fix_type, eph, epv)


def external_position_from_vision(msg) -> ExternalPosition:
    """VISION_POSITION_ESTIMATE (NED, m, yaw from north) -> ExternalPosition (ENU, yaw from east)."""
    cov = list(msg.covariance) if msg.covariance is not None else []
    std = tuple(math.sqrt(cov[i]) if len(cov) > 11 and math.isfinite(cov[i]) and cov[i] >= 0 else math.nan
                for i in (0, 6, 11))
    return ExternalPosition(msg.usec * 1e-6, enu_ned_floats(msg.x, msg.y, msg.z), std,
                            math.pi / 2 - float(msg.yaw))


def external_position_from_odometry(msg) -> ExternalPosition:
    """ODOMETRY (local NED pose) is an external-vision measurement to PX4's simulator link, and so here."""
    cov = list(msg.pose_covariance) if msg.pose_covariance is not None else []
    std = tuple(math.sqrt(cov[i]) if len(cov) > 11 and math.isfinite(cov[i]) and cov[i] >= 0 else math.nan
                for i in (0, 6, 11))
    q = quat_ned_frd_to_enu_flu(msg.q)
    return ExternalPosition(msg.time_usec * 1e-6, enu_ned_floats(msg.x, msg.y, msg.z), std, yaw_of(q))


_ANSWER = Encoder(mavlink.MAVLink_hil_actuator_controls_message)
_TIME_USEC = struct.Struct("<Q")  # its time_usec, the first 8 bytes of its payload (the wire puts the widest first)


def actuator_fields(cmd: ActuatorCommand) -> bytes:
    """HIL_ACTUATOR_CONTROLS' payload for a command after its time_usec: packed once per command (each
    control tick), sent with every step. Its last byte, the mode, is never 0 (custom mode is always
    on), so MAVLink 2's cut of trailing zeros ends there, as it would with any time in front."""
    controls = [float(u) for u in cmd.motors] + [0.0] * 12
    mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if cmd.armed else 0)
    return _ANSWER.payload(0, controls, mode, LOCKSTEP)[_TIME_USEC.size:]


def actuator_message(fields: bytes, time_usec: int) -> list:
    """The answer to the step at `time_usec` (`fields` from actuator_fields), as a link's send_payloads
    takes it: its time packed before the command's payload, no message object (every step)."""
    return [(_ANSWER, _TIME_USEC.pack(time_usec) + fields)]


def heartbeat(armed: bool):
    """PX4's HEARTBEAT on the simulator link: Gazebo, jMAVSim and RotorPy wait for it before they send."""
    mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, mode, 0,
                                             mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY, 3)


# Sensor messages the simulator sends beside HIL_SENSOR, each with its time of validity: the topic it
# is published on and its converter. A new sensor of this kind is one entry here.
SENSOR_MESSAGES = {
    "HIL_GPS": ("/sensors/gnss", gnss_from_hil_gps),
    "VISION_POSITION_ESTIMATE": ("/sensors/vision", external_position_from_vision),
    "ODOMETRY": ("/sensors/vision", external_position_from_odometry),
}

