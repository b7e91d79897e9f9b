"""Closed loop, end to end: `quadpilot fly` with real processes and UDP, judged from the MCAP log."""

from __future__ import annotations

import base64
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging.reader import read_log
from autopilot.mavlink.gcs import FORCE_DISARM_MAGIC
from autopilot.mavlink.link import mavlink
from autopilot.mavlink.ports import ports
from autopilot.mavlink.signing import is_signed, wall_timestamp
from sitl.ground.mission_file import load_mission, save_plan
from sitl.tools import summary

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "mission_files" / "square.plan"

pytestmark = pytest.mark.sitl


def fly(mission: Path, log: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(log), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def square_flight(fly_once):
    """The README's flight, with fly's defaults (the EKF on rtk sensors, seed 0); test_sitl_estimator's
    rtk square is this flight (conftest's fly_once flies it once for both)."""
    log_path, result = fly_once(SQUARE)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return log_path, result.stdout, read_log(log_path)  # read once for the module's tests


def test_square_lands_disarmed_with_every_item_reached(square_flight):
    _, _, log = square_flight
    assert not log.truncated
    progress = log.topics["/mission/current"]
    assert progress[-1]["state"] == "landed"
    assert log.topics["/actuator/command"][-1]["armed"] is False
    assert max(log.array("/vehicle/truth", "position")[-50:, 2]) < 0.05  # on the ground at the end
    n_items = len(load_mission(SQUARE).items)
    reached = [int(e["text"].split()[2]) for e in log.topics["/events"] if e["text"].startswith("Mission item ")]
    assert reached == list(range(n_items))


def test_square_tracking_power_and_solver_figures(square_flight):
    log_path, stdout, log = square_flight
    s = summary.figures(log)
    assert s["rmse_m"] <= 0.10, s
    assert s["flight_time_s"] > 55  # the whole mission was flown, not a stub of it
    assert s["power_eq8_mean"] > 0 and s["shaft_power_w_mean"] > 0
    assert s["energy_j"] > 0 and s["energy_eq8"] > 0
    # Hovering 1 kg on these rotors costs ~135 W at the shafts: a sanity band, not a tuning target.
    assert 100 < s["shaft_power_w_mean"] < 200
    assert "tracking RMSE" in stdout and str(log_path) in stdout


def test_one_solver_status_per_control_tick(square_flight):
    _, _, log = square_flight
    status_t = log.array("/nmpc/status", "t")
    ref_t = log.array("/reference", "t")
    assert len(status_t) > 1000
    np.testing.assert_array_equal(status_t, ref_t)
    # Every control tick in flight has its status: ticks one control period apart, without gaps.
    period = 1.0 / float(log.metadata["quadpilot"]["control_rate_hz"])
    assert np.allclose(np.diff(status_t), period, atol=1e-6)
    assert all(msg["status"] == "ok" for msg in log.topics["/nmpc/status"])
    assert all(np.isfinite(log.array("/nmpc/status", "solve_time_ms")))


def _short_mission(path: Path) -> Path:
    proj = LocalProjection(*DEFAULT_HOME)
    lat, lon, _ = proj.to_global((1.0, 0.5, 0.0))
    items = [
        m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=1.5,
                      x=int(round(DEFAULT_HOME[0] * 1e7)), y=int(round(DEFAULT_HOME[1] * 1e7))),
        m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, x=int(round(lat * 1e7)),
                      y=int(round(lon * 1e7)), z=1.5),
        m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=int(round(lat * 1e7)),
                      y=int(round(lon * 1e7))),
    ]
    save_plan(path, items, DEFAULT_HOME)
    return path


# The flight topics a hostile sender must not change: every one the autopilot logs but the raw MAVLink
# (/mavlink/gcs, /mavlink/sim: the sprayer's frames are recorded there, and telemetry is wall-clock
# driven), the reports of what was dropped (/events, /log) and the solver's wall-clock solve time.
NOT_COMPARED = {"/mavlink/gcs", "/mavlink/sim", "/events", "/log"}
DROP_REPORTS = ("Signing: ", "Simulator link: ")


class Sprayer:
    """Every UDP port of the three processes of a `fly --sim-transport udp` flight, sprayed until stopped:
    random bytes and cut frames everywhere, and valid frames that would change the flight if obeyed:
    a second simulator on the autopilot's simulator port, full thrust on the simulator's, unsigned and
    wrong-key commands plus the signed frames of an earlier flight replayed on the GCS port, and a
    fake autopilot's refusals, "landed" and "disarmed" (an unsigned HEARTBEAT, which signing lets
    through as PX4's allowlist does) on the ground station's port."""

    def __init__(self, instance: int, replayed: list[bytes]):
        p = ports(instance)
        self.fixed = {"autopilot sim": p.sim_address, "autopilot gcs": p.gcs_bind_address,
                      "ground station": p.api_address}
        self.sim_address = None  # the simulator's own port (UDP: ephemeral), once the autopilot says it;
        # spraying begins then, before the ground station uploads the mission
        self.replayed = replayed
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _hostile(self) -> dict[str, list[bytes]]:
        fake_sim = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        fake_pilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        wrong = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        wrong.signing.secret_key, wrong.signing.sign_outgoing = bytes(range(32)), True
        wrong.signing.timestamp = wall_timestamp()
        lat, lon = (int(round(v * 1e7)) for v in (DEFAULT_HOME[0] + 0.01, DEFAULT_HOME[1]))
        commands = [mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                         0, FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0),
                    mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0,
                                                         0, 0, 0, 0, 0, 0, 0),
                    mavlink.MAVLink_mission_clear_all_message(1, 1, 0),
                    mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_CRUISE", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)]
        return {
            "autopilot sim": [b"".join(f.pack(fake_sim) for f in (
                mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3),
                mavlink.MAVLink_hil_gps_message(10**9, 3, lat, lon, 500000, 1, 1, 0, 0, 0, 0, 0, 16),
                mavlink.MAVLink_hil_sensor_message(10**9, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20,
                                                   0x3F, 0)))],
            # full thrust for every step time of the flight, 8 steps a datagram
            "sim": [b"".join(mavlink.MAVLink_hil_actuator_controls_message(
                t * 2500, [1.0] * 4 + [0.0] * 12, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0).pack(fake_pilot)
                for t in range(k, k + 8)) for k in range(0, 4000, 8)],
            "autopilot gcs": [c.pack(gcs) for c in commands] + [c.pack(wrong) for c in commands] + self.replayed,
            "ground station": [f.pack(fake_pilot) for f in (
                mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                    mavlink.MAV_RESULT_DENIED, 0, 0, 255, 190),
                mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_MISSION_START, mavlink.MAV_RESULT_DENIED,
                                                    0, 0, 255, 190),
                mavlink.MAVLink_mission_ack_message(255, 190, mavlink.MAV_MISSION_ERROR, 0),
                mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_ON_GROUND),
                mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                  mavlink.MAV_STATE_STANDBY, 3))],  # disarmed
        }

    def _run(self) -> None:
        rng = np.random.default_rng(1)
        hostile = self._hostile()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            n = 0
            while not self.stop.wait(0.01):  # 100 Hz of each: the three processes share two cores with it
                if self.sim_address is None:
                    # not before: the first sender of HIL frames on a UDP link is its simulator
                    continue
                targets = dict(self.fixed, sim=self.sim_address)
                junk = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
                for name, address in targets.items():
                    s.sendto(junk, address)
                    s.sendto(b"\xfd\xff" + junk[:10], address)
                    frames = hostile[name]
                    s.sendto(frames[n % len(frames)], address)
                n += 1

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *_):
        self.stop.set()
        self.thread.join()


def test_lockstep_flight_is_unchanged_by_garbage_and_hostile_frames_on_every_port(claim, tmp_path):
    """Two flights of one seed, signed (--signing-key) over a UDP simulator link so that every process
    has a UDP port: the second under the sprayer. Every flight topic is the same, record for record;
    each process counted what it dropped."""
    mission = _short_mission(tmp_path / "short.plan")
    instance = claim(100)
    key = tmp_path / "signing.key"
    args = ("--seed", "7", "--sim-transport", "udp", "--instance", str(instance), "--signing-key", str(key))
    first = fly(mission, tmp_path / "a.mcap", *args)
    assert first.returncode == 0, first.stderr[-3000:]
    a = read_log(tmp_path / "a.mcap")
    replayed = [base64.b64decode(f["frame"]) for f in a.topics["/mavlink/gcs"]
                if f["direction"] == "rx" and f["msgid"] >= 0]
    assert len(replayed) >= 6 and all(is_signed(frame) for frame in replayed)  # the upload, arm, start

    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(tmp_path / "b.mcap"),
                             *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    with Sprayer(instance, replayed) as sprayer:
        for line in proc.stdout:
            lines.append(line)
            connected = re.search(r"simulator connected on udp:([\d.]+):(\d+)", line)
            if connected:
                sprayer.sim_address = (connected[1], int(connected[2]))
        proc.wait(timeout=60)
    out = "".join(lines)
    assert proc.returncode == 0, out[-3000:]
    b = read_log(tmp_path / "b.mcap")

    # Unchanged: every flight topic the same, record for record (the solver's solve time is wall clock).
    compared = sorted(set(a.topics) - NOT_COMPARED)
    assert compared == sorted(set(b.topics) - NOT_COMPARED)
    for topic in compared:
        if topic == "/nmpc/status":
            assert [dict(r, solve_time_ms=0) for r in a.topics[topic]] == \
                [dict(r, solve_time_ms=0) for r in b.topics[topic]]
        else:
            assert a.topics[topic] == b.topics[topic], topic
    assert [e for e in b.topics["/events"] if not e["text"].startswith(DROP_REPORTS)] == a.topics["/events"]
    assert a.topics["/mission/current"][-1]["state"] == "landed"

    # Counted by each receiver: the autopilot's two links (logged), the simulator and the ground station.
    links = summary.mavlink_stats(b)
    assert links["sim"]["bad_datagrams"] > 0 and links["gcs"]["bad_datagrams"] > 0, links
    texts = " ".join(e["text"] for e in b.topics["/events"])
    assert "not the simulator, ignored" in texts, texts
    for reason in ("unsigned", "with a wrong signature", "replayed"):
        assert re.search(rf"Signing: \d+0 messages {reason}", texts), texts  # at least 10 of each
    sim = re.search(r"ignored: (\d+) bad datagrams, (\d+) frames not from the autopilot", out)
    assert sim and int(sim[1]) > 0 and int(sim[2]) > 0, out[-2000:]
    station = re.search(r"ground station: (\d+) received frames dropped", out)
    assert station and int(station[1]) > 0, out[-2000:]


@pytest.mark.parametrize("content, expected", [
    (None, "no such file"),
    ("{ not json", "not JSON"),
    ('{"fileType": "Plan", "mission": {"items": []}}', "no mission items"),
])
def test_fly_rejects_a_bad_mission_file_with_one_line(tmp_path, content, expected):
    path = tmp_path / "bad.plan"
    if content is not None:
        path.write_text(content)
    result = subprocess.run([sys.executable, "-m", "sitl.cli", "fly", str(path)], cwd=tmp_path,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and expected in lines[0], result.stderr
    assert result.stdout == ""
    assert not (tmp_path / "logs").exists()  # nothing was started
