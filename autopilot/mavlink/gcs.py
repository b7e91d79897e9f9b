"""The ground-station link: PX4-compatible heartbeat and telemetry, commands, and the mission protocol.

Telemetry goes to the configured endpoints (QGC's 14550 and the API port 14540 by default) and to
every peer that has spoken to us; replies go to the sender. Periodic messages run on wall-clock time
(a GCS is a wall-clock program even when the simulation runs faster); their content is the
simulation's.
"""

from __future__ import annotations

import math
import time

import numpy as np

from autopilot import commander as cmdr
from autopilot.geometry import LocalProjection, enu_to_ned, quat_enu_flu_to_ned_frd, yaw_of
from autopilot.mavlink.link import Address, UdpLink, mavlink
from autopilot.mavlink.mission_transfer import MissionServer
from autopilot.msgs import VehicleState

SYSTEM_ID, COMPONENT_ID = 1, 1
# MAV_PROTOCOL_CAPABILITY: MISSION_FLOAT | MISSION_INT | COMMAND_INT | MAVLINK2
CAPABILITIES = 1 | 4 | 8 | 8192
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 0xFF  # 0.1.0 release, PX4's encoding

# name -> period (s); SET_MESSAGE_INTERVAL comes with the full protocol issue.
TELEMETRY_PERIODS = {"HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0,
                     "HOME_POSITION": 2.0, "MISSION_CURRENT": 1.0, "GLOBAL_POSITION_INT": 0.1,
                     "ATTITUDE_QUATERNION": 0.1}

MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_MISSION_START = 300
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_DISARM_MAGIC = 21196

MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4
MAV_LANDED_STATE = {"idle": 1, "landed": 1, "takeoff": 3, "mission": 2, "hold": 2, "land": 4}
MAV_MODE_FLAG = {"custom": 1, "auto": 4, "guided": 8, "stabilize": 16, "armed": 128}


class GcsLink:
    def __init__(self, link: UdpLink, targets: list[Address], commander: cmdr.Commander,
                 projection: LocalProjection, on_mission=None, log=print):
        self.link = link
        self.targets = list(targets)
        self.peers: list[Address] = []
        self.commander = commander
        self.projection = projection
        self.log = log
        self.missions = MissionServer(self._reply, time.monotonic, on_accepted=on_mission,
                                      system_id=SYSTEM_ID, component_id=COMPONENT_ID)
        self._next_due = {name: 0.0 for name in TELEMETRY_PERIODS}
        self._last_mission_current: tuple[int, int] | None = None
        self._announced_reached = 0
        self.sim_time_s = 0.0
        self.state: VehicleState | None = None
        self.energy_j = 0.0

    # -- sending --------------------------------------------------------------------------------
    def _reply(self, msg, addr: Address) -> None:
        self.link.send(msg, addr)

    def broadcast(self, msg) -> None:
        for addr in self.targets + [p for p in self.peers if p not in self.targets]:
            self.link.send(msg, addr)

    def statustext(self, level: str, text: str) -> None:
        severity = {"error": 3, "warning": 4, "info": 6}.get(level, 6)
        self.broadcast(mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    # -- receiving ------------------------------------------------------------------------------
    def poll(self) -> None:
        for msg, addr in self.link.receive():
            if addr not in self.peers:
                self.peers.append(addr)
            try:
                self._handle(msg, addr)
            except Exception as exc:  # one bad message must not take the link down
                self.log(f"gcs: error handling {msg.get_type()} from {addr}: {exc!r}")
        self.missions.poll()

    def _handle(self, msg, addr: Address) -> None:
        if self.missions.handle(msg, addr):
            return
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, SYSTEM_ID):
                return
            params = [msg.param1, msg.param2, msg.param3, msg.param4,
                      msg.param5 if kind == "COMMAND_LONG" else msg.x,
                      msg.param6 if kind == "COMMAND_LONG" else msg.y, msg.param7 if kind == "COMMAND_LONG" else msg.z]
            result = self._command(msg.command, params, addr)
            self.link.send(mavlink.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr)
        elif kind == "SET_MODE" and msg.target_system in (0, SYSTEM_ID):
            self.commander.set_mode(*cmdr.split_custom_mode(msg.custom_mode))
        elif kind == "MISSION_SET_CURRENT":
            pass  # comes with the full mission protocol issue

    def _command(self, command: int, p: list[float], addr: Address) -> int:
        c = self.commander
        if command == MAV_CMD_COMPONENT_ARM_DISARM:
            return c.arm() if p[0] >= 0.5 else c.disarm(force=int(p[1]) == FORCE_DISARM_MAGIC)
        if command == MAV_CMD_NAV_TAKEOFF:
            return c.takeoff(p[6])
        if command == MAV_CMD_NAV_LAND:
            return c.land()
        if command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return c.return_to_launch()
        if command == MAV_CMD_MISSION_START:
            return c.start_mission()
        if command == MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & MAV_MODE_FLAG["custom"]:
                return cmdr.UNSUPPORTED
            return c.set_mode(int(p[1]), int(p[2]))
        if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.link.send(self._autopilot_version(), addr)
            return cmdr.ACCEPTED
        if command == MAV_CMD_REQUEST_MESSAGE:
            msg = self._message_by_id(int(p[0]))
            if msg is None:
                return cmdr.UNSUPPORTED
            self.link.send(msg, addr)
            return cmdr.ACCEPTED
        if command == MAV_CMD_SET_MESSAGE_INTERVAL:
            return cmdr.ACCEPTED  # rates are fixed for now; accepted so clients proceed
        return cmdr.UNSUPPORTED

    def _message_by_id(self, msg_id: int):
        builders = {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
                    mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
                    mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
                    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state}
        build = builders.get(msg_id)
        return build() if build else None

    # -- telemetry ------------------------------------------------------------------------------
    def update(self, sim_time_s: float, state: VehicleState | None, energy_j: float) -> None:
        self.sim_time_s, self.state, self.energy_j = sim_time_s, state, energy_j
        c = self.commander
        reached = c.reached
        while self._announced_reached < len(reached):
            self.broadcast(mavlink.MAVLink_mission_item_reached_message(reached[self._announced_reached]))
            self._announced_reached += 1
        if len(reached) < self._announced_reached:
            self._announced_reached = len(reached)
        current = (c.mission_seq(), len(c.mission))
        now = time.monotonic()
        if current != self._last_mission_current:
            self._last_mission_current = current
            self._next_due["MISSION_CURRENT"] = 0.0
        for name, period in TELEMETRY_PERIODS.items():
            if now < self._next_due[name]:
                continue
            self._next_due[name] = now + period
            msg = self._telemetry(name)
            if msg is not None:
                self.broadcast(msg)

    def _telemetry(self, name: str):
        s = self.state
        if name == "HEARTBEAT":
            return self._heartbeat()
        if name == "SYS_STATUS":
            sensors = 0x1 | 0x2 | 0x4 | 0x8 | 0x20  # gyro, accel, mag, baro, GPS
            return mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 0, 16000, -1, -1,
                                                      0, 0, 0, 0, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            return self._extended_sys_state()
        if name == "HOME_POSITION":
            return self._home_position()
        if name == "MISSION_CURRENT":
            seq, total = self._last_mission_current or (0, 0)
            state = {"idle": 1, "landed": 5, "mission": 2, "hold": 3}.get(self.commander.state, 2)
            return mavlink.MAVLink_mission_current_message(seq, total, state if total else 1, 0)
        if s is None:
            return None
        boot_ms = int(self.sim_time_s * 1000) & 0xFFFFFFFF
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self.projection.to_global(s.position)
            vn = enu_to_ned(s.velocity)
            hdg = (math.degrees(math.pi / 2 - yaw_of(np.array(s.quaternion))) % 360.0)
            return mavlink.MAVLink_global_position_int_message(
                boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round(s.position[2] * 1000)), *(int(round(v * 100)) for v in vn),
                int(round(hdg * 100)) % 36000)
        if name == "ATTITUDE_QUATERNION":
            q = quat_enu_flu_to_ned_frd(s.quaternion)
            w = s.angular_velocity
            return mavlink.MAVLink_attitude_quaternion_message(
                boot_ms, *map(float, q), float(w[0]), float(-w[1]), float(-w[2]), [0.0, 0.0, 0.0, 0.0])
        return None

    def _heartbeat(self):
        c = self.commander
        base = MAV_MODE_FLAG["custom"] | MAV_MODE_FLAG["auto"] | MAV_MODE_FLAG["guided"] | \
            MAV_MODE_FLAG["stabilize"] | (MAV_MODE_FLAG["armed"] if c.armed else 0)
        status = MAV_STATE_ACTIVE if c.armed else MAV_STATE_STANDBY
        # type QUADROTOR (2), autopilot PX4 (12)
        return mavlink.MAVLink_heartbeat_message(2, 12, base, c.custom_mode, status, 3)

    def _extended_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message(0, MAV_LANDED_STATE.get(self.commander.state, 0))

    def _home_position(self):
        p = self.projection
        return mavlink.MAVLink_home_position_message(
            int(round(p.lat_deg * 1e7)), int(round(p.lon_deg * 1e7)), int(round(p.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.sim_time_s * 1e6))

    def _autopilot_version(self):
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18)
