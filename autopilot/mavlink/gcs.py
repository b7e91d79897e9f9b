"""The ground-station link: routing, commands, and the mission, parameter and telemetry services.

Telemetry (telemetry.py) goes to the configured endpoints (QGC's 14550 and the API port 14540 by
default) and to every peer that has spoken to us; replies go to the sender. The mission protocol is
mission_transfer.py, the parameter protocol param_protocol.py; this module routes messages to them
and answers commands. From the bus it takes the state estimate and energy for telemetry, `/events`
(sent as STATUSTEXT) and `/mission/reached` (MISSION_ITEM_REACHED); an accepted upload is
published as `/mission/uploaded`.

Signing (signing.py): with a key, only validly signed messages (and PX4's unsigned allowlist) get past
poll(); the rest are dropped before anything sees them, counted and reported on `/events`.

Commands: every COMMAND_LONG / COMMAND_INT addressed to us (system 1 or 0, component 1 or 0) gets one
COMMAND_ACK with a true MAV_RESULT: ACCEPTED, DENIED when the vehicle's state forbids it (e.g.
TAKEOFF while disarmed), UNSUPPORTED for a command or mode this autopilot does not have, FAILED when
it was allowed but could not be done. Handlers are idempotent because clients resend after ~0.5 s.
"""

from __future__ import annotations

import math
import time

import numpy as np

from autopilot import commander as cmdr
from autopilot.geometry import LocalProjection, yaw_of
from autopilot.mavlink.link import Address, UdpLink, mavlink
from autopilot.mavlink.mission_transfer import MissionServer
from autopilot.mavlink.param_protocol import ParamServer
from autopilot.mavlink.signing import Signing
from autopilot.mavlink.telemetry import NAMES_BY_ID, PROFILES, Rates, Telemetry
from autopilot.msgs import Event, MissionItemReached, MissionUploaded, OffboardSetpoint
from autopilot.param_store import INT, ParamSpec

COMPONENT_ID = 1
# MAV_PROTOCOL_CAPABILITY: what is really there. PARAM_ENCODE_BYTEWISE as PX4 (param_protocol.py);
# SET_ATTITUDE_TARGET is not claimed: offboard control takes positions, velocities and accelerations.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
PARAMS = (
    ParamSpec("MAV_SYS_ID", 1, 1, 250, INT, "", "mavlink",
              "MAVLink system id of this vehicle (read at start; `quadpilot sitl --vehicles N` gives 1..N)"),
)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 0xFF  # 0.1.0 release, PX4's encoding
SEVERITY = {"error": mavlink.MAV_SEVERITY_ERROR, "warning": mavlink.MAV_SEVERITY_WARNING,
            "info": mavlink.MAV_SEVERITY_INFO}

FORCE_DISARM_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that disarms in flight (not in the dialect)


class GcsLink:
    def __init__(self, bus, link: UdpLink, targets: list[Address], commander: cmdr.Commander,
                 projection: LocalProjection, sim_time=lambda: 0.0, log=print, clock=time.monotonic,
                 onboard: tuple[Address, ...] = (), system_id: int = 1, signing_key: str | None = None,
                 failures=None):
        self.bus = bus
        self.failures = failures  # the FailureInjector MAV_CMD_INJECT_FAILURE drives, or None
        self.link = link
        self.system_id = system_id  # MAV_SYS_ID, which also numbers the link's own frames (UdpLink)
        self.targets = list(targets)
        self.onboard = tuple(onboard)  # targets (and peers) with PX4's onboard stream rates: the API port
        self.peers: list[Address] = []
        self.commander = commander
        self.projection = projection
        self.log = log
        self._clock = clock
        self._sim_time = sim_time
        self.missions = MissionServer(self._reply, clock, on_accepted=self._on_mission,
                                      system_id=self.system_id, component_id=COMPONENT_ID,
                                      warn=lambda text: self.statustext("error", text))
        self.params = ParamServer(commander.params, self._reply, self.broadcast,
                                  lambda text: self.statustext("warning", text), self.system_id, COMPONENT_ID)
        self.telemetry = Telemetry(commander, projection)
        self.rates = {profile: Rates(hz) for profile, hz in PROFILES.items()}
        self._last_mission_current: tuple | None = None
        self._last_status: tuple | None = None
        self._last_gcs_heartbeat: float | None = None  # wall time of the last heartbeat from a GCS
        self._after_ack: list = []  # messages a command asked for, sent after its COMMAND_ACK
        self._sender: Address | None = None  # who sent the command being handled
        self._text_id = 0  # STATUSTEXT.id of the last chunked text
        self._frame = mavlink.MAV_FRAME_GLOBAL  # the frame of the command being handled (COMMAND_INT's)
        self._setpoint_refused = ("", -math.inf)  # (text, wall time) of the last refusal said
        # signs with the link's own packer; `signing_key`: where the key is kept (None: in memory only)
        self.signing = Signing(link.packer, signing_key, self._event)
        bus.subscribe("/events", self._on_event)
        bus.subscribe("/mission/reached", self._on_reached)

    # -- sending --------------------------------------------------------------------------------
    def _reply(self, msg, addr: Address) -> None:
        self.link.send(msg, addr)

    def _everyone(self) -> list[Address]:
        return self.targets + [p for p in self.peers if p not in self.targets]

    def _profile(self, addr: Address) -> str:
        return "onboard" if addr in self.onboard else "normal"

    def broadcast(self, msg) -> None:
        for addr in self._everyone():
            self.link.send(msg, addr)

    def _send_now(self, name: str) -> None:
        for rates in self.rates.values():
            rates.send_now(name)

    def statustext(self, level: str, text: str) -> None:
        """A STATUSTEXT; a text longer than its 50 characters goes in chunks with one id (MAVLink 2)."""
        severity = SEVERITY.get(level, mavlink.MAV_SEVERITY_INFO)
        data = text.encode()[:50 * 8]
        if len(data) <= 50:
            self.broadcast(mavlink.MAVLink_statustext_message(severity, data, 0, 0))
            return
        self._text_id = self._text_id % 65535 + 1
        for k in range(0, len(data), 50):
            self.broadcast(mavlink.MAVLink_statustext_message(severity, data[k:k + 50], self._text_id, k // 50))

    def _event(self, level: str, text: str) -> None:
        self.bus.publish("/events", Event(self._sim_time(), level, text))

    def _on_event(self, _topic: str, event: Event) -> None:
        self.statustext(event.level, event.text)

    def _on_reached(self, _topic: str, reached: MissionItemReached) -> None:
        self.broadcast(mavlink.MAVLink_mission_item_reached_message(reached.seq))

    def _on_mission(self, items, mission_type: int) -> None:
        self.bus.publish("/mission/uploaded", MissionUploaded(self._sim_time(), tuple(items), mission_type))

    # -- receiving ------------------------------------------------------------------------------
    def poll(self) -> None:
        for msg, addr in self.link.receive():
            if not self.signing.accept(msg):
                continue
            if addr not in self.peers:
                self.peers.append(addr)
                # A new ground station gets home at once: scripts build waypoints from it right after
                # discovery, and its stream is slow (0.5 Hz).
                self.link.send(self.telemetry.build("HOME_POSITION"), addr)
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
                self._frame = mavlink.MAV_FRAME_GLOBAL  # PX4 reads a COMMAND_LONG's position as AMSL
            else:  # x, y: degrees * 1e7 (0, 0 or INT32_MAX: not set)
                unset = (msg.x, msg.y) == (0, 0) or INT32_MAX in (msg.x, msg.y)
                lat, lon = (math.nan, math.nan) if unset else (msg.x * 1e-7, msg.y * 1e-7)
                params = [msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, msg.z]
                self._frame = msg.frame
            self._after_ack: list = []
            result = self._command(msg.command, params, addr)
            self.link.send(mavlink.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr)
            for reply in self._after_ack:  # a requested message follows its ACK, as the spec orders
                self.link.send(reply, addr)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            if msg.target_system in (0, self.system_id):
                self._offboard_setpoint(msg)
        elif kind == "SET_ATTITUDE_TARGET":
            if msg.target_system in (0, self.system_id):
                self._refuse_setpoint("Offboard attitude setpoints are not supported: send positions, "
                                      "velocities or accelerations")
        elif kind == "SET_MODE" and msg.target_system in (0, self.system_id):
            # No ACK exists for this message: clients (QGC) confirm with the next heartbeat.
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self.commander.set_mode(*cmdr.split_custom_mode(msg.custom_mode))
        elif kind == "MISSION_SET_CURRENT" and self._for_us(msg):
            if self.commander.set_current(msg.seq) == mavlink.MAV_RESULT_ACCEPTED:
                self._send_now("MISSION_CURRENT")  # the spec's answer to MISSION_SET_CURRENT
        elif kind == "SETUP_SIGNING" and self._for_us(msg):
            self.signing.setup(msg, self.commander.armed)
        elif kind == "FILE_TRANSFER_PROTOCOL" and self._for_us(msg):
            self.link.send(_ftp_nak(msg), addr)
        elif kind == "PING" and msg.target_system == 0:
            self.link.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                        msg.get_srcComponent()), addr)

    # -- offboard setpoints: checked and converted here, at the wire; the commander keeps or refuses them --
    def _offboard_setpoint(self, msg) -> None:
        mask = msg.type_mask
        used = [not mask & bit for bit in _SETPOINT_BITS]  # x y z vx vy vz ax ay az yaw yaw_rate
        if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET:
            return self._refuse_setpoint("Offboard setpoint refused: force setpoints are not supported")
        state = self.bus.latest.get("/estimator/state")
        if state is None:
            return self._refuse_setpoint("Offboard setpoint refused: no state estimate yet")
        global_int = msg.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
        values = [msg.lat_int, msg.lon_int, msg.alt] if global_int else [msg.x, msg.y, msg.z]
        values += [msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate]
        bad = [name for name, u, v in zip(_SETPOINT_FIELDS, used, values) if u and not math.isfinite(v)]
        if bad:
            return self._refuse_setpoint(f"Offboard setpoint refused: {', '.join(bad)} not a number")
        nan3 = (math.nan,) * 3
        frame = msg.coordinate_frame
        yaw_now = yaw_of(np.array(state.quaternion))
        if global_int:
            if frame not in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                return self._refuse_setpoint(f"Offboard setpoint refused: frame {frame} not supported")
            rotate = _identity
            position = nan3
            if any(used[:3]):
                if not all(used[:3]):
                    return self._refuse_setpoint("Offboard setpoint refused: lat, lon, alt come together")
                amsl = msg.alt + (self.projection.alt_m if frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT else 0)
                position = tuple(float(v) for v in self.projection.to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7,
                                                                          amsl))
        else:
            if frame not in _LOCAL_FRAMES:
                return self._refuse_setpoint(f"Offboard setpoint refused: frame {frame} not supported")
            body = frame in _BODY_FRAMES
            rotate = _yaw_rotation(yaw_now) if body else _identity
            offset = frame in _OFFSET_FRAMES
            xyz = _ned_to_enu(values[0:3], used[0:3])
            position = tuple(rotate(xyz) + (np.array(state.position) if offset else 0.0))
        velocity = tuple(rotate(_ned_to_enu(values[3:6], used[3:6])))
        acceleration = tuple(rotate(_ned_to_enu(values[6:9], used[6:9])))
        yaw = math.pi / 2 - values[9] if used[9] else math.nan
        yaw_rate = -values[10] if used[10] else math.nan
        self.bus.publish("/offboard/setpoint", OffboardSetpoint(
            self._sim_time(), *(tuple(float(v) for v in vec) for vec in (position, velocity, acceleration)),
            float(yaw), float(yaw_rate)))

    def _refuse_setpoint(self, text: str) -> None:
        """A setpoint stream that cannot be used is said once a second (wall clock), not at its rate."""
        now = self._clock()
        said, at = self._setpoint_refused
        if text != said or now - at >= 1.0:
            self.statustext("warning", text)
            self._setpoint_refused = (text, now)

    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, self.system_id) and msg.target_component in (0, COMPONENT_ID)

    def _command(self, command: int, p: list[float], addr: Address) -> int:
        handler = _COMMANDS.get(command)
        self._sender = addr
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

    def _relative_alt(self, alt: float) -> float | None:
        """A command's altitude as m above home, by its frame; None for a frame this autopilot has not."""
        if not math.isfinite(alt):
            return math.nan
        if self._frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return alt
        if self._frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            return alt - self.projection.alt_m
        self.statustext("warning", f"Command refused: frame {self._frame} not supported")
        return None

    def _reposition(self, p: list[float]) -> int:
        # p1 speed (-1: default), p2 flags, p4 yaw (deg, NaN: keep), p5 lat, p6 lon, p7 altitude
        alt = self._relative_alt(p[6])
        if alt is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self.commander.reposition(p[4], p[5], alt, p[3], _or(p[0], -1))

    def _orbit(self, p: list[float]) -> int:
        # p1 radius (m, > 0 clockwise), p2 tangential speed, p3 ORBIT_YAW_BEHAVIOUR, p4 orbits, p5-7 centre.
        # The altitude is AMSL whatever the frame, as PX4 reads it (MAVSDK's do_orbit sends AMSL in the
        # relative-altitude frame).
        alt = p[6] - self.projection.alt_m if math.isfinite(p[6]) else math.nan
        return self.commander.orbit(p[0], p[1], p[2], p[3], p[4], p[5], alt)

    def _pause_continue(self, p: list[float]) -> int:
        c = self.commander
        return c.hold() if int(_or(p[0], 0)) == 0 else c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION)

    def _change_speed(self, p: list[float]) -> int:
        return self.commander.change_speed(p[1])

    def _set_mission_current(self, p: list[float]) -> int:
        result = self.commander.set_current(int(_or(p[0], -1)))
        self._send_now("MISSION_CURRENT")
        return result

    def _get_home_position(self, p: list[float]) -> int:
        self._after_ack.append(self.telemetry.build("HOME_POSITION"))
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_capabilities(self, p: list[float]) -> int:
        self._after_ack.append(self._autopilot_version())
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_message(self, p: list[float]) -> int:
        """Any message the telemetry builds, and AUTOPILOT_VERSION; TEMPORARILY_REJECTED for one that needs
        a state estimate before there is one, UNSUPPORTED for the rest (PROTOCOL_VERSION among them:
        pymavlink has no definition of it to send)."""
        msg_id = int(_or(p[0], -1))
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._after_ack.append(self._autopilot_version())
            return mavlink.MAV_RESULT_ACCEPTED
        name = NAMES_BY_ID.get(msg_id)
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        msg = self.telemetry.build(name)
        if msg is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self._after_ack.append(msg)
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_message_interval(self, p: list[float]) -> int:
        if self.rates[self._profile(self._sender)].set_interval(int(_or(p[0], -1)), _or(p[1], 0)):
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _get_message_interval(self, p: list[float]) -> int:
        msg_id = int(_or(p[0], -1))
        interval = self.rates[self._profile(self._sender)].interval_us(msg_id)
        self._after_ack.append(mavlink.MAVLink_message_interval_message(msg_id, interval))
        return mavlink.MAV_RESULT_ACCEPTED

    def _inject_failure(self, p: list[float]) -> int:
        if self.failures is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self.failures.inject(int(_or(p[0], -1)), int(_or(p[1], -1)), int(_or(p[2], 0)))

    # -- every loop -----------------------------------------------------------------------------
    def update(self) -> None:
        """Telemetry that is due, and the data-link watch; call every loop (wall-clock driven)."""
        self.signing.tick()
        latest = self.bus.latest
        power = latest.get("/power")
        reference = latest.get("/reference") if self.commander.flying else None
        self.telemetry.update(self._sim_time(), latest.get("/estimator/state"),
                              power.energy_j if power is not None else 0.0, reference,
                              latest.get("/estimator/status"))
        c = self.commander
        current = (c.mission_seq(), len(c.mission), c.state, c.mission_complete)
        if current != self._last_mission_current:
            self._last_mission_current = current
            self._send_now("MISSION_CURRENT")
        status = (c.custom_mode, c.armed, c.state)
        if status != self._last_status:
            # A mode or arming change goes out at once: clients confirm a mode change with the next
            # heartbeat, and a short-lived mode (a resumed mission's last leg) must not fall between two.
            self._last_status = status
            self._send_now("HEARTBEAT")
            self._send_now("EXTENDED_SYS_STATE")
        now = self._clock()
        heard = self._last_gcs_heartbeat
        if heard is not None and now - heard > c.params["COM_DL_LOSS_T"]:
            c.datalink_lost()
        batches: dict[Address, list] = {}  # what is due now goes to each ground station in one datagram
        for profile, rates in self.rates.items():
            due = rates.due(now)
            if not due:  # most loop turns: the next message is due later
                continue
            everyone = self._everyone()
            for name in due:
                msg = self.telemetry.build(name)
                if msg is None:
                    continue
                for addr in everyone:
                    if self._profile(addr) == profile:
                        batches.setdefault(addr, []).append(msg)
        for addr, msgs in batches.items():
            self.link.send_all(msgs, addr)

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
    mavlink.MAV_CMD_DO_REPOSITION: GcsLink._reposition,
    mavlink.MAV_CMD_DO_ORBIT: GcsLink._orbit,
    mavlink.MAV_CMD_INJECT_FAILURE: GcsLink._inject_failure,
}
INT32_MAX = 2 ** 31 - 1
_SETPOINT_BITS = tuple(getattr(mavlink, f"POSITION_TARGET_TYPEMASK_{n}_IGNORE")
                       for n in ("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW", "YAW_RATE"))
_SETPOINT_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")
_OFFSET_FRAMES = (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED,
                  mavlink.MAV_FRAME_BODY_FRD)
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD)
_LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED,) + _OFFSET_FRAMES


def _ned_to_enu(v, used) -> np.ndarray:
    """(north, east, down) -> (east, north, up), NaN where the mask leaves it unset."""
    n, e, d = (float(x) if u else math.nan for x, u in zip(v, used))
    return np.array([e, n, -d])


def _identity(v: np.ndarray) -> np.ndarray:
    return v


def _yaw_rotation(yaw: float):
    """Body (forward, left, up: a body frame's x, -y, -z) -> ENU, by the heading only (PX4's BODY_NED).
    _ned_to_enu has already swapped x and y: its input (fwd, right, down) arrives as (right, fwd, up)."""
    c, s = math.cos(yaw), math.sin(yaw)

    def rotate(v: np.ndarray) -> np.ndarray:
        right, forward, up = v
        return np.array([c * forward + s * right, s * forward - c * right, up])
    return rotate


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
