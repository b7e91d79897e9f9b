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
SEVERITY = {"error": mavlink.MAV_SEVERITY_ERROR, "warning": mavlink.MAV_SEVERITY_WARNING,
            "info": mavlink.MAV_SEVERITY_INFO}

FORCE_DISARM_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that disarms in flight (not in the dialect)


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
        severity = SEVERITY.get(level, mavlink.MAV_SEVERITY_INFO)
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
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self.commander.set_mode(*cmdr.split_custom_mode(msg.custom_mode))
        elif kind == "MISSION_SET_CURRENT" and self._for_us(msg):
            if self.commander.set_current(msg.seq) == mavlink.MAV_RESULT_ACCEPTED:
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
        handler = _COMMANDS.get(command)
        return mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(self, p)

    # -- one handler per MAV_CMD (the table _COMMANDS below); each returns a MAV_RESULT ----------
    def _arm_disarm(self, p: list[float]) -> int:
        c = self.commander
        return c.arm() if p[0] >= 0.5 else c.disarm(force=int(_or(p[1], 0)) == FORCE_DISARM_MAGIC)

    def _takeoff(self, p: list[float]) -> int:
        return self.commander.takeoff(p[6])

    def _land(self, p: list[float]) -> int:
        return self.commander.land()

    def _return_to_launch(self, p: list[float]) -> int:
        return self.commander.return_to_launch()

    def _mission_start(self, p: list[float]) -> int:
        # p1 first item (0 = from the current one, as PX4 treats an unset start); p2 last is ignored.
        first = int(_or(p[0], 0))
        return self.commander.start_mission(first if first > 0 else None)

    def _set_mode(self, p: list[float]) -> int:
        base = int(_or(p[0], 0))
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            # A plain base mode, as PX4 reads it: AUTO_ENABLED means the mission (pymavlink's and
            # MAVProxy's `mode 4` send this); anything else has no mode here.
            if not base & mavlink.MAV_MODE_FLAG_AUTO_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED
            return self.commander.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION)
        main, sub = int(_or(p[1], 0)), int(_or(p[2], 0))
        if not cmdr.mode_supported(main, sub):
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self.commander.set_mode(main, sub)

    def _pause_continue(self, p: list[float]) -> int:
        c = self.commander
        return c.hold() if int(_or(p[0], 0)) == 0 else c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION)

    def _change_speed(self, p: list[float]) -> int:
        return self.commander.change_speed(p[1])

    def _set_mission_current(self, p: list[float]) -> int:
        result = self.commander.set_current(int(_or(p[0], -1)))
        self.rates.send_now("MISSION_CURRENT")
        return result

    def _get_home_position(self, p: list[float]) -> int:
        self._after_ack.append(self.telemetry.build("HOME_POSITION"))
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_capabilities(self, p: list[float]) -> int:
        self._after_ack.append(self._autopilot_version())
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_message(self, p: list[float]) -> int:
        msg = self._message_by_id(int(_or(p[0], -1)))
        if msg is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._after_ack.append(msg)
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_message_interval(self, p: list[float]) -> int:
        if self.rates.set_interval(int(_or(p[0], -1)), _or(p[1], 0)):
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _get_message_interval(self, p: list[float]) -> int:
        msg_id = int(_or(p[0], -1))
        self._after_ack.append(mavlink.MAVLink_message_interval_message(msg_id, self.rates.interval_us(msg_id)))
        return mavlink.MAV_RESULT_ACCEPTED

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


_COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: GcsLink._arm_disarm,
    mavlink.MAV_CMD_NAV_TAKEOFF: GcsLink._takeoff,
    mavlink.MAV_CMD_NAV_LAND: GcsLink._land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: GcsLink._return_to_launch,
    mavlink.MAV_CMD_MISSION_START: GcsLink._mission_start,
    mavlink.MAV_CMD_DO_SET_MODE: GcsLink._set_mode,
    mavlink.MAV_CMD_DO_PAUSE_CONTINUE: GcsLink._pause_continue,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: GcsLink._change_speed,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: GcsLink._set_mission_current,
    mavlink.MAV_CMD_GET_HOME_POSITION: GcsLink._get_home_position,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: GcsLink._request_capabilities,
    mavlink.MAV_CMD_REQUEST_MESSAGE: GcsLink._request_message,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: GcsLink._set_message_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: GcsLink._get_message_interval,
}


def _or(value: float, default: float) -> float:
    """A command parameter, or `default` where the client left it unset (NaN)."""
    return default if value is None or not math.isfinite(value) else value


# MAVLink FTP: there is no file system to serve. Saying so at once (a NAK) spares clients their
# timeout: MAVProxy tries FTP for the parameter list first and waits 12 s for an answer otherwise.
def _ftp_nak(msg):
    request = bytes(msg.payload)
    seq = int.from_bytes(request[0:2], "little")
    opcode = request[3]
    error = mavlink.MAV_FTP_ERR_FILENOTFOUND if opcode == mavlink.MAV_FTP_OPCODE_OPENFILERO \
        else mavlink.MAV_FTP_ERR_UNKNOWNCOMMAND
    fields = bytes([request[2], mavlink.MAV_FTP_OPCODE_NAK, 1, opcode, 0, 0])  # session, opcode, size, req, burst
    header = ((seq + 1) & 0xFFFF).to_bytes(2, "little") + fields + bytes(4)
    payload = header + bytes([error]) + bytes(251 - len(header) - 1)
    return mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                          list(payload))
