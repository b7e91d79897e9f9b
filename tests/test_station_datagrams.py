"""The ground station parses each UDP datagram on its own: a cut frame costs only itself."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl.ground.station import GroundStation
from autopilot.mavlink.ports import ports


def test_a_cut_frame_does_not_swallow_the_next_datagrams_frames(claim):
    port = ports(claim(120)).api
    station = GroundStation(f"udpin:127.0.0.1:{port}")
    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(packer)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(5):
            s.sendto(b"\xfd\xff" + b"\x01" * 5, ("127.0.0.1", port))  # a frame start, cut short
            s.sendto(heartbeat + heartbeat, ("127.0.0.1", port))
    time.sleep(0.1)
    got = []
    while (msg := station.recv(timeout=0.2)) is not None:
        got.append(msg.get_type())
    assert got == ["HEARTBEAT"] * 10  # stock pymavlink loses the frames after a cut one
    assert station.dropped == 5
