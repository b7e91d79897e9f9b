"""The autopilot's end of the simulator link: HIL messages <-> typed messages, NED/FRD <-> ENU/FLU.

The only place on the autopilot side where simulator frames are converted (DESIGN.md conventions).
"""

from __future__ import annotations

import math

from autopilot.geometry import LocalProjection, frd_to_flu, ned_to_enu, quat_ned_frd_to_enu_flu
from autopilot.mavlink.link import mavlink
from autopilot.msgs import ActuatorCommand, BaroSample, ExternalPosition, GnssFix, ImuSample, MagSample, VehicleState

HIL_SENSOR_MAG = mavlink.HIL_SENSOR_UPDATED_XMAG | mavlink.HIL_SENSOR_UPDATED_YMAG | mavlink.HIL_SENSOR_UPDATED_ZMAG


def _tuple(v) -> tuple:
    return tuple(float(a) for a in v)


def truth_from_hil_state(msg, projection: LocalProjection) -> VehicleState:
    """HIL_STATE_QUATERNION (NED/FRD, degE7, mm, cm/s) -> VehicleState (ENU/FLU, m, m/s)."""
    position = projection.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
    velocity = ned_to_enu((msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2))
    q = quat_ned_frd_to_enu_flu(msg.attitude_quaternion)
    if q[0] < 0:
        q = -q
    rates = frd_to_flu((msg.rollspeed, msg.pitchspeed, msg.yawspeed))
    return VehicleState(msg.time_usec * 1e-6, _tuple(position), _tuple(velocity), _tuple(q), _tuple(rates))


def truth_from_odometry(msg) -> VehicleState:
    """ODOMETRY in MAV_FRAME_LOCAL_NED from home (pose and velocity), body FRD rates -> VehicleState."""
    q = quat_ned_frd_to_enu_flu(msg.q)
    if q[0] < 0:
        q = -q
    return VehicleState(msg.time_usec * 1e-6, _tuple(ned_to_enu((msg.x, msg.y, msg.z))),
                        _tuple(ned_to_enu((msg.vx, msg.vy, msg.vz))), _tuple(q),
                        _tuple(frd_to_flu((msg.rollspeed, msg.pitchspeed, msg.yawspeed))))


def imu_from_hil_sensor(msg) -> ImuSample:
    return ImuSample(msg.time_usec * 1e-6, _tuple(frd_to_flu((msg.xacc, msg.yacc, msg.zacc))),
                     _tuple(frd_to_flu((msg.xgyro, msg.ygyro, msg.zgyro))))


def mag_from_hil_sensor(msg) -> MagSample | None:
    """The magnetometer part of HIL_SENSOR (gauss, FRD -> FLU), None if not updated this time."""
    if not msg.fields_updated & HIL_SENSOR_MAG:
        return None
    return MagSample(msg.time_usec * 1e-6, _tuple(frd_to_flu((msg.xmag, msg.ymag, msg.zmag))))


def baro_from_hil_sensor(msg) -> BaroSample | None:
    if not msg.fields_updated & mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE:
        return None
    return BaroSample(msg.time_usec * 1e-6, float(msg.abs_pressure), float(msg.pressure_alt))


def gnss_from_hil_gps(msg) -> GnssFix:
    """HIL_GPS -> GnssFix. eph/epv are read as cm of standard deviation, as PX4's simulator link does."""
    velocity = ned_to_enu((msg.vn * 1e-2, msg.ve * 1e-2, msg.vd * 1e-2))
    eph = msg.eph * 1e-2 if msg.eph != 0xFFFF else float("nan")
    epv = msg.epv * 1e-2 if msg.epv != 0xFFFF else float("nan")
    return GnssFix(msg.time_usec * 1e-6, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                   _tuple(velocity), msg.fix_type, eph, epv)


def external_position_from_vision(msg) -> ExternalPosition:
    """VISION_POSITION_ESTIMATE (NED, m, yaw from north) -> ExternalPosition (ENU, yaw from east)."""
    cov = list(msg.covariance) if msg.covariance is not None else []
    std = tuple(math.sqrt(cov[i]) if len(cov) > 11 and math.isfinite(cov[i]) and cov[i] >= 0 else math.nan
                for i in (0, 6, 11))
    return ExternalPosition(msg.usec * 1e-6, _tuple(ned_to_enu((msg.x, msg.y, msg.z))), std,
                            math.pi / 2 - float(msg.yaw))


def actuator_message(cmd: ActuatorCommand, time_usec: int):
    controls = [float(u) for u in cmd.motors] + [0.0] * 12
    mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if cmd.armed else 0
    return mavlink.MAVLink_hil_actuator_controls_message(time_usec, controls, mode, 0)


# Sensor messages the simulator sends beside HIL_SENSOR, each with its time of validity: the topic it
# is published on and its converter. A new sensor of this kind is one entry here.
SENSOR_MESSAGES = {
    "HIL_GPS": ("/sensors/gnss", gnss_from_hil_gps),
    "VISION_POSITION_ESTIMATE": ("/sensors/vision", external_position_from_vision),
}

