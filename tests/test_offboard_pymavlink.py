"""pymavlink (our `quadpilot gcs` ground station class) against `quadpilot sitl --speed 1`: every
message the telemetry builds on REQUEST_MESSAGE, then offboard as a companion computer flies it:
OFFBOARD refused without a stream, a position setpoint stream, a bad setpoint refused (the vehicle
keeps the last good one), and the stream lost: COM_OBL_RC_ACT (land) after COM_OF_LOSS_T. Positions
and times are read back from the MCAP log.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from autopilot.logging.reader import read_log
from autopilot.mavlink.ports import ports
from autopilot.mavlink.telemetry import MESSAGE_IDS
from sitl.ground.station import OFFBOARD_MAIN_MODE, OFFBOARD_POSITION_MASK, GcsError, GroundStation, mavutil
from sitl_process import against_sitl

pytestmark = pytest.mark.sitl
mav = mavutil.mavlink
TARGET_NED = (1.0, 0.5, -2.0)
LAND = 4  # COM_OBL_RC_ACT


def setpoint(station, ned, x=None):
    station.conn.mav.set_position_target_local_ned_send(
        0, station.conn.target_system, 1, mav.MAV_FRAME_LOCAL_NED, OFFBOARD_POSITION_MASK,
        ned[0] if x is None else x, ned[1], ned[2], 0, 0, 0, 0, 0, 0, 0, 0)


def stream(station, ned, seconds, until=None, modes=None):
    """Setpoints at ~10 Hz for `seconds` or until until(LOCAL_POSITION_NED); the autopilot's modes meanwhile
    go into `modes` (its 1 Hz heartbeats: the 1 s between the stream's end and the loss failsafe may hold none)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        setpoint(station, ned)
        msg = station.recv(["LOCAL_POSITION_NED", "HEARTBEAT"], timeout=0.1)
        if msg is None:
            continue
        if msg.get_type() == "HEARTBEAT":
            if modes is not None and msg.get_srcComponent() == 1:
                modes.add(msg.custom_mode)
        elif until is not None and until(msg):
            return True
    return False


def fly(port: int) -> dict:
    station = GroundStation(f"udpin:127.0.0.1:{port}")
    station.wait_heartbeat(120)
    station.wait_armable(60)
    station.param_set("COM_OBL_RC_ACT", LAND)
    with pytest.raises(GcsError, match="DENIED"):  # no stream yet
        station.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD_MAIN_MODE, 0)
    station.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    station.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0)
    deadline = time.monotonic() + 30
    while station.local_position()[2] > -1.9 and time.monotonic() < deadline:
        pass
    requested = {}
    for name, msg_id in MESSAGE_IDS.items():  # every message the telemetry can build (in flight: setpoints too)
        station.command(512, msg_id)
        requested[name] = station.wait_for(name, 3.0) is not None
    stream(station, TARGET_NED, 1.0)
    station.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD_MAIN_MODE, 0)
    streamed = set()
    assert stream(station, TARGET_NED, 20, lambda m: math.dist((m.x, m.y, m.z), TARGET_NED) < 0.1, streamed)
    setpoint(station, TARGET_NED, x=math.nan)  # NaN where the mask says used: refused
    refusal = station._statustext_about("not a number", 2.0)
    stream(station, TARGET_NED, 2.0, modes=streamed)
    # silence: after COM_OF_LOSS_T the vehicle lands
    deadline, modes = time.monotonic() + 30, set()
    while time.monotonic() < deadline:
        hb = station.recv("HEARTBEAT", timeout=0.5)
        if hb is not None and hb.get_srcComponent() == 1:
            modes.add(hb.custom_mode)
            if not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                break
    return {"requested": requested, "refusal": refusal, "streamed": streamed, "modes": modes}


def test_request_message_offboard_stream_bad_setpoint_and_loss_failsafe(tmp_path):
    instance, result = against_sitl(tmp_path, 144, lambda instance: fly(ports(instance).qgc), speed="1")
    assert all(result["requested"].values()), result["requested"]
    assert "x not a number" in result["refusal"]
    assert (6 << 16) in result["streamed"]  # OFFBOARD while the stream lasts
    assert ((6 << 24) | (4 << 16)) in result["modes"]  # LAND once it is lost

    log = read_log(tmp_path / f"sitl-{instance}.mcap", ["/vehicle/truth", "/vehicle/status", "/offboard/setpoint"])
    t, p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
    status_t, modes = log.array("/vehicle/status", "t"), log.array("/vehicle/status", "mode")
    entered = status_t[list(modes).index("OFFBOARD")]
    landing = status_t[list(modes).index("LAND")]
    last_setpoint = log.array("/offboard/setpoint", "t").max()
    target_enu = (TARGET_NED[1], TARGET_NED[0], -TARGET_NED[2])
    flown = (t > entered) & (t < landing)
    assert np.min(np.linalg.norm(p[flown] - target_enu, axis=1)) < 0.05
    assert np.linalg.norm(p[flown][-1] - target_enu) < 0.1  # held the last good setpoint until the loss
    assert landing - last_setpoint == pytest.approx(1.0, abs=0.05)  # COM_OF_LOSS_T's default
    assert p[-1, 2] < 0.1 and np.linalg.norm(p[-1, :2] - target_enu[:2]) < 0.3  # landed there
