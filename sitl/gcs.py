"""`quadpilot gcs ...` and the ground station inside `quadpilot fly`: pymavlink against any autopilot
that speaks the PX4 dialect of MAVLink (ours, or PX4 SITL itself)."""

from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from autopilot.mavlink.mission_client import MissionTransferError, upload_mission  # noqa: E402

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_MISSION_START = 300
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                    5: "IN_PROGRESS", 6: "CANCELLED"}
LANDED_ON_GROUND = 1
STALL_TIMEOUT_S = 30.0  # no telemetry this long: the autopilot or the simulator is gone


class GcsError(RuntimeError):
    pass


class GroundStation:
    def __init__(self, connect: str, alive=lambda: True, out=sys.stdout):
        try:
            self.conn = mavutil.mavlink_connection(connect, source_system=255, source_component=190)
        except Exception as exc:
            raise GcsError(f"cannot open {connect}: {exc}") from None
        self.connect = connect
        self.alive = alive
        self.out = out

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def recv(self, types=None, timeout: float = 0.5):
        if not self.alive():
            raise GcsError("a child process (simulator or autopilot) exited")
        return self.conn.recv_match(type=types, blocking=True, timeout=timeout)

    def wait_heartbeat(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv("HEARTBEAT")
            if msg is not None and msg.get_srcComponent() == 1:
                self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), 1
                return
        raise GcsError(f"no heartbeat from an autopilot on {self.connect} within {timeout_s:.0f} s")

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(3):
            self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                            command, attempt, *p)
            deadline = time.monotonic() + timeout_s / 3
            while time.monotonic() < deadline:
                ack = self.recv("COMMAND_ACK", timeout=0.2)
                if ack is not None and ack.command == command:
                    if ack.result != 0:
                        raise GcsError(f"command {command} refused: "
                                       f"{MAV_RESULT_NAMES.get(ack.result, ack.result)}")
                    return
        raise GcsError(f"no COMMAND_ACK for command {command} within {timeout_s:.0f} s")

    def upload(self, items) -> None:
        def progress(sent, total):
            if sent == total or sent % 10 == 0:
                self.say(f"upload: {sent}/{total} items")
        try:
            upload_mission(self.conn, items, timeout=5.0, progress=progress)
        except MissionTransferError as exc:
            raise GcsError(f"mission upload failed: {exc}") from None

    def fly_mission(self, items, timeout_s: float = 600.0) -> None:
        """Upload, arm, start, follow progress until landed and disarmed."""
        self.wait_heartbeat(120.0)  # the first run compiles the solver
        self.upload(items)
        self.say(f"mission: {len(items)} items uploaded")
        self.wait_for("GLOBAL_POSITION_INT", 10.0)
        self.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.command(MAV_CMD_MISSION_START, 0, len(items) - 1)
        self.say("mission: armed and started")
        deadline = time.monotonic() + timeout_s
        last_telemetry = time.monotonic()
        in_air = False
        armed = True
        landed_state = None
        while True:
            now = time.monotonic()
            if now > deadline:
                raise GcsError(f"mission not finished after {timeout_s:.0f} s of wall time")
            if now - last_telemetry > STALL_TIMEOUT_S:
                raise GcsError(f"no telemetry for {STALL_TIMEOUT_S:.0f} s")
            msg = self.recv(["HEARTBEAT", "EXTENDED_SYS_STATE", "MISSION_ITEM_REACHED", "STATUSTEXT"])
            if msg is None:
                continue
            last_telemetry = now
            kind = msg.get_type()
            if kind == "MISSION_ITEM_REACHED":
                self.say(f"mission: item {msg.seq + 1}/{len(items)} reached")
            elif kind == "STATUSTEXT":
                self.say(f"autopilot: {msg.text}")
            elif kind == "EXTENDED_SYS_STATE":
                landed_state = msg.landed_state
                in_air = in_air or landed_state != LANDED_ON_GROUND
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if in_air and not armed and landed_state == LANDED_ON_GROUND:
                self.say("mission: landed and disarmed")
                return

    def wait_for(self, kind: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(kind)
            if msg is not None:
                return msg
        raise GcsError(f"no {kind} from the autopilot within {timeout_s:.0f} s")


def upload_file(connect: str, mission_path: str) -> int:
    from sitl.mission_file import MissionFileError, load_mission

    try:
        mission = load_mission(mission_path)
    except MissionFileError as exc:
        print(f"quadpilot gcs upload: {exc}", file=sys.stderr)
        return 2
    try:
        station = GroundStation(connect)
        station.wait_heartbeat(10.0)
        station.upload(mission.items)
    except GcsError as exc:
        print(f"quadpilot gcs upload: {exc}", file=sys.stderr)
        return 1
    print(f"uploaded {len(mission.items)} items from {mission_path}")
    return 0
