"""The real `quadpilot autopilot` process on its GCS port, driven by a pymavlink client (no simulator)."""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from autopilot import mission as m  # noqa: E402
from autopilot.mavlink.ports import ports  # noqa: E402
from sitl.ground.mission_client import MissionTransferError, download_mission, upload_mission  # noqa: E402
from sitl.ground.mission_file import load_mission  # noqa: E402
from sitl.launcher import claimed_instance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def same(a, b) -> bool:
    """Equal as MAVLink carries them: params are float32 on the wire, and NaN equals NaN."""
    def wire(item):
        return [repr(np.float32(v)) if isinstance(v, float) else v for v in dataclasses.astuple(item)]
    return [wire(i) for i in a] == [wire(i) for i in b]


@pytest.fixture(scope="module")
def autopilot():
    with claimed_instance(20) as instance:
        gcs_port = ports(instance).api
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
        proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "autopilot", "--instance", str(instance),
                                 "--controller", "nmpc", "--gcs-targets", f"127.0.0.1:{gcs_port}"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            hb = conn.wait_heartbeat(timeout=120)
            assert hb is not None, "no heartbeat from the autopilot"
            conn.target_system, conn.target_component = hb.get_srcSystem(), 1
            yield conn, instance, proc
        finally:
            proc.terminate()
            proc.wait(10)
            conn.close()


def test_upload_download_and_broken_uploads_keep_the_stored_mission(autopilot):
    conn, _, _ = autopilot
    square = load_mission(ROOT / "mission_files" / "square.plan").items
    upload_mission(conn, square)
    assert same(download_mission(conn), square)

    broken = list(square)
    broken[3] = m.MissionItem(3, m.FRAME_GLOBAL_RELATIVE_ALT_INT, 999)  # no such command
    with pytest.raises(MissionTransferError, match="UNSUPPORTED"):
        upload_mission(conn, broken)
    assert same(download_mission(conn), square)  # the failed upload changed nothing


def test_commands_answer_with_true_results(autopilot):
    conn, _, _ = autopilot

    def ack(command, *params):
        p = list(params) + [0.0] * (7 - len(params))
        conn.mav.command_long_send(conn.target_system, 1, command, 0, *p)
        msg = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert msg is not None and msg.command == command
        return msg.result

    assert ack(300) == 2  # MISSION_START while disarmed: DENIED
    assert ack(22, 0, 0, 0, 0, 0, 0, 5) == 2  # TAKEOFF while disarmed: DENIED
    assert ack(31337) == 3  # unknown command: UNSUPPORTED
    conn.mav.command_long_send(conn.target_system, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0)
    version = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5)
    assert version is not None and version.capabilities & 4  # MAV_PROTOCOL_CAPABILITY_MISSION_INT


def test_garbage_on_both_ports_does_not_stop_the_process(autopilot):
    conn, instance, proc = autopilot
    square = load_mission(ROOT / "mission_files" / "square.plan").items
    upload_mission(conn, square)  # its own mission: the test must not depend on which ran before it
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for n in range(500):
            junk = os.urandom(1 + n % 280)
            s.sendto(junk, ports(instance).sim_address)
            s.sendto(b"\xfd" + junk, ports(instance).gcs_bind_address)
    time.sleep(0.5)
    assert proc.poll() is None
    assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
    assert same(download_mission(conn), square)  # still answers the mission protocol, the mission intact
