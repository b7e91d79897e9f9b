"""MAVProxy (the real program, mavproxy.py) against `quadpilot sitl`, driven from a script.

MAVProxy reads its commands from standard input, so the test feeds it one command at a time and
waits for MAVProxy's own report of each before the next, as an operator would: `wp load` a QGC WPL
110 file (MAVProxy uploads its home row 0 as an ordinary item, which the autopilot counts as reached
at once: see autopilot/navigator.py), `arm throttle`, `long MISSION_START`, then the flight to
touchdown. (MAVProxy 1.8.75's `mode MISSION` cannot drive a PX4 vehicle: it passes pymavlink's
mode tuple where a float is needed, "required argument is not a float".)
"""

from __future__ import annotations

import hashlib
import json
import queue
import shutil
import stat
import subprocess
import threading
import time

import pytest

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.mavlink.ports import ports
from autopilot.params import PARAMS
from sitl.ground.mission_file import load_mission, save_waypoints
from sitl_process import against_sitl

pytestmark = pytest.mark.sitl
MAVPROXY = shutil.which("mavproxy.py")
PROJ = LocalProjection(*DEFAULT_HOME)


def e7(east: float, north: float) -> tuple[int, int]:
    lat, lon, _ = PROJ.to_global((east, north, 0.0))
    return round(lat * 1e7), round(lon * 1e7)


class MavProxy:
    """mavproxy.py with its stdout read on a thread, so the test can wait for a line."""

    def __init__(self, port: int, cwd):
        self.proc = subprocess.Popen(
            [MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--no-state", "--nowait"],
            cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: queue.Queue[str] = queue.Queue()
        self.transcript: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip())

    def send(self, command: str) -> None:
        self.transcript.append(f">>> {command}")
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.transcript.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy did not print {text!r} within {timeout:.0f} s:\n"
                             + "\n".join(self.transcript[-60:]))

    def expect_all(self, texts: list[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        missing = list(texts)
        while missing:
            line = self.expect("", max(deadline - time.monotonic(), 0.01))
            missing = [t for t in missing if t not in line]
            if time.monotonic() > deadline:
                raise AssertionError(f"MAVProxy did not print {missing} within {timeout:.0f} s:\n"
                                     + "\n".join(self.transcript[-60:]))

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(10)
            except (BrokenPipeError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def with_mavproxy(tmp_path, first_instance: int, script) -> None:
    """Run script(mp) with MAVProxy on a running SITL's QGroundControl port."""
    def client(instance):
        mp = MavProxy(ports(instance).qgc, tmp_path)
        try:
            script(mp)
        finally:
            mp.close()
    against_sitl(tmp_path, first_instance, client)


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install '.[test]')")
def test_mavproxy_loads_waypoints_starts_the_mission_and_sees_it_land(tmp_path):
    x, y = e7(1.0, 0.5)
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_TAKEOFF, z=1.5, x=e7(0, 0)[0], y=e7(0, 0)[1]),
             m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_WAYPOINT, x=x, y=y, z=1.5),
             m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_LAND, x=x, y=y)]
    path = tmp_path / "short.waypoints"
    save_waypoints(path, items, DEFAULT_HOME)  # row 0 home, rows 1..3 the items

    def script(mp):
        mp.expect("Detected vehicle 1:1", 120)  # the first run compiles the NMPC
        mp.expect(f"Received {len(PARAMS)} parameters", 30)  # MAVProxy fetches the parameter list on connect
        mp.send(f"wp load {path}")
        mp.expect("Sent all 4 waypoints", 20)
        mp.expect("Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 10)
        for attempt in range(6):  # DENIED until the estimator has converged (slow on a loaded machine)
            mp.send("arm throttle")
            try:
                mp.expect("ARMED", 10)
                break
            except AssertionError:
                if attempt == 5:
                    raise
        mp.send("long MISSION_START")
        mp.expect("MISSION_START: ACCEPTED", 10)
        for seq in range(3):  # the home row first, at once
            mp.expect(f"Mission item {seq} reached", 60)
        # The landing item is reached on touchdown, when the vehicle also disarms: any order.
        mp.expect_all(["Mission item 3 reached", "Landed: disarmed", "DISARMED"], 60)
        mp.send(f"wp save {tmp_path / 'down.waypoints'}")  # download, and write what came down
        mp.expect("Saved 4 waypoints", 20)

    with_mavproxy(tmp_path, 40, script)
    down = load_mission(tmp_path / "down.waypoints")  # row 0 (our home row, as uploaded) is home again
    assert [i.command for i in down.items] == [i.command for i in items]
    for a, b in zip(down.items, items):  # MAVProxy writes degrees with 6 decimals: 1e-6 deg = 10 units
        assert abs(a.x - b.x) <= 10 and abs(a.y - b.y) <= 10 and a.z == pytest.approx(b.z, abs=1e-3)


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install '.[test]')")
def test_mavproxy_sets_and_shows_an_integer_parameter(tmp_path):
    """PX4's bytewise integers: MAVProxy decodes them for a PX4 heartbeat and encodes its PARAM_SET so."""
    def script(mp):
        mp.expect("Detected vehicle 1:1", 120)
        mp.expect(f"Received {len(PARAMS)} parameters", 30)
        mp.send("param show QP_TRAJ_TYPE")
        mp.expect("QP_TRAJ_TYPE     0", 10)
        mp.send("param set NAV_DLL_ACT 2")
        time.sleep(2.0)  # MAVProxy shows its cache: let the autopilot's PARAM_VALUE in
        mp.send("param show NAV_DLL_ACT")
        mp.expect("NAV_DLL_ACT      2", 10)
        mp.send("param set NAV_DLL_ACT 7")  # out of range: refused, the autopilot says why
        mp.expect("NAV_DLL_ACT: 7 is outside 0..3", 10)

    with_mavproxy(tmp_path, 142, script)
    assert json.loads((tmp_path / "params.json").read_text())["NAV_DLL_ACT"] == 2


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install '.[test]')")
def test_mavproxy_signing_setup_sets_the_key_and_signed_commands_are_obeyed(tmp_path):
    """`signing setup PASSPHRASE` (SETUP_SIGNING, unsigned: no key yet): the key is sha256 of the
    passphrase, kept beside the parameter file (0600); MAVProxy then signs, and is still obeyed."""
    def script(mp):
        mp.expect("Detected vehicle 1:1", 120)
        mp.send("signing setup correct-horse")
        mp.expect("Signing: key set", 10)
        mp.expect(f"Received {len(PARAMS)} parameters", 30)
        mp.send("param set NAV_DLL_ACT 3")
        time.sleep(2.0)
        mp.send("param show NAV_DLL_ACT")
        mp.expect("NAV_DLL_ACT      3", 10)

    with_mavproxy(tmp_path, 142, script)
    key = tmp_path / "mavlink-signing-key.bin"
    assert key.read_bytes()[:32] == hashlib.sha256(b"correct-horse").digest()
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert json.loads((tmp_path / "params.json").read_text())["NAV_DLL_ACT"] == 3
