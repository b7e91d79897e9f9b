"""The autopilot process's GCS protocols from pymavlink, error paths first (no simulator: no state).

Parameters (list, read, set, refusals, persistence across a restart), SET/GET_MESSAGE_INTERVAL,
commands that must be DENIED or UNSUPPORTED, mission types and items that must be refused with the
result that names the problem, and the small services (PING, FTP NAK, AUTOPILOT_VERSION).
"""

from __future__ import annotations

import contextlib
import math
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from autopilot import mission as m  # noqa: E402
from autopilot.mavlink.ports import ports  # noqa: E402
from autopilot.params import PARAMS  # noqa: E402
from sitl.ground.mission_client import (MissionTransferError, clear_mission, download_mission,  # noqa: E402
                                        upload_mission)
from sitl.launcher import claimed_instance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
mav = mavutil.mavlink
ACCEPTED, DENIED, UNSUPPORTED = 0, 2, 3
REL = m.FRAME_GLOBAL_RELATIVE_ALT_INT


@contextlib.contextmanager
def autopilot_process(params_path: Path, first_instance: int = 50):
    with claimed_instance(first_instance) as instance:
        port = ports(instance).api
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "autopilot", "--instance", str(instance),
                                 "--controller", "nmpc", "--gcs-targets", f"127.0.0.1:{port}",
                                 "--params", str(params_path)],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            hb = conn.wait_heartbeat(timeout=120)
            assert hb is not None, "no heartbeat from the autopilot"
            conn.target_system, conn.target_component = hb.get_srcSystem(), 1
            yield conn
        finally:
            proc.terminate()
            proc.wait(10)
            conn.close()


@pytest.fixture(scope="module")
def params_file(tmp_path_factory):
    return tmp_path_factory.mktemp("params") / "params.json"


@pytest.fixture(scope="module")
def vehicle(params_file):
    with autopilot_process(params_file) as conn:
        yield conn


def recv(conn, kind, timeout=3.0, where=lambda msg: True):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=max(deadline - time.monotonic(), 0.01))
        if msg is not None and where(msg):
            return msg
    return None


def command(conn, cmd, *params, target_component=1, attempts=3):
    """The COMMAND_ACK's result, resending as clients do (handlers are idempotent); None if none came."""
    p = list(params) + [0.0] * (7 - len(params))
    for attempt in range(attempts):
        conn.mav.command_long_send(conn.target_system, target_component, cmd, attempt, *p)
        ack = recv(conn, "COMMAND_ACK", 3.0 if attempts > 1 else 2.0, lambda a: a.command == cmd)
        if ack is not None:
            return ack.result
    return None


# ---- parameters ----------------------------------------------------------------------------------

def test_param_list_is_complete_with_stable_indices(vehicle):
    vehicle.mav.param_request_list_send(vehicle.target_system, 1)
    seen = {}
    while len(seen) < len(PARAMS):
        msg = recv(vehicle, "PARAM_VALUE", 3.0)
        assert msg is not None, f"list stopped at {len(seen)}/{len(PARAMS)}"
        assert msg.param_count == len(PARAMS)
        seen[msg.param_index] = msg.param_id
    assert [seen[i] for i in range(len(PARAMS))] == [p.name for p in PARAMS]
    vehicle.mav.param_request_read_send(vehicle.target_system, 1, b"", 3)  # by index
    msg = recv(vehicle, "PARAM_VALUE", 3.0)
    assert msg.param_id == PARAMS[3].name and msg.param_index == 3


def test_param_set_applies_refuses_with_the_unchanged_value_and_ignores_unknown_names(vehicle):
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"MPC_XY_CRUISE", 1.5, mav.MAV_PARAM_TYPE_REAL32)
    msg = recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "MPC_XY_CRUISE")
    assert msg.param_value == pytest.approx(1.5)
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"MPC_XY_CRUISE", 500.0, mav.MAV_PARAM_TYPE_REAL32)
    msg = recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "MPC_XY_CRUISE")
    assert msg.param_value == pytest.approx(1.5)  # refused: the value it still has
    text = recv(vehicle, "STATUSTEXT", 3.0, lambda t: "MPC_XY_CRUISE" in t.text)
    assert text is not None and "outside" in text.text
    # An integer parameter: PX4's bytewise encoding both ways; a C-casting client's whole number is taken too.
    one, two = (struct.unpack("<f", struct.pack("<i", v))[0] for v in (1, 2))
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"QP_TRAJ_TYPE", one, mav.MAV_PARAM_TYPE_INT32)
    msg = recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "QP_TRAJ_TYPE")
    assert msg.param_value == one and msg.param_type == mav.MAV_PARAM_TYPE_INT32
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"NAV_DLL_ACT", 2.0, mav.MAV_PARAM_TYPE_INT32)
    msg = recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "NAV_DLL_ACT")
    assert msg.param_value == two
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"NAV_DLL_ACT", 0.0, mav.MAV_PARAM_TYPE_INT32)
    assert recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "NAV_DLL_ACT").param_value == 0.0
    vehicle.mav.param_request_read_send(vehicle.target_system, 1, b"NO_SUCH_PARAM", -1)
    assert recv(vehicle, "PARAM_VALUE", 1.0, lambda p: p.param_id == "NO_SUCH_PARAM") is None


def test_parameters_are_kept_across_a_restart(vehicle, params_file):
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"MIS_TAKEOFF_ALT", 3.25, mav.MAV_PARAM_TYPE_REAL32)
    assert recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "MIS_TAKEOFF_ALT").param_value == 3.25
    with autopilot_process(params_file, first_instance=56) as again:
        again.mav.param_request_read_send(again.target_system, 1, b"MIS_TAKEOFF_ALT", -1)
        assert recv(again, "PARAM_VALUE", 3.0, lambda p: p.param_id == "MIS_TAKEOFF_ALT").param_value == 3.25


# ---- telemetry rates -------------------------------------------------------------------------------

def count_for(conn, kind, seconds):
    n, deadline = 0, time.monotonic() + seconds
    while time.monotonic() < deadline:
        if conn.recv_match(type=kind, blocking=True, timeout=0.05) is not None:
            n += 1
    return n


def test_set_message_interval_changes_stops_and_restores_a_stream(vehicle):
    sys_status = mav.MAVLINK_MSG_ID_SYS_STATUS
    assert command(vehicle, 511, sys_status, 100_000) == ACCEPTED  # 10 Hz
    assert 7 <= count_for(vehicle, "SYS_STATUS", 1.5) / 1.5 <= 13
    vehicle.mav.command_long_send(vehicle.target_system, 1, 510, 0, sys_status, 0, 0, 0, 0, 0, 0)
    assert recv(vehicle, "MESSAGE_INTERVAL", 3.0).interval_us == 100_000
    assert command(vehicle, 511, sys_status, -1) == ACCEPTED  # stop
    time.sleep(0.3)
    assert count_for(vehicle, "SYS_STATUS", 1.5) == 0
    assert command(vehicle, 511, sys_status, 0) == ACCEPTED  # default: 5 Hz on the API port (PX4's onboard)
    assert 2.5 <= count_for(vehicle, "SYS_STATUS", 2.2) / 2.2 <= 7
    assert command(vehicle, 511, mav.MAVLINK_MSG_ID_HIL_SENSOR, 100_000) == UNSUPPORTED  # not streamed here


# ---- commands ------------------------------------------------------------------------------------

def test_commands_refused_with_true_results(vehicle):
    assert command(vehicle, 400, 1) == DENIED  # arm without a state estimate
    assert command(vehicle, 20) == DENIED  # RTL on the ground
    assert command(vehicle, 22, 0, 0, 0, math.nan, 0, 0, math.nan) == DENIED  # takeoff while disarmed
    assert command(vehicle, 176, 1, 3, 0) == UNSUPPORTED  # POSCTL: there is no manual flight here
    assert command(vehicle, 176, 0, 0, 0) == UNSUPPORTED  # no custom mode, no AUTO flag
    assert command(vehicle, 224, 99) == DENIED  # DO_SET_MISSION_CURRENT past the end
    assert command(vehicle, 178, 1, 500.0) == DENIED  # DO_CHANGE_SPEED beyond MPC_XY_CRUISE's range
    assert command(vehicle, 178, 1, 2.0) == ACCEPTED
    assert command(vehicle, 410) == ACCEPTED and recv(vehicle, "HOME_POSITION", 3.0) is not None
    assert command(vehicle, 300, target_component=42, attempts=1) is None  # not for us: no ACK at all
    assert command(vehicle, 512, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    version = recv(vehicle, "AUTOPILOT_VERSION", 3.0)
    for bit in (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT, mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE):
        assert version.capabilities & bit
    assert not version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST


def test_inject_failure_denied_until_sys_failure_en(vehicle):
    inject, gps, motor = mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_GPS, mav.FAILURE_UNIT_SYSTEM_MOTOR
    texts = []  # the STATUSTEXT goes before the ACK, which command() waits for
    hook = lambda _conn, msg: texts.append(msg.text) if msg.get_type() == "STATUSTEXT" else None  # noqa: E731
    vehicle.message_hooks.append(hook)
    assert command(vehicle, inject, gps, mav.FAILURE_TYPE_OFF, 0) == DENIED  # SYS_FAILURE_EN 0, as PX4's default
    vehicle.mav.param_set_send(vehicle.target_system, 1, b"SYS_FAILURE_EN", struct.unpack("<f", struct.pack("<i", 1))[0],
                               mav.MAV_PARAM_TYPE_INT32)
    assert recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "SYS_FAILURE_EN") is not None
    try:
        assert command(vehicle, inject, gps, mav.FAILURE_TYPE_OFF, 0) == ACCEPTED
        assert command(vehicle, inject, gps, mav.FAILURE_TYPE_OK, 0) == ACCEPTED
        assert command(vehicle, inject, motor, mav.FAILURE_TYPE_OFF, 5) == DENIED  # a quad has motors 1..4
        assert command(vehicle, inject, motor, mav.FAILURE_TYPE_SLOW, 1) == UNSUPPORTED
        assert command(vehicle, inject, mav.FAILURE_UNIT_SENSOR_AIRSPEED, mav.FAILURE_TYPE_OFF, 0) == UNSUPPORTED
        assert command(vehicle, inject, mav.FAILURE_UNIT_SENSOR_ACCEL, mav.FAILURE_TYPE_OFF, 0) == UNSUPPORTED
        assert "Failure injection refused: SYS_FAILURE_EN is 0" in texts and "Failure injected: gps off" in texts
    finally:
        vehicle.message_hooks.remove(hook)
        vehicle.mav.param_set_send(vehicle.target_system, 1, b"SYS_FAILURE_EN", 0.0, mav.MAV_PARAM_TYPE_INT32)
        assert recv(vehicle, "PARAM_VALUE", 3.0, lambda p: p.param_id == "SYS_FAILURE_EN").param_value == 0.0


def test_request_message_answers_every_message_the_telemetry_builds(vehicle):
    # No simulator: what needs a state estimate is TEMPORARILY_REJECTED; the rest comes after its ACK.
    from autopilot.mavlink.telemetry import MESSAGE_IDS
    stateless = {"HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "EXTENDED_SYS_STATE", "MISSION_CURRENT",
                 "HOME_POSITION", "SYSTEM_TIME"}
    for name, msg_id in MESSAGE_IDS.items():
        result = command(vehicle, 512, msg_id)
        if name in stateless:
            assert result == ACCEPTED, name
            assert recv(vehicle, name, 3.0) is not None, name
        else:
            assert result == mav.MAV_RESULT_TEMPORARILY_REJECTED, name
    assert command(vehicle, 512, 300) == UNSUPPORTED  # PROTOCOL_VERSION: pymavlink cannot build it
    assert command(vehicle, 512, mav.MAVLINK_MSG_ID_HIL_SENSOR) == UNSUPPORTED


def test_set_mode_message_changes_the_mode_the_heartbeat_shows(vehicle):
    hold = (3 << 24) | (4 << 16)  # PX4 AUTO.LOITER
    vehicle.mav.set_mode_send(vehicle.target_system, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, hold)
    assert recv(vehicle, "HEARTBEAT", 3.0, lambda h: h.custom_mode == hold) is not None
    ready = (1 << 24) | (4 << 16)
    vehicle.mav.set_mode_send(vehicle.target_system, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ready)
    assert recv(vehicle, "HEARTBEAT", 3.0, lambda h: h.custom_mode == ready) is not None


def test_ping_and_ftp_are_answered(vehicle):
    vehicle.mav.ping_send(123456, 7, 0, 0)
    pong = recv(vehicle, "PING", 3.0, lambda p: p.seq == 7)
    assert pong is not None and pong.time_usec == 123456 and pong.target_system == 255
    payload = [0] * 251
    payload[0], payload[3] = 5, 4  # seq 5, OpenFileRO
    vehicle.mav.file_transfer_protocol_send(0, vehicle.target_system, 1, payload)
    nak = recv(vehicle, "FILE_TRANSFER_PROTOCOL", 3.0)
    assert nak is not None and nak.payload[3] == 129 and nak.payload[5] == 4 and nak.payload[12] == 10


# ---- missions ------------------------------------------------------------------------------------

def wp(seq, lat=47.3978, lon=8.5456, alt=3.0, **kw):
    return m.MissionItem(seq, kw.pop("frame", REL), kw.pop("command", m.NAV_WAYPOINT), x=round(lat * 1e7),
                         y=round(lon * 1e7), z=alt, **kw)


def test_fence_and_rally_upload_download_and_clear_beside_the_mission(vehicle):
    mission = [wp(0, command=m.NAV_TAKEOFF), wp(1)]
    upload_mission(vehicle, mission)
    fence = [wp(k, lat, lon, command=mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1=4.0, frame=0)
             for k, (lat, lon) in enumerate([(47.397, 8.545), (47.399, 8.545), (47.399, 8.547), (47.397, 8.547)])]
    fence.append(wp(4, 47.398, 8.546, command=mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, param1=5.0, frame=0))
    rally = [wp(0, 47.3979, 8.5457, alt=5.0, command=mav.MAV_CMD_NAV_RALLY_POINT)]
    upload_mission(vehicle, fence, mission_type=mav.MAV_MISSION_TYPE_FENCE)
    upload_mission(vehicle, rally, mission_type=mav.MAV_MISSION_TYPE_RALLY)
    back = download_mission(vehicle, mission_type=mav.MAV_MISSION_TYPE_FENCE)
    assert [(i.command, i.param1, i.x, i.y) for i in back] == [(i.command, i.param1, i.x, i.y) for i in fence]
    assert [(i.command, i.x, i.z) for i in download_mission(vehicle, mission_type=mav.MAV_MISSION_TYPE_RALLY)] \
        == [(mav.MAV_CMD_NAV_RALLY_POINT, rally[0].x, 5.0)]
    with pytest.raises(MissionTransferError, match="MAV_MISSION_INVALID_PARAM1"):  # a 4-gon of 2 vertices
        upload_mission(vehicle, fence[:2], mission_type=mav.MAV_MISSION_TYPE_FENCE)
    assert len(download_mission(vehicle, mission_type=mav.MAV_MISSION_TYPE_FENCE)) == 5
    clear_mission(vehicle, mission_type=mav.MAV_MISSION_TYPE_FENCE)
    assert download_mission(vehicle, mission_type=mav.MAV_MISSION_TYPE_FENCE) == []
    assert len(download_mission(vehicle)) == 2  # the mission and the rally points stay
    assert len(download_mission(vehicle, mission_type=mav.MAV_MISSION_TYPE_RALLY)) == 1


def test_refused_and_abandoned_uploads_leave_the_mission_and_name_the_problem(vehicle):
    good = [wp(0, command=m.NAV_TAKEOFF), wp(1), wp(2, lat=47.3979)]
    upload_mission(vehicle, good)
    cases = [
        ([wp(0), m.MissionItem(1, m.FRAME_MISSION, m.DO_JUMP, param1=0, param2=-2)], "INVALID_PARAM2"),
        ([wp(0), m.MissionItem(1, m.FRAME_MISSION, m.DO_JUMP, param1=9, param2=1)], "INVALID_PARAM1"),
        ([wp(0), m.MissionItem(1, m.FRAME_MISSION, 31337)], "UNSUPPORTED"),
        ([wp(0, frame=mav.MAV_FRAME_LOCAL_NED)], "UNSUPPORTED_FRAME"),
        ([wp(0, lat=95.0)], "INVALID_PARAM5_X"),
    ]
    for items, result in cases:
        with pytest.raises(MissionTransferError, match=result):
            upload_mission(vehicle, items)
        # ... and a STATUSTEXT names the item and the reason
        text = recv(vehicle, "STATUSTEXT", 3.0, lambda t: "refused" in t.text)
        assert text is not None and text.text.startswith(f"Mission item {len(items) - 1} refused: "), result
    # Abandoned: COUNT, then silence. The autopilot re-requests, then cancels.
    vehicle.mav.mission_count_send(vehicle.target_system, 1, 3, 0)
    ack = recv(vehicle, "MISSION_ACK", 5.0)
    assert ack is not None and ack.type == mav.MAV_MISSION_OPERATION_CANCELLED
    down = download_mission(vehicle)
    assert [(i.command, i.x, i.y) for i in down] == [(i.command, i.x, i.y) for i in good]
    # MISSION_SET_CURRENT is answered with MISSION_CURRENT naming the new item.
    vehicle.mav.mission_set_current_send(vehicle.target_system, 1, 2)
    assert recv(vehicle, "MISSION_CURRENT", 3.0, lambda c: c.seq == 2) is not None
