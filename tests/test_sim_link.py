"""The simulator link as PX4's, tried with a simulator no one here wrote (RotorPy's PX4Multirotor,
unmodified), with our simulator's instantaneous accelerometer, and with a hostile sender.

Every figure is read back from RotorPy's own state or from the MCAP log; "true height" is the
truth's height above where the vehicle stood before takeoff (home comes from the first, noisy fix).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging.reader import read_log
from autopilot.mavlink.link import TcpLink, mavlink, parse_endpoint
from autopilot.mavlink.ports import HOST, ports
from sitl.ground.mission_file import load_mission, save_plan

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "mission_files"
ROTORPY_HOME = (40.0, -74.3, 0.0)  # PX4Multirotor.enu_to_geodetic's origin
MAX_DISARM_HEIGHT_M = 0.05


def _armed_and_truth(log):
    cmd = log.topics["/actuator/command"]
    t = np.array([c["t"] for c in cmd])
    armed = np.array([c["armed"] for c in cmd])
    truth_t = log.array("/vehicle/truth", "t")
    z = log.array("/vehicle/truth", "position")[:, 2]
    return t, armed, truth_t, z - z[0]


def disarm_heights(log) -> list[float]:
    """True height above the start at every disarm of the flight."""
    t, armed, truth_t, height = _armed_and_truth(log)
    return [float(np.interp(t[i + 1], truth_t, height)) for i in np.flatnonzero(armed[:-1] & ~armed[1:])]


def test_endpoints_parse_and_bad_ones_are_refused():
    assert parse_endpoint("tcp:127.0.0.1:4560") == ("tcp", ("127.0.0.1", 4560))
    assert parse_endpoint("udp:localhost:14560") == ("udp", ("localhost", 14560))
    for bad in ("tcp:4560", "serial:/dev/ttyS0:57600", "udp:127.0.0.1:x", "tcp:127.0.0.1:70000"):
        with pytest.raises(ValueError, match="tcp:HOST:PORT"):
            parse_endpoint(bad)


def test_tcp_client_retries_until_the_server_listens_and_frames_survive_garbage():
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        port = probe.getsockname()[1]
    client = TcpLink((HOST, port))
    client.RETRY_S = 0.0
    assert not client.maintain()  # nobody listening: no exception, retried later
    server = TcpLink((HOST, port), listen=True)
    try:
        assert client.maintain() and server.accept(timeout=2.0)
        packer = mavlink.MAVLink(None, 1, 1)
        frames = [mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(packer) for _ in range(4)]
        # Garbage (a stream parser may lose the frame right after it, waiting out a false length),
        # then frames, the last split across two writes: the stream resynchronises.
        client.sock.sendall(bytes(np.random.default_rng(3).integers(0, 256, 300, dtype=np.uint8)))
        client.sock.sendall(b"".join(frames)[:-5])
        time.sleep(0.05)
        got = server.receive()
        client.sock.sendall(frames[-1][-5:])
        deadline = time.monotonic() + 2.0
        while len(got) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
            got += server.receive()
        assert 1 <= [m.get_type() for m, _ in got].count("HEARTBEAT") <= 4
        assert got[-1][0].get_msgbuf() == frames[-1]  # the split frame, whole
        other = TcpLink((HOST, port))
        assert other.maintain()  # the backlog takes it, but it does not replace the connected peer
        assert server.accept(timeout=0.1) and server.peer == client.sock.getsockname()
        other.close()
        client.close()
        deadline = time.monotonic() + 2.0
        while server.connected and time.monotonic() < deadline:
            server.receive()
        assert not server.connected  # the peer went away: seen as such, no exception
    finally:
        server.close()


# -- closed loops through real processes ------------------------------------------------------------

def _fly(mission: Path, log: Path, *extra: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(log), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.sitl
@pytest.mark.parametrize("mission", ["square", "helical"])
def test_instantaneous_accelerometer_lands_and_disarms_on_the_ground(tmp_path, mission):
    log_path = tmp_path / f"{mission}.mcap"
    result = _fly(MISSIONS / f"{mission}.plan", log_path, "--imu", "instantaneous")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    log = read_log(log_path)
    heights = disarm_heights(log)
    assert len(heights) == 1 and heights[0] < MAX_DISARM_HEIGHT_M, heights
    landed = [m for m in log.topics["/vehicle/land_detected"] if m["landed"]]
    assert landed and all(m["ground_contact"] and m["maybe_landed"] for m in landed)
    texts = [e["text"] for e in log.topics["/events"]]
    assert "Landed: disarmed" in texts
    assert not any("reset to" in text for text in texts), texts  # the EKF never had to reset at touchdown


def _hostile(port: int, stop: threading.Event) -> None:
    """Valid frames, as a second simulator would send them: a far-away fix, a state, a step from the
    future, a heartbeat: obeyed, any of them would change the flight."""
    lat, lon = (int(round(v * 1e7)) for v in (DEFAULT_HOME[0] + 0.01, DEFAULT_HOME[1]))
    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3),
        mavlink.MAVLink_hil_gps_message(10**9, 3, lat, lon, 500000, 1, 1, 0, 0, 0, 0, 0, 16),
        mavlink.MAVLink_hil_state_quaternion_message(10**9, [1, 0, 0, 0], 0, 0, 0, lat, lon, 500000,
                                                     0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_hil_sensor_message(10**9, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0x3F, 0),
    ]
    data = [f.pack(packer) for f in frames]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        while not stop.wait(0.01):
            for d in data:
                s.sendto(d, (HOST, port))


def _short_mission(path: Path) -> Path:
    """The square's start and its LAND: a flight that ends by its own item, not by the ground station's
    land command on "mission complete", whose wall-clock round trip would land it a step early or late."""
    items = load_mission(MISSIONS / "square.plan").items
    items = items[:4] + items[-1:]
    save_plan(path, items, DEFAULT_HOME)
    return path


@pytest.mark.sitl
def test_a_hostile_sender_on_the_udp_simulator_port_leaves_the_flight_unchanged(claim, tmp_path):
    mission = _short_mission(tmp_path / "short.plan")
    instance = claim(160)
    args = ("--sim-transport", "udp", "--instance", str(instance))
    clean = _fly(mission, tmp_path / "clean.mcap", *args, timeout=600)
    assert clean.returncode == 0, clean.stderr[-3000:]
    stop = threading.Event()
    sender = threading.Thread(target=_hostile, args=(ports(instance).sim, stop), daemon=True)
    sender.start()
    try:
        hostile = _fly(mission, tmp_path / "hostile.mcap", *args, timeout=600)
    finally:
        stop.set()
    assert hostile.returncode == 0, hostile.stderr[-3000:]
    a, b = read_log(tmp_path / "clean.mcap"), read_log(tmp_path / "hostile.mcap")
    np.testing.assert_array_equal(a.array("/vehicle/truth", "position"), b.array("/vehicle/truth", "position"))
    warnings = [e["text"] for e in b.topics["/events"] if "not the simulator, ignored" in e["text"]]
    assert warnings, "the foreign frames were not reported"
    assert max(disarm_heights(b)) < MAX_DISARM_HEIGHT_M


def _mission_at(home: tuple[float, float, float], path: Path) -> Path:
    """The bundled square, moved from PX4's home to `home` (same shape, relative altitudes)."""
    src, dst = LocalProjection(*DEFAULT_HOME), LocalProjection(*home)
    items = []
    for it in load_mission(MISSIONS / "square.plan").items:
        if it.x or it.y:
            lat, lon, _ = dst.to_global(src.to_enu(it.x * 1e-7, it.y * 1e-7, DEFAULT_HOME[2]))
            it = dataclasses.replace(it, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)))
        items.append(it)
    save_plan(path, items, home)
    return path


@pytest.mark.sitl
def test_rotorpy_px4multirotor_flies_the_square_and_lands(claim, tmp_path):
    pytest.importorskip("rotorpy")
    instance = claim(160)
    p = ports(instance)
    mission = _mission_at(ROTORPY_HOME, tmp_path / "square-rotorpy.plan")
    truth_csv, log_path = tmp_path / "rotorpy.csv", tmp_path / "rotorpy.mcap"
    out_path = tmp_path / "procs.out"
    out = out_path.open("w")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    pilot = subprocess.Popen([sys.executable, "-m", "sitl.cli", "autopilot", "--instance", str(instance),
                              "--sim", f"tcp:{HOST}:{p.sim}", "--log", str(log_path)],
                             cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env)
    rotorpy = subprocess.Popen([sys.executable, str(ROOT / "tests" / "rotorpy_px4.py"), str(p.sim), "95",
                                str(truth_csv)], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 300
        while "simulator connected" not in out_path.read_text() and time.monotonic() < deadline:
            assert pilot.poll() is None and rotorpy.poll() is None, out_path.read_text()[-3000:]
            time.sleep(0.5)
        gcs = subprocess.run([sys.executable, "-m", "sitl.cli", "gcs", "fly", str(mission), "--timeout", "1500",
                              "--connect", f"udpin:{HOST}:{p.qgc}"], cwd=ROOT, capture_output=True, text=True,
                             timeout=1600)
        assert gcs.returncode == 0, gcs.stdout[-2000:] + gcs.stderr[-2000:]
        rotorpy.send_signal(signal.SIGUSR1)  # landed and disarmed: RotorPy flies on 5 s and stops
        rotorpy.wait(900)
    finally:
        for proc in (rotorpy, pilot):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(30)
        out.close()
    rows = np.loadtxt(truth_csv, delimiter=",", skiprows=1)  # t, x, y, z, vz, mean rotor speed
    t, z = rows[:, 0], rows[:, 3]
    assert z.max() > 1.5, "RotorPy's vehicle never flew"
    log = read_log(log_path)
    cmd_t = np.array([c["t"] for c in log.topics["/actuator/command"]])
    armed = np.array([c["armed"] for c in log.topics["/actuator/command"]])
    disarms = cmd_t[1:][armed[:-1] & ~armed[1:]]
    assert len(disarms) == 1
    assert float(np.interp(disarms[0], t, z)) < MAX_DISARM_HEIGHT_M  # RotorPy's own height at disarm
    assert z[t > disarms[0]].max() < MAX_DISARM_HEIGHT_M and z[-1] < MAX_DISARM_HEIGHT_M
    home = [e["text"] for e in log.topics["/events"] if e["text"].startswith("Home set")]
    lat, lon = (float(v) for v in home[0].split(": ")[1].split(", ")[:2])
    assert abs(lat - ROTORPY_HOME[0]) < 1e-5 and abs(lon - ROTORPY_HOME[1]) < 1e-5  # home from the simulator


# -- the land detector and sensor synthesis, alone --------------------------------------------------

def _control(thrust_n: float):
    from autopilot.msgs import ControlInput
    per = thrust_n / 4
    return ControlInput(0.0, thrust_n, (0.0, 0.0, 0.0), (0.0,) * 4, "nmpc", (per,) * 4, (per,) * 4, (False,) * 4)


def _detect(detector, seconds: float, thrust_n: float, accel_z: float, vz: float, descending=True):
    from autopilot.msgs import ImuSample, VehicleState
    detector.on_command(_control(thrust_n))
    out = []
    for k in range(int(seconds * 400)):
        t = detector._t + 0.0025 if detector._t is not None else 0.0
        out.append(detector.update(ImuSample(t, (0.0, 0.0, accel_z), (0.0, 0.0, 0.0)),
                                   VehicleState(t, (0.0, 0.0, 0.0), (0.0, 0.0, vz), (1.0, 0.0, 0.0, 0.0),
                                                (0.0, 0.0, 0.0)), descending))
    return out


def test_land_detector_needs_the_ground_to_carry_weight_for_the_dwell_time():
    from autopilot.airframe import GRAVITY, QUADX_1KG
    from autopilot.land_detector import DWELL_S, LandDetector
    hover = QUADX_1KG.hover_thrust_n
    d = LandDetector(QUADX_1KG)
    # In the air, slow descent at low thrust (the accelerometer reads T/m): never ground contact,
    # even with an estimate that says "still" (the failure of a detector that trusts the estimate).
    assert not any(s.supported or s.landed for s in _detect(d, 3.0, 0.6 * hover, 0.6 * GRAVITY, 0.0))
    # On the ground at low thrust: the accelerometer reads g; landed only after the dwell.
    states = _detect(d, 2.0, 0.5 * hover, GRAVITY, 0.0)
    first = next(i for i, s in enumerate(states) if s.landed)
    assert states[first].t - next(s.t for s in states if s.maybe_landed) == pytest.approx(DWELL_S, abs=0.01)
    # The same, but the estimate still sinking at the descent speed: supported, not yet landed.
    d = LandDetector(QUADX_1KG)
    states = _detect(d, 2.0, 0.5 * hover, GRAVITY, -0.5)
    assert states[-1].supported and not any(s.landed for s in states)
    # Not landing (no descent commanded): nothing.
    d = LandDetector(QUADX_1KG)
    assert not any(s.supported for s in _detect(d, 2.0, 0.5 * hover, GRAVITY, 0.0, descending=False))


def test_sensors_are_synthesised_only_while_the_simulator_sends_none():
    from autopilot.estimation.synthetic import SyntheticSensors, Truth
    from autopilot.params import ParamStore
    params = ParamStore()
    s = SyntheticSensors(params)
    truth = lambda t: Truth(t, 40.0, -74.3, 10.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))  # noqa: E731
    out = [(k * 0.0025, s.sample(k * 0.0025, lambda: truth(k * 0.0025))) for k in range(800)]  # 2 s, nothing from the simulator
    gnss = [m for t, ms in out for topic, m in ms if topic == "/sensors/gnss"]
    assert all(m.t >= 1.0 for m in gnss) and len(gnss) == pytest.approx(10, abs=1)  # from 1 s on, at 10 Hz
    assert all(abs(m.lat_deg - 40.0) < 1e-6 and abs(m.alt_m - 10.0) < 0.1 for m in gnss)
    mags = [m for t, ms in out for topic, m in ms if topic == "/sensors/mag"]
    assert len(mags) == pytest.approx(100, abs=2) and all(m.field_gauss[2] < -0.3 for m in mags)  # dips down
    s2 = SyntheticSensors(params)
    for k in range(800):
        s2.heard("baro", k * 0.0025)
        s2.sample(k * 0.0025, lambda: truth(k * 0.0025))
    assert s2.active == {"gnss": True, "baro": False, "mag": True}
    params.set("SENS_EN_GPSSIM", 0)
    assert not [1 for topic, _ in s2.sample(2.0, lambda: truth(2.0)) if topic == "/sensors/gnss"]
    # A sensor the simulator had and then lost (a GNSS dropout) is a fault to see, not to fill in.
    params.set("SENS_EN_GPSSIM", 2)
    s3 = SyntheticSensors(params)
    s3.heard("gnss", 0.0)
    for k in range(1, 800):
        s3.sample(k * 0.0025, lambda: truth(k * 0.0025))
    assert not s3.active["gnss"]


@pytest.fixture
def ground_hold():
    """(sim, hold, answer, asked): a GroundHold on a SimLink whose estimator says answer[0] (None:
    ready), every question's simulated time noted in `asked`."""
    from autopilot.bus import Bus
    from autopilot.loop import GroundHold
    from autopilot.mavlink.link import UdpLink
    from autopilot.mavlink.sim_link import SimLink
    from autopilot.params import ParamStore

    link = UdpLink((HOST, 0))
    try:
        sim = SimLink(Bus(), link, LocalProjection(*DEFAULT_HOME), ParamStore(), log=lambda _line: None)
        answer, asked = ["estimator settling"], []

        def arm_check():
            asked.append(sim.time_s)
            return answer[0]

        yield sim, GroundHold(sim, arm_check, lambda: False), answer, asked
    finally:
        link.close()


def test_ground_hold_asks_the_estimator_only_until_its_deadline(ground_hold):
    """GroundHold: settled once HOLD_AFTER_S of simulated time has passed and the estimator is ready,
    or at ESTIMATOR_WAIT_S whatever it says; from then on the estimator is not asked (every loop turn)."""
    from autopilot.loop import ESTIMATOR_WAIT_S, HOLD_AFTER_S

    sim, hold, answer, asked = ground_hold
    assert not hold.settled()  # no step yet
    sim.time_usec = round(0.9 * HOLD_AFTER_S * 1e6)
    assert not hold.holding()
    sim.time_usec = round(HOLD_AFTER_S * 1e6)
    assert not hold.settled()
    answer[0] = None
    assert hold.settled() and hold.holding()
    answer[0] = "estimator not converged"
    sim.time_usec = round((ESTIMATOR_WAIT_S - 0.1) * 1e6)
    assert not hold.settled()
    n = len(asked)
    sim.time_usec = round(ESTIMATOR_WAIT_S * 1e6)
    assert hold.settled() and hold.holding()
    assert len(asked) == n


def test_the_ground_station_once_let_in_is_not_shut_out_by_a_later_estimator_complaint(ground_hold):
    """GroundHold.gcs_in: closed until the vehicle settled, then open for good (the loop serves the
    GCS link and its telemetry only while it is open: a fix lost in flight before ESTIMATOR_WAIT_S
    used to silence both); open again only after settling anew when the simulator starts over."""
    from autopilot.loop import HOLD_AFTER_S

    sim, hold, answer, asked = ground_hold
    sim.time_usec = round(2 * HOLD_AFTER_S * 1e6)
    assert not hold.gcs_in()
    answer[0] = None
    assert hold.gcs_in()
    answer[0] = "estimator not converged (horizontal position uncertainty 3.00 m > 1)"
    n = len(asked)
    sim.time_usec = round(4 * HOLD_AFTER_S * 1e6)
    assert hold.gcs_in() and not hold.settled()  # the hold asks again; the GCS stays in
    assert len(asked) == n + 1  # only settled() asked: gcs_in() did not, once open
    sim.time_usec = round(0.5 * HOLD_AFTER_S * 1e6)  # a new simulator, from the start
    assert not hold.gcs_in()


def test_the_simulators_origin_is_projected_again_when_home_or_the_origin_moves():
    """The truth's offset (GPS_GLOBAL_ORIGIN in the local frame) is kept between steps, and is the
    projection's answer for the current home and origin, to the bit, after either moves."""
    from autopilot.bus import Bus
    from autopilot.mavlink.link import UdpLink
    from autopilot.mavlink.sim_link import SimLink
    from autopilot.params import ParamStore

    link = UdpLink((HOST, 0))
    try:
        projection = LocalProjection(*DEFAULT_HOME)
        sim = SimLink(Bus(), link, projection, ParamStore(), log=lambda _line: None)

        def expected(lat, lon, alt):
            return projection.to_enu(lat * 1e-7, lon * 1e-7, alt * 1e-3)

        origin = (473977420, 85455940, 488000)
        sim._on_message(mavlink.MAVLink_gps_global_origin_message(*origin, 0))
        np.testing.assert_array_equal(sim._origin_enu(), expected(*origin))
        projection.reset(47.3980, 8.5460, 490.0)  # home from the first fix
        np.testing.assert_array_equal(sim._origin_enu(), expected(*origin))
        assert sim._origin_enu()[2] == pytest.approx(-2.0)
        origin = (473990000, 85470000, 500000)
        sim._on_message(mavlink.MAVLink_gps_global_origin_message(*origin, 0))
        np.testing.assert_array_equal(sim._origin_enu(), expected(*origin))
    finally:
        link.close()


def test_a_step_is_answered_when_its_command_is_published_and_what_follows_runs_after():
    """The step's /actuator/command is its answer, sent the moment it is published (as PX4's
    simulator_mavlink sends on actuator_outputs), with the step's time: subscribers after it run once
    the simulator has it. A step without a command is answered with the latest one when its chain is
    done; a second command in a step answers nothing until the next step."""
    from autopilot.bus import Bus
    from autopilot.mavlink.link import UdpLink, parse_datagram
    from autopilot.mavlink.sim_link import SimLink
    from autopilot.msgs import ActuatorCommand
    from autopilot.params import ParamStore

    link, peer = UdpLink((HOST, 0)), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        peer.bind((HOST, 0))
        peer.setblocking(False)
        bus = Bus()
        sim = SimLink(bus, link, LocalProjection(*DEFAULT_HOME), ParamStore(), log=lambda _line: None)
        sim.peer = peer.getsockname()
        commands, seen = {}, []  # the commands each step's chain publishes; the answers sent when each is done

        def answers():
            out = []
            while True:
                try:
                    out += parse_datagram(peer.recv(4096))
                except BlockingIOError:
                    return [(m.time_usec, m.controls[0]) for m in out]

        def chain(_topic, imu):
            for u in commands.get(round(imu.t * 1e6), ()):
                bus.publish("/actuator/command", ActuatorCommand(imu.t, (u, u, u, u), True))
                seen.append(answers())

        bus.subscribe("/sensors/imu", chain)
        for step, us in enumerate((2500, 5000, 7500)):
            commands[us] = [(0.25,), (), (0.5, 0.75)][step]
            sim._waiting = mavlink.MAVLink_hil_sensor_message(us, *[0.0] * 12, 0, 0)
            sim.step()
            seen.append(answers())
        assert seen == [[(2500, 0.25)], [], [(5000, 0.25)], [(7500, 0.5)], [], []]
        sim._waiting = mavlink.MAVLink_hil_sensor_message(10000, *[0.0] * 12, 0, 0)
        sim.step()
        assert answers() == [(10000, 0.75)]
        # The truth, when no estimator flies on it (truth_first=False), is worked out and published
        # after the answer; with --estimator truth before the sensors, as the estimator needs it.
        truths = []
        bus.subscribe("/vehicle/truth", lambda _t, truth: truths.append((truth.t, answers(), bus.latest.get("/sensors/imu"))))
        sim._on_message(mavlink.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, 0))
        sim._on_message(mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
        sim._on_message(mavlink.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        for truth_first, us in ((False, 12500), (True, 15000)):
            sim.truth_first = truth_first
            sim._waiting = mavlink.MAVLink_hil_sensor_message(us, *[0.0] * 12, 0, 0)
            sim.step()
            t, answered, imu = truths[-1]
            assert t == us * 1e-6 and (answered == [(us, 0.75)]) is not truth_first
            assert (imu.t == t) is not truth_first  # after the step's sensors, or before them
    finally:
        link.close()
        peer.close()


def test_the_answer_packed_after_its_time_is_the_encoders_payload_of_the_whole_message():
    """The answer's payload but its time is packed once per command (hil_bridge.actuator_fields): with
    any time in front it is what the Encoder packs of the whole message, trailing zeros cut as MAVLink 2
    cuts them (a disarmed zero command, -0.0, NaN, full range)."""
    from autopilot.mavlink import hil_bridge
    from autopilot.mavlink.link import Encoder
    from autopilot.msgs import ActuatorCommand

    encoder = Encoder(mavlink.MAVLink_hil_actuator_controls_message)
    for motors, armed in (((0.0, 0.0, 0.0, 0.0), False), ((0.25, -0.0, float("nan"), 1.0), True),
                          ((0.0, 0.0, 0.0, 0.0), True), ((1e-38, 0.5, 0.75, 1.0), False)):
        fields = hil_bridge.actuator_fields(ActuatorCommand(0.0, motors, armed))
        mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        for time_usec in (0, 1, 2500, 256 ** 3, 2 ** 64 - 1):
            ((enc, payload),) = hil_bridge.actuator_message(fields, time_usec)
            assert enc.layout is encoder.layout
            assert payload == encoder.payload(time_usec, list(motors) + [0.0] * 12, mode, hil_bridge.LOCKSTEP)
