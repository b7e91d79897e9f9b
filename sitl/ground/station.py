"""`quadpilot gcs ...` and the ground station inside `quadpilot fly`: pymavlink against any autopilot
that speaks the PX4 dialect of MAVLink (ours, or PX4 SITL itself).

Exit codes of the `gcs` commands: 0 done; 1 the vehicle refused, did not answer, or the link failed;
2 a bad argument or mission file (nothing was sent). Errors are one line on stderr.
"""

from __future__ import annotations

import functools
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from autopilot.mavlink.param_protocol import decode, encode  # noqa: E402
from autopilot.mavlink.ports import ports  # noqa: E402
from autopilot.mavlink.signing import ALLOWED_UNSIGNED, SigningKeyError, load_key  # noqa: E402
from autopilot.param_store import FLOAT, INT  # noqa: E402
from sitl.ground.mission_client import (  # noqa: E402
    MissionTransferError, clear_mission, download_mission, upload_mission,
)

FORCE_DISARM_MAGIC = 21196  # PX4's COMPONENT_ARM_DISARM param2 that disarms in flight (not in the dialect)
# `quadpilot gcs mode NAME`: PX4 custom modes (main 4 = AUTO, sub mode), as MAVSDK and QGC name them.
MODES = {"takeoff": 2, "hold": 3, "loiter": 3, "mission": 4, "rtl": 5, "land": 6}
OFFBOARD_MAIN_MODE = 6
# Setpoints by the wall clock, as a companion computer sends them; the autopilot judges the stream in
# simulated time (>= 2 Hz, as PX4), so at --speed max (5x real time and more) 10 Hz was too few.
SETPOINT_PERIOD_S = 0.02
# SET_POSITION_TARGET_LOCAL_NED type mask: position only (velocity, acceleration, yaw rate ignored; yaw 0)
OFFBOARD_POSITION_MASK = (mavutil.mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
                          | mavutil.mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                          | mavutil.mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
                          | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                          | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                          | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                          | mavutil.mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
STALL_TIMEOUT_S = 30.0  # no telemetry this long: the autopilot or the simulator is gone
DEFAULT_CONNECT = f"udpin:0.0.0.0:{ports(0).qgc}"  # where the autopilot sends QGC's telemetry


class GcsError(RuntimeError):
    pass


def _kind(msg) -> str:
    return FLOAT if msg.param_type == mavutil.mavlink.MAV_PARAM_TYPE_REAL32 else INT


def param_value(msg) -> float:
    """A PARAM_VALUE's value: integers are encoded bytewise, as PX4 (and this autopilot) send them."""
    return decode(msg.param_value, _kind(msg))


def _recv_datagram_msg(conn):
    """mavudp.recv_msg, with each datagram parsed on its own: pymavlink parses UDP as one stream, so a
    datagram holding a cut frame would swallow the start of the next datagram's frames. A frame never
    spans datagrams, so what is left unparsed when the next one arrives is dropped (and counted)."""
    conn.pre_message()
    m = conn.mav.parse_char(b"")  # a frame the last datagram still holds whole
    if m is None:
        s = conn.recv()
        if not s:
            return None
        if conn.first_byte:
            conn.auto_mavlink_version(s)
        mav = conn.mav
        if mav.buf_len():
            mav.total_receive_errors += 1
        mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, mavutil.mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        m = mav.parse_char(s)
    if m is not None:
        conn.post_message(m)
    return m


class GroundStation:
    """`signing_key`: a key file (autopilot/mavlink/signing.py): everything sent is signed, and only
    validly signed messages (and PX4's unsigned allowlist) are taken."""

    def __init__(self, connect: str, alive=lambda: True, out=sys.stdout, signing_key: str | None = None):
        stored = None
        if signing_key is not None:
            try:
                stored = load_key(signing_key)
            except SigningKeyError as exc:
                raise GcsError(str(exc)) from None
            if stored is None:
                raise GcsError(f"signing key {signing_key}: all zero, which means signing off")
        try:
            self.conn = mavutil.mavlink_connection(connect, source_system=255, source_component=190)
        except Exception as exc:
            raise GcsError(f"cannot open {connect}: {exc}") from None
        if isinstance(self.conn, mavutil.mavudp):
            self.conn.recv_msg = functools.partial(_recv_datagram_msg, self.conn)
        if stored is not None:
            self.conn.setup_signing(stored[0], sign_outgoing=True,
                                    allow_unsigned_callback=lambda _mav, msg_id: msg_id in ALLOWED_UNSIGNED)
        self.connect = connect
        self.alive = alive
        self.out = out

    @property
    def signing(self) -> bool:
        return self.conn.mav.signing.secret_key is not None

    @property
    def dropped(self) -> int:
        """Received frames dropped: damaged, or (with a key) unsigned or with a bad signature or timestamp."""
        return self.conn.mav.total_receive_errors

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def recv(self, types=None, timeout: float = 0.5):
        if not self.alive():
            raise GcsError("a child process (simulator or autopilot) exited")
        return self.conn.recv_match(type=types, blocking=True, timeout=timeout)

    def wait_heartbeat(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        unsigned = False
        while time.monotonic() < deadline:
            msg = self.recv("HEARTBEAT")
            if msg is not None and msg.get_srcComponent() == 1:
                if self.signing and not msg.get_signed():  # signing lets unsigned heartbeats through (PX4's allowlist)
                    unsigned = True
                    continue
                self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), 1
                return
        if unsigned:
            raise GcsError(f"only unsigned heartbeats on {self.connect} within {timeout_s:.0f} s: give the "
                           "autopilot the same key (quadpilot autopilot --signing-key FILE)")
        raise GcsError(f"no heartbeat from an autopilot on {self.connect} within {timeout_s:.0f} s")

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._acknowledged(command, lambda attempt: self.conn.mav.command_long_send(
            self.conn.target_system, self.conn.target_component, command, attempt, *p), timeout_s)

    def command_int(self, command: int, frame: int, *params: float, x: int = 0, y: int = 0, z: float = 0.0,
                    timeout_s: float = 5.0) -> None:
        """COMMAND_INT (positions as degrees * 1e7), answered as `command`."""
        p = list(params) + [0.0] * (4 - len(params))
        self._acknowledged(command, lambda _attempt: self.conn.mav.command_int_send(
            self.conn.target_system, self.conn.target_component, frame, command, 0, 0, *p, x, y, z), timeout_s)

    def _acknowledged(self, command: int, send, timeout_s: float) -> None:
        """send(attempt) up to three times until the COMMAND_ACK for `command`; GcsError if refused or unanswered."""
        for attempt in range(3):
            send(attempt)
            deadline = time.monotonic() + timeout_s / 3
            while time.monotonic() < deadline:
                msg = self.recv("COMMAND_ACK", timeout=0.2)
                if msg is None or msg.command != command:
                    continue
                if msg.result != 0:
                    # The autopilot says why in a STATUSTEXT that follows the ACK.
                    why = self._statustext_about(("denied", "refused", "not supported", "rejected",
                                                  "does not exist"), 1.0)
                    raise GcsError(f"{_command_name(command)} refused: {_result_name(msg.result)}"
                                   + (f" ({why})" if why else ""))
                return
        raise GcsError(f"no COMMAND_ACK for {_command_name(command)} within {timeout_s:.0f} s")

    def wait_arrival(self, lat: float, lon: float, rel_alt: float, radius_m: float, timeout_s: float) -> None:
        """Until GLOBAL_POSITION_INT is within radius_m of the point (alt above home)."""
        deadline = time.monotonic() + timeout_s
        cos_lat = math.cos(math.radians(lat))
        while time.monotonic() < deadline:
            msg = self.recv("GLOBAL_POSITION_INT")
            if msg is None:
                continue
            north = (msg.lat * 1e-7 - lat) * 111_320.0
            east = (msg.lon * 1e-7 - lon) * 111_320.0 * cos_lat
            if math.sqrt(north ** 2 + east ** 2 + (msg.relative_alt * 1e-3 - rel_alt) ** 2) < radius_m:
                return
        raise GcsError(f"not within {radius_m:g} m of the target after {timeout_s:.0f} s")

    def local_position(self, timeout_s: float = 3.0):
        """(north, east, down) m from LOCAL_POSITION_NED."""
        msg = self.wait_for("LOCAL_POSITION_NED", timeout_s)
        return msg.x, msg.y, msg.z

    def offboard_box(self, size_m: float, timeout_s: float, say=None) -> None:
        """Offboard as a companion computer flies it: stream position setpoints (every SETPOINT_PERIOD_S)
        from where the vehicle is, switch to OFFBOARD, fly a square of `size_m` (north, east, back), then HOLD."""
        north, east, down = self.local_position()
        corners = [(north + size_m, east), (north + size_m, east + size_m), (north, east + size_m), (north, east)]
        mask = OFFBOARD_POSITION_MASK
        target = (north, east)

        def stream_until(done, seconds):
            deadline = time.monotonic() + seconds
            next_send = 0.0
            while (now := time.monotonic()) < deadline:
                if now >= next_send:
                    self.conn.mav.set_position_target_local_ned_send(
                        0, self.conn.target_system, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, mask,
                        target[0], target[1], down, 0, 0, 0, 0, 0, 0, 0, 0)
                    next_send = now + SETPOINT_PERIOD_S
                msg = self.recv("LOCAL_POSITION_NED", timeout=max(0.0, next_send - time.monotonic()))
                if msg is not None and done(msg):
                    return True
            return False
        stream_until(lambda m: False, 1.0)  # PX4 wants the stream before the mode
        self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD_MAIN_MODE, 0)
        for target in corners:
            if not stream_until(lambda m: math.hypot(m.x - target[0], m.y - target[1]) < 0.2, timeout_s):
                raise GcsError(f"offboard: corner {target} not reached within {timeout_s:.0f} s")
            (say or self.say)(f"offboard: corner north {target[0]:.1f} east {target[1]:.1f} reached")
        self.set_mode("hold")

    def set_mode(self, name: str) -> None:
        sub = MODES.get(name.lower())
        if sub is None:
            raise GcsError(f"unknown mode {name!r}; choose from {', '.join(sorted(MODES))}")
        self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, 4, sub)

    def wait_armable(self, timeout_s: float) -> None:
        """Until SYS_STATUS reports the pre-arm checks healthy (the estimator has converged)."""
        prearm = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv("SYS_STATUS")
            if msg is None or msg.get_srcComponent() != 1:
                continue
            if not msg.onboard_control_sensors_present & prearm or msg.onboard_control_sensors_health & prearm:
                return  # checks passed, or an autopilot that does not report them
        raise GcsError(f"the vehicle is not ready to arm after {timeout_s:.0f} s (pre-arm checks failing)")

    # -- missions --
    def upload(self, items) -> None:
        def progress(sent, total):
            if sent == total or sent % 10 == 0:
                self.say(f"upload: {sent}/{total} items")
        try:
            upload_mission(self.conn, items, timeout=5.0, progress=progress)
        except MissionTransferError as exc:
            raise GcsError(f"mission upload failed: {exc}") from None

    def download(self):
        try:
            return download_mission(self.conn, timeout=5.0)
        except MissionTransferError as exc:
            raise GcsError(f"mission download failed: {exc}") from None

    def clear(self) -> None:
        try:
            clear_mission(self.conn, timeout=5.0)
        except MissionTransferError as exc:
            raise GcsError(f"mission clear failed: {exc}") from None

    def home(self, timeout_s: float = 5.0):
        """(lat deg, lon deg, alt m AMSL) from HOME_POSITION."""
        self.conn.mav.command_long_send(self.conn.target_system, 1, 410, 0, 0, 0, 0, 0, 0, 0, 0)
        msg = self.wait_for("HOME_POSITION", timeout_s)
        return msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3

    def fly_mission(self, items, timeout_s: float = 600.0) -> None:
        """Upload, arm, start, follow progress until landed and disarmed; land if the mission does not."""
        self.wait_heartbeat(120.0)  # the first run compiles the solver
        self.upload(items)
        self.say(f"mission: {len(items)} items uploaded")
        self.wait_for("GLOBAL_POSITION_INT", 10.0)
        self.wait_armable(60.0)
        self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.command(mavutil.mavlink.MAV_CMD_MISSION_START, 0, len(items) - 1)
        self.say("mission: armed and started")
        self.follow(len(items), timeout_s, land_when_complete=True)

    def follow(self, total: int, timeout_s: float, land_when_complete: bool = False) -> None:
        """Print progress until the vehicle has flown, landed and disarmed."""
        deadline = time.monotonic() + timeout_s
        last_telemetry = time.monotonic()
        in_air = False
        armed = True
        landed_state = None
        landing = False
        while True:
            now = time.monotonic()
            if now > deadline:
                raise GcsError(f"mission not finished after {timeout_s:.0f} s of wall time")
            if now - last_telemetry > STALL_TIMEOUT_S:
                raise GcsError(f"no telemetry for {STALL_TIMEOUT_S:.0f} s")
            msg = self.recv(["HEARTBEAT", "EXTENDED_SYS_STATE", "MISSION_ITEM_REACHED", "STATUSTEXT",
                             "MISSION_CURRENT"])
            if msg is None:
                continue
            last_telemetry = now
            kind = msg.get_type()
            if kind == "MISSION_ITEM_REACHED":
                self.say(f"mission: item {msg.seq + 1}/{total} reached")
            elif kind == "STATUSTEXT":
                self.say(f"autopilot: {msg.text}")
            elif kind == "EXTENDED_SYS_STATE":
                landed_state = msg.landed_state
                in_air = in_air or landed_state != mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and (msg.get_signed() or not self.signing):
                # signing passes unsigned heartbeats (PX4's allowlist): with a key, the autopilot's are signed
                armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif (kind == "MISSION_CURRENT" and land_when_complete and not landing and in_air and armed
                  and getattr(msg, "mission_state", 0) == mavutil.mavlink.MISSION_STATE_COMPLETE):
                self.say("mission: complete, landing")
                self.command(mavutil.mavlink.MAV_CMD_NAV_LAND)
                landing = True
            if in_air and not armed and landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND:
                self.say("mission: landed and disarmed")
                return

    # -- parameters --
    def param_get(self, name: str, timeout_s: float = 3.0):
        for _ in range(3):
            self.conn.mav.param_request_read_send(self.conn.target_system, 1, name.encode(), -1)
            msg = self._param_value(name, timeout_s / 3)
            if msg is not None:
                return msg
        raise GcsError(f"no parameter {name} (no PARAM_VALUE within {timeout_s:.0f} s)")

    def param_set(self, name: str, value: float, timeout_s: float = 3.0):
        current = self.param_get(name, timeout_s)
        for _ in range(3):
            self.conn.mav.param_set_send(self.conn.target_system, 1, name.encode(),
                                         encode(value, _kind(current)), current.param_type)
            msg = self._param_value(name, timeout_s / 3)
            if msg is None:
                continue
            if not math.isclose(param_value(msg), float(value), rel_tol=1e-6, abs_tol=1e-9):
                why = self._statustext_about(name, 1.0)  # the autopilot says why just after
                raise GcsError(f"{name} stays {param_value(msg):g}: the autopilot refused {value:g}"
                               + (f" ({why})" if why else ""))
            return msg
        raise GcsError(f"no PARAM_VALUE for {name} after PARAM_SET within {timeout_s:.0f} s")

    def param_list(self, timeout_s: float = 5.0) -> list:
        values: dict[int, object] = {}
        count = None
        self.conn.mav.param_request_list_send(self.conn.target_system, 1)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (count is None or len(values) < count):
            msg = self.recv("PARAM_VALUE", timeout=0.3)
            if msg is None:
                if count is not None:  # re-request what the list lost (UDP)
                    for i in set(range(count)) - set(values):
                        self.conn.mav.param_request_read_send(self.conn.target_system, 1, b"", i)
                continue
            count = msg.param_count
            values[msg.param_index] = msg
        if count is None or len(values) < count:
            raise GcsError(f"parameter list incomplete: {len(values)}/{count or '?'} within {timeout_s:.0f} s")
        return [values[i] for i in sorted(values)]

    def _statustext_about(self, words, timeout_s: float) -> str:
        """The first STATUSTEXT within `timeout_s` that contains one of `words` (any case), or ""."""
        words = (words,) if isinstance(words, str) else words
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv("STATUSTEXT", timeout=0.1)
            if msg is not None and any(w.lower() in msg.text.lower() for w in words):
                return msg.text
        return ""

    def _param_value(self, name: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv("PARAM_VALUE", timeout=0.2)
            if msg is not None and msg.param_id == name:
                return msg
        return None

    # -- status --
    def status(self, listen_s: float = 2.5) -> dict:
        """The latest of each status message heard within `listen_s` seconds."""
        wanted = ["HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS", "BATTERY_STATUS", "MISSION_CURRENT",
                  "EXTENDED_SYS_STATE"]
        seen: dict[str, object] = {}
        deadline = time.monotonic() + listen_s
        while time.monotonic() < deadline and len(seen) < len(wanted):
            msg = self.recv(wanted, timeout=0.2)
            if msg is not None and msg.get_srcComponent() == 1:
                seen[msg.get_type()] = msg
        return seen

    def wait_for(self, kind: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(kind)
            if msg is not None:
                return msg
        raise GcsError(f"no {kind} from the autopilot within {timeout_s:.0f} s")


def _or_nan(value):
    return math.nan if value is None else value


def _command_name(command: int) -> str:
    entry = mavutil.mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"command {command}"


def _result_name(result: int) -> str:
    """A COMMAND_ACK's result as PX4's consoles say it: DENIED, TEMPORARILY_REJECTED, ..."""
    entry = mavutil.mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(result)


def format_status(seen: dict) -> str:
    lines = []
    hb = seen.get("HEARTBEAT")
    if hb is not None:
        armed = bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) if hb.autopilot == 12 else hb.custom_mode
        lines.append(f"mode       {mode}   {'ARMED' if armed else 'disarmed'}")
    ext = seen.get("EXTENDED_SYS_STATE")
    if ext is not None:
        landed = {1: "on ground", 2: "in air", 3: "taking off", 4: "landing"}.get(ext.landed_state, "unknown")
        lines.append(f"landed     {landed}")
    pos = seen.get("GLOBAL_POSITION_INT")
    if pos is not None:
        lines.append(f"position   {pos.lat * 1e-7:.7f} {pos.lon * 1e-7:.7f}  {pos.relative_alt * 1e-3:.2f} m "
                     f"above home  ({pos.alt * 1e-3:.1f} m AMSL)")
    bat = seen.get("BATTERY_STATUS")
    sys_status = seen.get("SYS_STATUS")
    if bat is not None:
        lines.append(f"battery    {bat.battery_remaining} %  {bat.voltages[0] * BATTERY_CELLS_MV:.2f} V  "
                     f"energy used {bat.energy_consumed * 100:.0f} J")
    elif sys_status is not None:
        lines.append(f"battery    {sys_status.battery_remaining} %  {sys_status.voltage_battery / 1000:.2f} V")
    mc = seen.get("MISSION_CURRENT")
    if mc is not None:
        state = {1: "no mission", 2: "not started", 3: "active", 4: "paused", 5: "complete"}.get(
            getattr(mc, "mission_state", 0), "unknown")
        lines.append(f"mission    item {mc.seq + 1 if mc.total else 0}/{mc.total}  {state}")
    return "\n".join(lines)


BATTERY_CELLS_MV = 4 / 1000  # BATTERY_STATUS.voltages[0] is one of 4 equal cells, in mV


# -- the `quadpilot gcs` commands ---------------------------------------------------------------

def _station(connect: str, signing_key: str | None) -> GroundStation:
    station = GroundStation(connect, signing_key=signing_key)
    station.wait_heartbeat(10.0)
    return station


def run(args) -> int:
    """Dispatch `quadpilot gcs <command>`; returns the exit code."""
    from sitl.ground.mission_file import MissionFileError, load_mission, save_plan

    name = f"quadpilot gcs {args.gcs_command}"
    try:
        mission = None
        if args.gcs_command in ("upload", "fly"):
            try:
                mission = load_mission(args.mission)
            except MissionFileError as exc:
                print(f"{name}: {exc}", file=sys.stderr)
                return 2
        if args.gcs_command == "mode" and args.mode.lower() not in MODES:
            print(f"{name}: unknown mode {args.mode!r}; choose from {', '.join(sorted(MODES))}", file=sys.stderr)
            return 2
        key = getattr(args, "signing_key", None)
        try:
            if key is not None:
                load_key(key)
        except SigningKeyError as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            return 2
        station = _station(args.connect, key)
        cmd = args.gcs_command
        if cmd == "upload":
            station.upload(mission.items)
            print(f"uploaded {len(mission.items)} items from {args.mission}")
        elif cmd == "download":
            items = station.download()
            save_plan(args.output, items, station.home())
            print(f"downloaded {len(items)} items to {args.output}")
        elif cmd == "clear":
            station.clear()
            print("mission cleared")
        elif cmd == "fly":
            station.upload(mission.items)
            station.say(f"mission: {len(mission.items)} items uploaded")
            station.wait_armable(60.0)
            station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            station.command(mavutil.mavlink.MAV_CMD_MISSION_START, 0, len(mission.items) - 1)
            station.say("mission: armed and started")
            station.follow(len(mission.items), args.timeout, land_when_complete=True)
        elif cmd == "status":
            seen = station.status()
            print(format_status(seen))
        elif cmd == "arm":
            station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            print("armed")
        elif cmd == "disarm":
            station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM_MAGIC if args.force else 0)
            print("disarmed")
        elif cmd == "takeoff":
            station.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, math.nan if args.altitude is None
                            else args.altitude)
            print("taking off")
        elif cmd == "mode":
            station.set_mode(args.mode)
            print(f"mode {args.mode.upper()}")
        elif cmd == "land":
            station.command(mavutil.mavlink.MAV_CMD_NAV_LAND)
            print("landing")
        elif cmd == "rtl":
            station.command(mavutil.mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
            print("returning to launch")
        elif cmd == "goto":
            station.command_int(mavutil.mavlink.MAV_CMD_DO_REPOSITION,
                                mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _or_nan(args.speed),
                                mavutil.mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, _or_nan(args.yaw),
                                x=round(args.lat * 1e7), y=round(args.lon * 1e7), z=args.alt)
            print(f"going to {args.lat:.7f}, {args.lon:.7f} at {args.alt:g} m", flush=True)
            if args.timeout > 0:
                station.wait_arrival(args.lat, args.lon, args.alt, 0.3, args.timeout)
                print("arrived: holding")
        elif cmd == "orbit":
            here = args.lat is None or args.lon is None
            amsl = math.nan if args.alt is None else station.home()[2] + args.alt  # PX4 reads DO_ORBIT's as AMSL
            station.command_int(mavutil.mavlink.MAV_CMD_DO_ORBIT, mavutil.mavlink.MAV_FRAME_GLOBAL_INT,
                                args.radius, args.speed, 0, _or_nan(args.turns),
                                x=0 if here else round(args.lat * 1e7), y=0 if here else round(args.lon * 1e7),
                                z=amsl)
            print(f"orbiting, radius {args.radius:g} m at {args.speed:g} m/s")
        elif cmd == "offboard":
            station.offboard_box(args.size, args.timeout)
            print("offboard box flown: holding")
        elif cmd == "param":
            if args.param_command == "get":
                msg = station.param_get(args.name)
                print(f"{msg.param_id} = {param_value(msg):g}")
            elif args.param_command == "set":
                msg = station.param_set(args.name, args.value)
                print(f"{msg.param_id} = {param_value(msg):g}")
            else:
                for msg in station.param_list():
                    print(f"{msg.param_id:<16} {param_value(msg):g}")
        return 0
    except GcsError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


def upload_file(connect: str, mission_path: str) -> int:
    """`quadpilot gcs upload` (kept for scripts that call it directly)."""
    from types import SimpleNamespace
    return run(SimpleNamespace(gcs_command="upload", mission=mission_path, connect=connect))
