"""Periodic telemetry to ground stations: what each message says, and how often it goes out.

Each target has a stream profile, as each PX4 MAVLink instance has a mode: "normal" for QGC's port
(14550+i, and any peer that speaks to us) and "onboard" for the API port (14540+i, MAVSDK and
companion computers), with PX4's rates of those modes (Hz; 0: not streamed, but requestable):

    normal:  HEARTBEAT 1, SYS_STATUS 1, EXTENDED_SYS_STATE 1, MISSION_CURRENT 1 (and at once on a
             change), HOME_POSITION 0.5, GPS_RAW_INT 1, BATTERY_STATUS 1, VFR_HUD 4, ALTITUDE 1,
             ESTIMATOR_STATUS 0.5, GLOBAL_POSITION_INT 10, LOCAL_POSITION_NED 10, ATTITUDE 10,
             ATTITUDE_QUATERNION 10, POSITION_TARGET_LOCAL_NED 1.5, POSITION_TARGET_GLOBAL_INT 1
    onboard: as normal, but GLOBAL_POSITION_INT 50, ATTITUDE 50, ATTITUDE_QUATERNION 50,
             LOCAL_POSITION_NED 30, ODOMETRY 30, ALTITUDE 10, VFR_HUD 10, POSITION_TARGET_* 10,
             SYS_STATUS 5, EXTENDED_SYS_STATE 5, GPS_RAW_INT 5, SYSTEM_TIME 1, ESTIMATOR_STATUS 1

SET_MESSAGE_INTERVAL changes one message for the link it came from (interval in µs; -1 stops it, 0
restores the default), to at most MAX_RATE_HZ, the rate the autopilot's loop serves the link at;
any message `Telemetry.build` can make may be streamed. Rates run on wall-clock time, since a GCS
is a wall-clock program even when the simulation runs faster; the content is the simulation's.

Frames: the state is ENU/FLU inside; NED/FRD on the wire, converted here and only here.
"""

from __future__ import annotations

import math
import time

import numpy as np

from autopilot.geometry import enu_to_ned, euler_of, quat_enu_flu_to_ned_frd, yaw_of
from autopilot.mavlink.link import mavlink

NORMAL_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "MISSION_CURRENT": 1.0,
    "HOME_POSITION": 0.5, "GPS_RAW_INT": 1.0, "BATTERY_STATUS": 1.0, "VFR_HUD": 4.0, "ALTITUDE": 1.0,
    "ESTIMATOR_STATUS": 0.5, "GLOBAL_POSITION_INT": 10.0, "LOCAL_POSITION_NED": 10.0, "ATTITUDE": 10.0,
    "ATTITUDE_QUATERNION": 10.0, "POSITION_TARGET_LOCAL_NED": 1.5, "POSITION_TARGET_GLOBAL_INT": 1.0,
    "ODOMETRY": 0.0, "SYSTEM_TIME": 0.0,
}
ONBOARD_RATES_HZ = dict(
    NORMAL_RATES_HZ, GLOBAL_POSITION_INT=50.0, ATTITUDE=50.0, ATTITUDE_QUATERNION=50.0, LOCAL_POSITION_NED=30.0,
    ODOMETRY=30.0, ALTITUDE=10.0, VFR_HUD=10.0, POSITION_TARGET_LOCAL_NED=10.0, POSITION_TARGET_GLOBAL_INT=10.0,
    SYS_STATUS=5.0, EXTENDED_SYS_STATE=5.0, GPS_RAW_INT=5.0, SYSTEM_TIME=1.0, ESTIMATOR_STATUS=1.0)
PROFILES = {"normal": NORMAL_RATES_HZ, "onboard": ONBOARD_RATES_HZ}
DEFAULT_RATES_HZ = NORMAL_RATES_HZ
MAX_RATE_HZ = 50.0
MESSAGE_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in NORMAL_RATES_HZ}
NAMES_BY_ID = {i: name for name, i in MESSAGE_IDS.items()}

# A nominal 4S 5 Ah pack, so that BATTERY_STATUS tells the flight's energy (paper eq. 8 made physical)
# in the units ground stations show. The simulator has no battery: the voltage is a linear sag.
BATTERY_NOMINAL_V = 14.8
BATTERY_CAPACITY_J = 5.0 * BATTERY_NOMINAL_V * 3600.0
BATTERY_FULL_V, BATTERY_EMPTY_V, BATTERY_CELLS = 16.8, 14.0, 4


def battery_capacity_j(params) -> float:
    """The pack's energy by its BAT1_CAPACITY (mAh; failsafe.py declares it)."""
    return params["BAT1_CAPACITY"] * 1e-3 * BATTERY_NOMINAL_V * 3600.0


def battery_state(energy_j, power_w, capacity_j: float = BATTERY_CAPACITY_J):
    """(voltage V, remaining fraction, current A) of the nominal pack after `energy_j` at `power_w`
    (numbers or numpy arrays alike: the ULog export computes a whole flight at once)."""
    if isinstance(energy_j, float) and isinstance(power_w, float):
        # One figure (the failsafe asks every control tick): np.maximum's choices in floats, signed
        # zeros and NaN as there; the same doubles for a tenth of the time.
        left = 1.0 - energy_j / capacity_j
        remaining = 0.0 if 0.0 > left else left  # np.maximum(a, b) is b unless a > b or a is NaN
        volts = BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * remaining
        return volts, remaining, (power_w if power_w > 0.0 or power_w != power_w else 0.0) / volts
    remaining = np.maximum(0.0, 1.0 - np.asarray(energy_j) / capacity_j)
    volts = BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * remaining
    return volts, remaining, np.maximum(power_w, 0.0) / volts


# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, pre-arm check (MAVSDK's "armable").
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
# By flight state; "land" (a landing, or RTL's return leg) reads LANDING only while descending, as PX4's.
MAV_LANDED_STATE = {"idle": mavlink.MAV_LANDED_STATE_ON_GROUND, "landed": mavlink.MAV_LANDED_STATE_ON_GROUND,
                    "takeoff": mavlink.MAV_LANDED_STATE_TAKEOFF, "mission": mavlink.MAV_LANDED_STATE_IN_AIR,
                    "hold": mavlink.MAV_LANDED_STATE_IN_AIR, "land": mavlink.MAV_LANDED_STATE_LANDING,
                    "offboard": mavlink.MAV_LANDED_STATE_IN_AIR, "orbit": mavlink.MAV_LANDED_STATE_IN_AIR}
DESCENDING_M_S = 0.05
# HEARTBEAT.base_mode: PX4 reports custom, auto, guided and stabilize in every AUTO mode.
BASE_MODE = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
             | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)


def _period(hz: float) -> float:
    return 1.0 / hz if hz > 0 else math.inf


class Rates:
    """Per-message send period of one stream profile, on a clock the caller gives."""

    def __init__(self, rates_hz: dict[str, float] = NORMAL_RATES_HZ):
        self.defaults = rates_hz
        self.period = {name: _period(hz) for name, hz in rates_hz.items()}
        self._due = {name: 0.0 for name in rates_hz}
        self._next = 0.0  # the earliest due time: due() is asked every loop turn, mostly for nothing

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL; False for a message this autopilot does not stream."""
        name = NAMES_BY_ID.get(msg_id)
        if name is None:
            return False
        if interval_us < 0:
            self.period[name] = math.inf
        elif interval_us == 0:
            self.period[name] = _period(self.defaults[name])
        else:
            self.period[name] = max(interval_us * 1e-6, 1.0 / MAX_RATE_HZ)
        self._due[name] = self._next = 0.0
        return True

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us: -1 stopped, 0 not streamed here."""
        name = NAMES_BY_ID.get(msg_id)
        if name is None:
            return 0
        period = self.period[name]
        return -1 if math.isinf(period) else int(round(period * 1e6))

    def send_now(self, name: str) -> None:
        if not math.isinf(self.period[name]):
            self._due[name] = self._next = 0.0

    def due(self, now: float) -> list[str]:
        if now < self._next:
            return []
        out = []
        due = self._due
        for name, period in self.period.items():
            if now >= due[name] and not math.isinf(period):
                due[name] = now + period
                out.append(name)
        self._next = min((due[name] for name, period in self.period.items() if not math.isinf(period)),
                         default=math.inf)
        return out


class Telemetry:
    """Builds each telemetry message from the commander and the latest state (None before the first)."""

    def __init__(self, commander, projection):
        self.commander = commander
        self.projection = projection
        self.sim_time_s = 0.0
        self.state = None
        self.reference = None  # the setpoint being flown (/reference), for POSITION_TARGET_*
        self.estimator_status = None
        self.energy_j = 0.0
        self._power_w = 0.0
        self._last_energy = (0.0, 0.0)  # (sim time, energy) of the last update, for the current draw

    def update(self, sim_time_s: float, state, energy_j: float, reference=None, estimator_status=None) -> None:
        self.reference, self.estimator_status = reference, estimator_status
        t0, e0 = self._last_energy
        if sim_time_s > t0 + 0.1:  # a power figure over at least 0.1 s of flight, not per tick noise
            self._power_w = (energy_j - e0) / (sim_time_s - t0)
            self._last_energy = (sim_time_s, energy_j)
        elif sim_time_s < t0:
            self._last_energy = (sim_time_s, energy_j)
        self.sim_time_s, self.state, self.energy_j = sim_time_s, state, energy_j

    def build(self, name: str):
        """The message `name` now; None when there is nothing to say yet (no state estimate)."""
        return self.BUILDERS[name](self)

    @property
    def _boot_ms(self) -> int:
        return int(self.sim_time_s * 1000) & 0xFFFFFFFF

    # -- status --
    def _heartbeat(self):
        c = self.commander
        base = BASE_MODE | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                 c.custom_mode, status, 3)

    def _battery(self) -> tuple[float, int, float]:
        """(voltage V, remaining %, current A)."""
        volts, remaining, amps = battery_state(self.energy_j, self._power_w,
                                               battery_capacity_j(self.commander.params))
        return float(volts), int(round(100 * float(remaining))), float(amps)

    def _sys_status(self):
        c = self.commander
        ready = c.vehicle is not None and c.arm_check() is None  # the commander's own pre-arm checks
        healthy = SENSORS | (PREARM if ready else 0)
        volts, remaining, amps = self._battery()
        return mavlink.MAVLink_sys_status_message(SENSORS | PREARM, SENSORS | PREARM, healthy, 0,
                                                  int(volts * 1000), int(amps * 100), remaining, 0, 0, 0, 0, 0, 0)

    def _battery_status(self):
        volts, remaining, amps = self._battery()
        cells = [int(volts / BATTERY_CELLS * 1000)] * BATTERY_CELLS + [65535] * (10 - BATTERY_CELLS)
        consumed_mah = int(self.energy_j / volts / 3.6)
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, int(amps * 100),
            consumed_mah, int(self.energy_j / 100), remaining, 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0], 0, 0)

    def _extended_sys_state(self):
        state = self.commander.state
        landed = MAV_LANDED_STATE.get(state, mavlink.MAV_LANDED_STATE_UNDEFINED)
        r = self.reference
        if state == "land" and r is not None and r.velocity[2] > -DESCENDING_M_S:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR  # returning, or flying to the landing point
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def _mission_current(self):
        c = self.commander
        total = len(c.mission)
        if not total:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif c.state == "mission":
            state = mavlink.MISSION_STATE_ACTIVE
        elif c.mission_complete:
            state = mavlink.MISSION_STATE_COMPLETE
        elif c.current_seq > 0 or c.reached:
            state = mavlink.MISSION_STATE_PAUSED
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        mode = 1 if c.state == "mission" else 2
        return mavlink.MAVLink_mission_current_message(c.mission_seq(), total, state, mode if total else 0)

    def _home_position(self):
        p = self.projection
        return mavlink.MAVLink_home_position_message(
            int(round(p.lat_deg * 1e7)), int(round(p.lon_deg * 1e7)), int(round(p.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.sim_time_s * 1e6))

    # -- state --
    def _gps_raw_int(self):
        s = self.state
        if s is None:
            return None
        lat, lon, alt = self.projection.to_global(s.position)
        vn = enu_to_ned(s.velocity)
        ground = math.hypot(vn[0], vn[1])
        cog = math.degrees(math.atan2(vn[1], vn[0])) % 360.0 if ground > 0.1 else 0.0
        # The simulator's HIL_GPS is a perfect fix: report a healthy 3D fix (MAVSDK wants >= 3).
        return mavlink.MAVLink_gps_raw_int_message(
            int(self.sim_time_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), 80, 120, int(ground * 100), int(cog * 100) % 36000, 12)

    def _global_position_int(self):
        s = self.state
        if s is None:
            return None
        lat, lon, alt = self.projection.to_global(s.position)
        vn = enu_to_ned(s.velocity)
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(s.position[2] * 1000)), *(int(round(v * 100)) for v in vn), int(round(self._heading() * 100)) % 36000)

    def _local_position_ned(self):
        s = self.state
        if s is None:
            return None
        p, v = enu_to_ned(s.position), enu_to_ned(s.velocity)
        return mavlink.MAVLink_local_position_ned_message(self._boot_ms, *map(float, p), *map(float, v))

    def _vfr_hud(self):
        s = self.state
        if s is None:
            return None
        ground = math.hypot(s.velocity[0], s.velocity[1])
        throttle = int(round(100 * max(self._power_w, 0.0) / 400.0)) if self.commander.armed else 0
        return mavlink.MAVLink_vfr_hud_message(ground, ground, int(round(self._heading())) % 360,
                                               min(throttle, 100), float(self.projection.alt_m + s.position[2]),
                                               float(s.velocity[2]))

    def _attitude_quaternion(self):
        s = self.state
        if s is None:
            return None
        q = quat_enu_flu_to_ned_frd(s.quaternion)
        w = s.angular_velocity
        return mavlink.MAVLink_attitude_quaternion_message(
            self._boot_ms, *map(float, q), float(w[0]), float(-w[1]), float(-w[2]), [0.0, 0.0, 0.0, 0.0])

    def _attitude(self):
        s = self.state
        if s is None:
            return None
        roll, pitch, yaw = euler_of(quat_enu_flu_to_ned_frd(s.quaternion))  # MAVLink's: NED/FRD
        r = s.angular_velocity
        return mavlink.MAVLink_attitude_message(self._boot_ms, roll, pitch, yaw, float(r[0]), float(-r[1]),
                                                float(-r[2]))

    def _odometry(self):
        s = self.state
        if s is None:
            return None
        p, v = enu_to_ned(s.position), enu_to_ned(s.velocity)
        q = quat_enu_flu_to_ned_frd(s.quaternion)
        w = s.angular_velocity  # ODOMETRY's velocity is in its child frame: here LOCAL_NED, as the position
        nan21 = [math.nan] * 21
        return mavlink.MAVLink_odometry_message(
            int(self.sim_time_s * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
            *map(float, p), [float(x) for x in q], *map(float, v), float(w[0]), float(-w[1]), float(-w[2]),
            nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100)

    def _altitude(self):
        s = self.state
        if s is None:
            return None
        z = float(s.position[2])
        amsl = float(self.projection.alt_m) + z
        return mavlink.MAVLink_altitude_message(int(self.sim_time_s * 1e6), amsl, amsl, z, z, math.nan, math.nan)

    def _system_time(self):
        return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), self._boot_ms)

    def _estimator_status(self):
        e = self.estimator_status
        if e is None:
            if self.state is None:
                return None
            flags, h, v = mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_POS_HORIZ_ABS, 0.0, 0.0  # truth
        else:
            flags = mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_VELOCITY_VERT
            if not e.dead_reckoning:
                flags |= (mavlink.ESTIMATOR_POS_HORIZ_REL | mavlink.ESTIMATOR_POS_HORIZ_ABS
                          | mavlink.ESTIMATOR_POS_VERT_ABS)
            h, v = math.hypot(e.position_std_m[0], e.position_std_m[1]), abs(e.position_std_m[2])
        return mavlink.MAVLink_estimator_status_message(int(self.sim_time_s * 1e6), flags, 0.0, 0.0, 0.0, 0.0,
                                                        0.0, 0.0, float(h), float(v))

    def _position_target_local_ned(self):
        r = self.reference
        if r is None:
            return None
        p, v, a = enu_to_ned(r.position), enu_to_ned(r.velocity), enu_to_ned(r.acceleration)
        return mavlink.MAVLink_position_target_local_ned_message(
            self._boot_ms, mavlink.MAV_FRAME_LOCAL_NED, mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
            *map(float, p), *map(float, v), *map(float, a), _mavlink_yaw(r.yaw), 0.0)

    def _position_target_global_int(self):
        r = self.reference
        if r is None:
            return None
        lat, lon, alt = self.projection.to_global(r.position)
        v, a = enu_to_ned(r.velocity), enu_to_ned(r.acceleration)
        return mavlink.MAVLink_position_target_global_int_message(
            self._boot_ms, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
            int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt), *map(float, v), *map(float, a),
            _mavlink_yaw(r.yaw), 0.0)

    BUILDERS = {
        "HEARTBEAT": _heartbeat, "SYS_STATUS": _sys_status, "BATTERY_STATUS": _battery_status,
        "EXTENDED_SYS_STATE": _extended_sys_state, "MISSION_CURRENT": _mission_current,
        "HOME_POSITION": _home_position, "GPS_RAW_INT": _gps_raw_int, "GLOBAL_POSITION_INT": _global_position_int,
        "LOCAL_POSITION_NED": _local_position_ned, "VFR_HUD": _vfr_hud, "ATTITUDE_QUATERNION": _attitude_quaternion,
        "ATTITUDE": _attitude, "ODOMETRY": _odometry, "ALTITUDE": _altitude, "SYSTEM_TIME": _system_time,
        "ESTIMATOR_STATUS": _estimator_status, "POSITION_TARGET_LOCAL_NED": _position_target_local_ned,
        "POSITION_TARGET_GLOBAL_INT": _position_target_global_int,
    }

    def _heading(self) -> float:
        """Degrees from north, clockwise."""
        return math.degrees(math.pi / 2 - yaw_of(np.array(self.state.quaternion))) % 360.0


def _mavlink_yaw(yaw_enu: float) -> float:
    """ENU yaw (rad, 0 = east, CCW) -> MAVLink's (rad, 0 = north, clockwise), wrapped to [-pi, pi)."""
    yaw = math.pi / 2 - yaw_enu
    return (yaw + math.pi) % (2 * math.pi) - math.pi
