"""The ground-station link: routing, commands, and the mission, parameter and telemetry services.

Telemetry (telemetry.py) goes to the configured endpoints (QGC's 14550 and the API port 14540 by
default) and to every peer that has spoken to us; replies go to the sender. The mission protocol is
mission_transfer.py, the parameter protocol param_protocol.py; this module routes messages to them
and answers commands. From the bus it takes the state estimate and energy for telemetry, `/events`
(sent as STATUSTEXT) and `/mission/reached` (MISSION_ITEM_REACHED); an accepted upload is
published as `/mission/uploaded`.

Commands: every COMMAND_LONG / COMMAND_INT addressed to us (system 1 or 0, component 1 or 0) gets one
COMMAND_ACK with a true MAV_RESULT: ACCEPTED, DENIED when the vehicle's state forbids it (e.g.
TAKEOFF while disarmed), UNSUPPORTED for a command or mode this autopilot does not have, FAILED when
it was allowed but could not be done. Handlers are idempotent because clients resend after ~0.5 s.
"""

from __future__ import annotations

import math
import time

from autopilot import commander as cmdr
from autopilot.geometry import LocalProjection
from autopilot.mavlink.link import Address, UdpLink, mavlink
from autopilot.mavlink.mission_transfer import MissionServer
from autopilot.mavlink.param_protocol import ParamServer
from autopilot.mavlink.telemetry import Rates, Telemetry
from autopilot.msgs import Event, MissionItemReached, MissionUploaded

SYSTEM_ID, COMPONENT_ID = 1, 1
# MAV_PROTOCOL_CAPABILITY: MISSION_FLOAT | MISSION_INT | COMMAND_INT | PARAM_ENCODE_C_CAST | MAVLINK2 |
# SET_ATTITUDE_TARGET is not claimed: there is no offboard control.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 0xFF  # 0.1.0 release, PX4's encoding

MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_PAUSE_CONTINUE = 193
MAV_CMD_DO_SET_MISSION_CURRENT = 224
MAV_CMD_MISSION_START = 300
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_HOME_POSITION = 410
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_DISARM_MAGIC = 21196
MAV_MODE_FLAG_CUSTOM, MAV_MODE_FLAG_AUTO = 1, 4


class GcsLink:
    def __init__(self, bus, link: UdpLink, targets: list[Address], commander: cmdr.Commander,
                 projection: LocalProjection, sim_time=lambda: 0.0, log=print, clock=time.monotonic):
        self.bus = bus
        self.link = link
        self.targets = list(targets)
        self.peers: list[Address] = []
        self.commander = commander
        self.projection = projection
        self.log = log
        self._clock = clock
        self._sim_time = sim_time
        self.missions = MissionServer(self._reply, clock, on_accepted=self._on_mission,
                                      system_id=SYSTEM_ID, component_id=COMPONENT_ID)
        self.params = ParamServer(commander.params, self._reply, self.broadcast,
                                  lambda text: self.statustext("warning", text), SYSTEM_ID, COMPONENT_ID)
        self.telemetry = Telemetry(commander, projection)
        self.rates = Rates()
        self._last_mission_current: tuple | None = None
        self._last_status: tuple | None = None
        self._last_gcs_heartbeat: float | None = None  # wall time of the last heartbeat from a GCS
        self._after_ack: list = []  # messages a command asked for, sent after its COMMAND_ACK
        bus.subscribe("/events", self._on_event)
        bus.subscribe("/mission/reached", self._on_reached)

    # -- sending --------------------------------------------------------------------------------
    def _reply(self, msg, addr: Address) -> None:
        self.link.send(msg, addr)

    def broadcast(self, msg) -> None:
        for addr in self.targets + [p for p in self.peers if p not in self.targets]:
            self.link.send(msg, addr)

    def statustext(self, level: str, text: str) -> None:
        severity = {"error": 3, "warning": 4, "info": 6}.get(level, 6)
        self.broadcast(mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def _on_event(self, _topic: str, event: Event) -> None:
        self.statustext(event.level, event.text)

    def _on_reached(self, _topic: str, reached: MissionItemReached) -> None:
        self.broadcast(mavlink.MAVLink_mission_item_reached_message(reached.seq))

    def _on_mission(self, items) -> None:
        self.bus.publish("/mission/uploaded", MissionUploaded(self._sim_time(), tuple(items)))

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
        if self.missions.handle(msg, addr) or self.params.handle(msg, addr):
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                self._last_gcs_heartbeat = self._clock()
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(msg):
                return
            if kind == "COMMAND_LONG":
                params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            else:  # x, y are int32 (degrees*1e7 for positions); none of our commands reads them
                params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
            self._after_ack: list = []
            result = self._command(msg.command, params, addr)
            self.link.send(mavlink.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr)
            for reply in self._after_ack:  # a requested message follows its ACK, as the spec orders
                self.link.send(reply, addr)
        elif kind == "SET_MODE" and msg.target_system in (0, SYSTEM_ID):
            # No ACK exists for this message: clients (QGC) confirm with the next heartbeat.
            if msg.base_mode & MAV_MODE_FLAG_CUSTOM:
                self.commander.set_mode(*cmdr.split_custom_mode(msg.custom_mode))
        elif kind == "MISSION_SET_CURRENT" and self._for_us(msg):
            if self.commander.set_current(msg.seq) == cmdr.ACCEPTED:
                self.rates.send_now("MISSION_CURRENT")  # the spec's answer to MISSION_SET_CURRENT
        elif kind == "FILE_TRANSFER_PROTOCOL" and self._for_us(msg):
            self.link.send(_ftp_nak(msg), addr)
        elif kind == "PING" and msg.target_system == 0:
            self.link.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                        msg.get_srcComponent()), addr)

    @staticmethod
    def _for_us(msg) -> bool:
        return msg.target_system in (0, SYSTEM_ID) and msg.target_component in (0, COMPONENT_ID)

    def _command(self, command: int, p: list[float], addr: Address) -> int:
        c = self.commander
        if command == MAV_CMD_COMPONENT_ARM_DISARM:
            return c.arm() if p[0] >= 0.5 else c.disarm(force=int(_or(p[1], 0)) == FORCE_DISARM_MAGIC)
        if command == MAV_CMD_NAV_TAKEOFF:
            return c.takeoff(p[6])
        if command == MAV_CMD_NAV_LAND:
            return c.land()
        if command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return c.return_to_launch()
        if command == MAV_CMD_MISSION_START:
            # p1 first item (0 = from the current one, as PX4 treats an unset start); p2 last is ignored.
            first = int(_or(p[0], 0))
            return c.start_mission(first if first > 0 else None)
        if command == MAV_CMD_DO_SET_MODE:
            base = int(_or(p[0], 0))
            if not base & MAV_MODE_FLAG_CUSTOM:
                # A plain base mode, as PX4 reads it: AUTO_ENABLED means the mission (pymavlink's and
                # MAVProxy's `mode 4` send this); anything else has no mode here.
                return c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) if base & MAV_MODE_FLAG_AUTO else \
                    cmdr.UNSUPPORTED
            main, sub = int(_or(p[1], 0)), int(_or(p[2], 0))
            if main != cmdr.MAIN_AUTO or sub not in cmdr.MODE_NAMES:
                return cmdr.UNSUPPORTED
            return c.set_mode(main, sub)
        if command == MAV_CMD_DO_PAUSE_CONTINUE:
            return c.hold() if int(_or(p[0], 0)) == 0 else c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION)
        if command == MAV_CMD_DO_CHANGE_SPEED:
            return c.change_speed(p[1])
        if command == MAV_CMD_DO_SET_MISSION_CURRENT:
            result = c.set_current(int(_or(p[0], -1)))
            self.rates.send_now("MISSION_CURRENT")
            return result
        if command == MAV_CMD_GET_HOME_POSITION:
            self._after_ack.append(self.telemetry.build("HOME_POSITION"))
            return cmdr.ACCEPTED
        if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._after_ack.append(self._autopilot_version())
            return cmdr.ACCEPTED
        if command == MAV_CMD_REQUEST_MESSAGE:
            msg = self._message_by_id(int(_or(p[0], -1)))
            if msg is None:
                return cmdr.UNSUPPORTED
            self._after_ack.append(msg)
            return cmdr.ACCEPTED
        if command == MAV_CMD_SET_MESSAGE_INTERVAL:
            return cmdr.ACCEPTED if self.rates.set_interval(int(_or(p[0], -1)), _or(p[1], 0)) else cmdr.UNSUPPORTED
        if command == MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(_or(p[0], -1))
            self._after_ack.append(mavlink.MAVLink_message_interval_message(msg_id, self.rates.interval_us(msg_id)))
            return cmdr.ACCEPTED
        return cmdr.UNSUPPORTED

    def _message_by_id(self, msg_id: int):
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_PROTOCOL_VERSION:
            return mavlink.MAVLink_protocol_version_message(200, 100, 200, [0] * 8, [0] * 8)
        entry = mavlink.mavlink_map.get(msg_id)
        if entry is None:
            return None
        return self.telemetry.build(entry.msgname)

    # -- every loop -----------------------------------------------------------------------------
    def update(self) -> None:
        """Telemetry that is due, and the data-link watch; call every loop (wall-clock driven)."""
        latest = self.bus.latest
        power = latest.get("/power")
        self.telemetry.update(self._sim_time(), latest.get("/estimator/state"),
                              power.energy_j if power is not None else 0.0)
        c = self.commander
        current = (c.mission_seq(), len(c.mission), c.state, c.mission_complete)
        if current != self._last_mission_current:
            self._last_mission_current = current
            self.rates.send_now("MISSION_CURRENT")
        status = (c.custom_mode, c.armed, c.state)
        if status != self._last_status:
            # A mode or arming change goes out at once: clients confirm a mode change with the next
            # heartbeat, and a short-lived mode (a resumed mission's last leg) must not fall between two.
            self._last_status = status
            self.rates.send_now("HEARTBEAT")
            self.rates.send_now("EXTENDED_SYS_STATE")
        now = self._clock()
        heard = self._last_gcs_heartbeat
        if heard is not None and now - heard > c.params["COM_DL_LOSS_T"]:
            c.datalink_lost()
        for name in self.rates.due(now):
            msg = self.telemetry.build(name)
            if msg is not None:
                self.broadcast(msg)

    def _autopilot_version(self):
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18)


def _or(value: float, default: float) -> float:
    """A command parameter, or `default` where the client left it unset (NaN)."""
    return default if value is None or not math.isfinite(value) else value


# MAVLink FTP: there is no file system to serve. Saying so at once (a NAK) spares clients their
# timeout: MAVProxy tries FTP for the parameter list first and waits 12 s for an answer otherwise.
FTP_OPEN_FILE_RO, FTP_NAK, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 4, 129, 7, 10


def _ftp_nak(msg):
    request = bytes(msg.payload)
    seq = int.from_bytes(request[0:2], "little")
    opcode = request[3]
    error = FTP_ERR_FILE_NOT_FOUND if opcode == FTP_OPEN_FILE_RO else FTP_ERR_UNKNOWN_COMMAND
    header = ((seq + 1) & 0xFFFF).to_bytes(2, "little") + bytes([request[2], FTP_NAK, 1, opcode, 0, 0]) + bytes(4)
    payload = header + bytes([error]) + bytes(251 - len(header) - 1)
    return mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                          list(payload))
