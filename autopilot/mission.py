"""The mission as the autopilot stores it: MAVLink mission items, checked once when they arrive.

Items mirror MISSION_ITEM_INT (lat/lon as degrees x 1e7 integers, so that a mission downloads exactly
as it was uploaded). This module knows the MAVLink numbers but not the wire: the link modules turn
messages into `MissionItem`s and the navigator turns items into a reference trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

# The mission's MAVLink vocabulary (MAV_CMD, MAV_FRAME, MAV_MISSION_RESULT) under the short names
# the navigator, the commander and the mission tools use. The values are pymavlink's: its dialect
# module is data, and naming them here once keeps that vocabulary (not the wire) out of those modules.
NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME
NAV_RETURN_TO_LAUNCH = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
NAV_LAND = mavlink.MAV_CMD_NAV_LAND
NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
DO_JUMP = mavlink.MAV_CMD_DO_JUMP
DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
NAV_LOITER_UNLIM = mavlink.MAV_CMD_NAV_LOITER_UNLIM
NAV_LOITER_TURNS = mavlink.MAV_CMD_NAV_LOITER_TURNS
NAV_LOITER_TO_ALT = mavlink.MAV_CMD_NAV_LOITER_TO_ALT
NAV_DELAY = mavlink.MAV_CMD_NAV_DELAY
CONDITION_DELAY = mavlink.MAV_CMD_CONDITION_DELAY
CONDITION_YAW = mavlink.MAV_CMD_CONDITION_YAW
DO_SET_ROI_LOCATION = mavlink.MAV_CMD_DO_SET_ROI_LOCATION
DO_SET_ROI_NONE = mavlink.MAV_CMD_DO_SET_ROI_NONE
DO_LAND_START = mavlink.MAV_CMD_DO_LAND_START
# Camera and gimbal items: accepted and logged when reached, as PX4 SITL without a camera does.
CAMERA_COMMANDS = tuple(getattr(mavlink, f"MAV_CMD_{name}") for name in (
    "DO_DIGICAM_CONFIGURE", "DO_DIGICAM_CONTROL", "DO_SET_CAM_TRIGG_DIST", "DO_SET_CAM_TRIGG_INTERVAL",
    "DO_CONTROL_VIDEO", "IMAGE_START_CAPTURE", "IMAGE_STOP_CAPTURE", "VIDEO_START_CAPTURE", "VIDEO_STOP_CAPTURE",
    "SET_CAMERA_MODE", "SET_CAMERA_ZOOM", "SET_CAMERA_FOCUS", "DO_MOUNT_CONFIGURE", "DO_MOUNT_CONTROL",
    "DO_GIMBAL_MANAGER_PITCHYAW", "DO_GIMBAL_MANAGER_CONFIGURE"))

FRAME_GLOBAL = mavlink.MAV_FRAME_GLOBAL
FRAME_MISSION = mavlink.MAV_FRAME_MISSION
FRAME_GLOBAL_RELATIVE_ALT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
FRAME_GLOBAL_INT = mavlink.MAV_FRAME_GLOBAL_INT
FRAME_GLOBAL_RELATIVE_ALT_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
GLOBAL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)

ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
ERROR = mavlink.MAV_MISSION_ERROR
UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
INVALID = mavlink.MAV_MISSION_INVALID
INVALID_PARAM1 = mavlink.MAV_MISSION_INVALID_PARAM1
INVALID_PARAM2 = mavlink.MAV_MISSION_INVALID_PARAM2
INVALID_PARAM5_X = mavlink.MAV_MISSION_INVALID_PARAM5_X
INVALID_PARAM6_Y = mavlink.MAV_MISSION_INVALID_PARAM6_Y
INVALID_PARAM7 = mavlink.MAV_MISSION_INVALID_PARAM7
INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
DENIED = mavlink.MAV_MISSION_DENIED
OPERATION_CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED

# The commands this autopilot flies (those with a position first). The navigator has one handler
# for each (navigator.HANDLERS; tests/test_navigator.py checks the two agree).
NAV_COMMANDS = (NAV_WAYPOINT, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_LOITER_UNLIM,
                NAV_LOITER_TURNS, NAV_LOITER_TO_ALT)
TIMED_COMMANDS = (NAV_DELAY, CONDITION_DELAY, CONDITION_YAW)  # no position: they take time where the vehicle is
SUPPORTED_COMMANDS = NAV_COMMANDS + TIMED_COMMANDS + (DO_CHANGE_SPEED, DO_JUMP, DO_SET_ROI_LOCATION,
                                                      DO_SET_ROI_NONE, DO_LAND_START) + CAMERA_COMMANDS
MAX_ITEMS = 500
MAX_JUMP_REPEAT = 100  # DO_JUMP repeats are unrolled into the plan when it is built: keep that bounded
JUMP_FOREVER = -1  # PX4's "repeat forever"
MAX_LOITER_TURNS = 100


def command_name(command: int) -> str:
    """MAV_CMD_IMAGE_START_CAPTURE -> "IMAGE_START_CAPTURE" (the number if pymavlink does not know it)."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else str(command)


@dataclass(frozen=True)
class MissionItem:
    seq: int
    frame: int
    command: int
    param1: float = math.nan
    param2: float = math.nan
    param3: float = math.nan
    param4: float = math.nan
    x: int = 0  # latitude, degrees * 1e7 (or param5 for frame MISSION)
    y: int = 0  # longitude, degrees * 1e7 (or param6)
    z: float = 0.0  # altitude, m (AMSL or relative to home by frame), or param7
    autocontinue: int = 1
    current: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7


class MissionError(ValueError):
    """A mission that cannot be flown: `result` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, result: int, seq: int, reason: str):
        super().__init__(f"item {seq}: {reason}")
        self.result, self.seq, self.reason = result, seq, reason


def check_item(item: MissionItem) -> None:
    """Raise MissionError if this autopilot cannot fly `item`."""
    if item.command not in SUPPORTED_COMMANDS:
        raise MissionError(UNSUPPORTED, item.seq, f"command {item.command} is not supported")
    if item.command == DO_CHANGE_SPEED:
        if not (math.isfinite(item.param2) and item.param2 > 0):
            raise MissionError(INVALID_PARAM2, item.seq, "DO_CHANGE_SPEED needs a speed > 0 in param2")
        return
    if item.command == DO_JUMP:
        if not (math.isfinite(item.param1) and item.param1 >= 0 and item.param1 == int(item.param1)):
            raise MissionError(INVALID_PARAM1, item.seq, "DO_JUMP needs a target seq >= 0 in param1")
        if not (math.isfinite(item.param2) and JUMP_FOREVER <= item.param2 <= MAX_JUMP_REPEAT
                and item.param2 == int(item.param2)):
            raise MissionError(INVALID_PARAM2, item.seq,
                               f"DO_JUMP repeat count must be a whole number -1 (forever)..{MAX_JUMP_REPEAT}")
        return
    if item.command in (NAV_DELAY, CONDITION_DELAY):
        if not (math.isfinite(item.param1) and item.param1 >= 0):
            raise MissionError(INVALID_PARAM1, item.seq, "the delay needs seconds >= 0 in param1 "
                               "(time-of-day delays are not supported)")
        return
    if item.command == CONDITION_YAW:
        if not math.isfinite(item.param1):
            raise MissionError(INVALID_PARAM1, item.seq, "CONDITION_YAW needs an angle in param1")
        return
    if item.command in (NAV_RETURN_TO_LAUNCH, DO_SET_ROI_NONE, DO_LAND_START) + CAMERA_COMMANDS:
        return
    if item.command == NAV_LOITER_TURNS and not (math.isfinite(item.param1)
                                                 and 0 <= item.param1 <= MAX_LOITER_TURNS):
        raise MissionError(INVALID_PARAM1, item.seq, f"NAV_LOITER_TURNS needs 0..{MAX_LOITER_TURNS} turns")
    if item.frame not in GLOBAL_FRAMES + RELATIVE_FRAMES:
        raise MissionError(UNSUPPORTED_FRAME, item.seq, f"frame {item.frame} is not a global frame")
    if item.command in (NAV_WAYPOINT, NAV_LAND, DO_SET_ROI_LOCATION) or (item.x, item.y) != (0, 0):
        if not -900_000_000 <= item.x <= 900_000_000:
            raise MissionError(INVALID_PARAM5_X, item.seq, "latitude out of range")
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            raise MissionError(INVALID_PARAM6_Y, item.seq, "longitude out of range")
    if not math.isfinite(item.z):
        raise MissionError(INVALID_PARAM7, item.seq, "altitude is not a number")
    if item.command in (NAV_WAYPOINT, NAV_LOITER_TIME) and math.isfinite(item.param1) and item.param1 < 0:
        raise MissionError(INVALID_PARAM1, item.seq, "hold time must be >= 0")
    if item.command == NAV_LOITER_TIME and not math.isfinite(item.param1):
        raise MissionError(INVALID_PARAM1, item.seq, "NAV_LOITER_TIME needs a time in param1")
    if item.command == NAV_WAYPOINT and math.isfinite(item.param2) and item.param2 < 0:
        raise MissionError(INVALID_PARAM2, item.seq, "acceptance radius must be >= 0")


def check_mission(items: list[MissionItem]) -> None:
    """Raise MissionError for the first item that cannot be flown, or for a bad sequence."""
    if len(items) > MAX_ITEMS:
        raise MissionError(NO_SPACE, len(items), f"more than {MAX_ITEMS} items")
    for i, item in enumerate(items):
        if item.seq != i:
            raise MissionError(INVALID_SEQUENCE, item.seq, f"expected seq {i}")
        check_item(item)
        if item.command == DO_JUMP and not (int(item.param1) < len(items) and int(item.param1) != i):
            raise MissionError(INVALID_PARAM1, item.seq, f"DO_JUMP target {int(item.param1)} is not "
                               f"another item of this mission (0..{len(items) - 1})")
