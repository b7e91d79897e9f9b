"""The live view: a real `quadpilot fly --foxglove PORT` reached by a WebSocket client speaking
Foxglove's protocol (as the Foxglove app does), which receives /tf and /pose messages in flight."""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from autopilot.logging import foxglove
from test_review import ROOT, fly_command, short_mission

pytestmark = pytest.mark.sitl

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 servers speak (and the Foxglove app)
WANTED = {"/tf", "/pose/truth", "/pose/reference", "/mission/path", "/power"}
MESSAGE_DATA = 0x01  # binary opcode: subscription id u32, log time u64 ns, payload
REFUSED = re.compile(r"Unknown channel ID: (\d+)")  # a status message's text


def free_tcp_port(start: int = 8765 + 220) -> int:
    for port in range(start, start + 200):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
                return port
            except OSError:
                continue
    raise RuntimeError("no free TCP port")


def _connect(port: int, proc: subprocess.Popen, timeout_s: float = 120.0):
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5, max_size=None)
        except OSError:
            assert proc.poll() is None, "quadpilot fly ended before its live view came up"
            assert time.monotonic() < deadline, "the live view never came up"
            time.sleep(0.5)


def _subscribe(ws, channel_ids: list[int]) -> None:
    if channel_ids:  # subscription id = channel id
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in channel_ids]}))


def test_live_view_serves_the_flight_to_a_websocket_client(tmp_path: Path) -> None:
    port = free_tcp_port()
    log = tmp_path / "live.mcap"
    # Paced, with a hold: at --speed max the ~8 s flight is over in ~1 s, and a client that connects a
    # poll late (as Foxglove's user does) sees too little of it for the counts below
    cmd = fly_command(short_mission(tmp_path / "short.plan", hold_s=3.0), log) + [
        "--foxglove", str(port), "--speed", "3"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    received: dict[str, list[tuple[int, dict]]] = {t: [] for t in WANTED}
    schemas: dict[str, str] = {}
    try:
        with _connect(port, proc) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            subscriptions: dict[int, str] = {}
            deadline = time.monotonic() + 240
            # Until the vehicle has flown a while: 300 /tf messages are 6 s at 50 Hz of sim time
            while len(received["/tf"]) < 300 or not received["/mission/path"]:
                assert time.monotonic() < deadline, {t: len(v) for t, v in received.items()}
                try:
                    frame = ws.recv(timeout=30)
                except ConnectionClosed:
                    break  # the flight ended and the autopilot stopped its server
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        new = [c for c in msg["channels"] if c["topic"] in WANTED]
                        for c in new:
                            schemas[c["topic"]] = c["schemaName"]
                            subscriptions[c["id"]] = c["topic"]
                        _subscribe(ws, [c["id"] for c in new])
                    elif msg["op"] == "status" and (refused := REFUSED.fullmatch(msg["message"])):
                        # foxglove-sdk 0.30 sends a channel's advertisement before it files the channel
                        # under the client, so a subscription that comes back fast is refused as unknown
                        # (about one run in five here, on a channel made mid-flight): ask again
                        assert int(refused[1]) in subscriptions, msg
                        _subscribe(ws, [int(refused[1])])
                    continue
                assert frame[0] == MESSAGE_DATA
                sub_id, t_ns = struct.unpack_from("<IQ", frame, 1)
                received[subscriptions[sub_id]].append((t_ns, json.loads(frame[13:])))
    finally:
        out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out[-3000:]
    assert f"Foxglove live view on ws://localhost:{port}" in out
    assert "Callback failed" not in out  # the SDK's word for a listener callback the view lacks

    for topic in ("/tf", "/pose/truth", "/pose/reference", "/mission/path"):
        assert schemas[topic] == foxglove.TOPICS[topic]
    assert schemas["/power"] == "Power"  # plain topics under the log's schema names
    tf = received["/tf"]
    assert len(tf) >= 300 and len(received["/pose/truth"]) >= 290 and len(received["/pose/reference"]) >= 200
    times = [t for t, _ in tf]
    assert times == sorted(times) and len(set(times)) == len(times)
    # sim time at 50 Hz, each message's stamp its log time, as in the log
    assert 0.015 < (times[-1] - times[0]) / 1e9 / (len(times) - 1) < 0.025
    t_ns, first = tf[0]
    assert first["parent_frame_id"] == "map" and first["child_frame_id"] == "base_link"
    assert first["timestamp"]["sec"] * 10**9 + first["timestamp"]["nsec"] == t_ns
    # the vehicle climbed to its 1.5 m mission altitude while we watched
    assert max(m["translation"]["z"] for _, m in tf) > 1.2
    path = received["/mission/path"][-1][1]["entities"][0]
    assert len(path["spheres"]) == 3  # one per mission item


@pytest.mark.benchmark
def test_live_view_cost_without_a_client() -> None:
    """Prints what the live view adds to a 400 Hz sensor step (truth and estimate published) when
    no client is connected, beside the bare bus, in one run: `pytest -n0 -m benchmark tests/test_live.py -s`."""
    import statistics

    from autopilot.bus import Bus
    from autopilot.geometry import DEFAULT_HOME, LocalProjection
    from autopilot.logging.live import LiveView
    from autopilot.msgs import VehicleState

    def per_step_us(bus: Bus, n: int = 8000) -> float:
        t0 = time.perf_counter()
        for i in range(n):
            m = VehicleState(i * 0.0025, (0.1, 0.2, 1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            bus.publish("/vehicle/truth", m)
            bus.publish("/estimator/state", m)
        return (time.perf_counter() - t0) / n * 1e6

    bare, watched = Bus(), Bus()
    view = LiveView(free_tcp_port())
    view.attach(watched, LocalProjection(*DEFAULT_HOME))
    try:
        runs = [(per_step_us(bare), per_step_us(watched)) for _ in range(7)]
    finally:
        view.close()
    a, b = statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)
    print(f"\nper 400 Hz step: bare bus {a:.2f} us, with the live view and no client {b:.2f} us "
          f"(+{b - a:.2f} us, {100 * (b - a) / 2500:.2f}% of the 2.5 ms step; medians of 7)")
