"""`quadpilot gcs ...` against `quadpilot sitl`: every command, its output and its exit code."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging.reader import read_log
from autopilot.mavlink.ports import ports
from autopilot.params import PARAMS
from sitl.ground.station import mavutil
from sitl.ground.mission_file import load_mission, save_plan
from sitl_process import ROOT, running_sitl, sitl_output

pytestmark = pytest.mark.sitl
PROJ = LocalProjection(*DEFAULT_HOME)


def e7(east: float, north: float) -> tuple[int, int]:
    lat, lon, _ = PROJ.to_global((east, north, 0.0))
    return round(lat * 1e7), round(lon * 1e7)


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gcs-cli")
    with running_sitl(tmp, 44) as (instance, proc):
        def gcs(*args, timeout=120):
            result = subprocess.run([sys.executable, "-m", "sitl.cli", "gcs", *args,
                                     "--connect", f"udpin:127.0.0.1:{ports(instance).qgc}"],
                                    cwd=ROOT, capture_output=True, text=True, timeout=timeout)
            return result
        # `status` waits 10 s for a heartbeat; on a loaded machine the first start (which may compile the
        # NMPC) takes longer, so the fixture waits for the link to come up before the tests use it.
        for _ in range(6):
            first = gcs("status")
            if first.returncode == 0 or proc.poll() is not None:
                break
        assert first.returncode == 0, first.stderr + sitl_output(tmp, instance)
        yield gcs, tmp, instance
        assert proc.poll() is None, sitl_output(tmp, instance)


def simulated_per_wall_second(port: int, wall_s: float) -> float:
    """Simulated seconds per wall-clock second over `wall_s`, from the boot time (simulated time) of the
    autopilot's ATTITUDE stream (wall-clock rate) as a ground station on `port` hears it."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    heard = []  # (wall s, simulated s)
    try:
        end = time.monotonic() + wall_s
        while time.monotonic() < end or len(heard) < 2:
            msg = conn.recv_match(type="ATTITUDE", blocking=True, timeout=10)
            assert msg is not None, "no ATTITUDE within 10 s"
            heard.append((time.monotonic(), msg.time_boot_ms * 1e-3))
    finally:
        conn.close()
    (wall0, sim0), (wall1, sim1) = heard[0], heard[-1]
    return (sim1 - sim0) / (wall1 - wall0)


ARMED, DISARMED = ("armed", "lockstep at full speed"), ("disarmed", "paced x1")


def last_pace(tmp, instance: int, expected: tuple[str, str], wait_s: float = 10.0) -> tuple[str, str] | None:
    """The simulator's last change of pace as it said it, (armed or disarmed, the pace): once it is
    `expected`, or what it is after `wait_s` (it says so at the step after the autopilot's answer)."""
    deadline = time.monotonic() + wait_s
    while True:
        said = re.findall(r"sim: (armed|disarmed) at t = [\d.]+ s: ([^\n]*)", sitl_output(tmp, instance))
        last = said[-1] if said else None
        if last == expected or time.monotonic() > deadline:
            return last
        time.sleep(0.05)


def test_max_speed_keeps_real_time_while_disarmed_and_runs_ahead_once_armed(sitl):
    """`quadpilot sitl --speed max`: on the ground, where a ground station talks in wall-clock time,
    simulated time keeps real time; armed, the lockstep runs as fast as it can, so that a flight does
    not wait on the wall clock. How fast that is depends on what else the machine runs (in a loaded
    suite, under real time: 2.7 simulated s in 2 wall s), so the pace armed is judged by the pacer the
    simulator made, as it says; real time is measured."""
    gcs, tmp, instance = sitl
    port = ports(instance).qgc
    assert simulated_per_wall_second(port, 2.0) == pytest.approx(1.0, abs=0.15)
    # the autopilot was told (--idle-realtime): its waits for a step sleep, not poll, while disarmed
    assert "paced by the simulator while disarmed" in sitl_output(tmp, instance)
    assert gcs("arm").returncode == 0
    try:
        assert last_pace(tmp, instance, ARMED) == ARMED
    finally:
        assert gcs("disarm").returncode == 0
    assert last_pace(tmp, instance, DISARMED) == DISARMED
    assert simulated_per_wall_second(port, 1.5) == pytest.approx(1.0, abs=0.15)


def test_params_get_set_list_and_a_refusal(sitl):
    gcs, _, _ = sitl
    r = gcs("param", "set", "MPC_XY_CRUISE", "1.5")
    assert r.returncode == 0 and r.stdout.strip() == "MPC_XY_CRUISE = 1.5", r.stderr
    assert gcs("param", "get", "MPC_XY_CRUISE").stdout.strip() == "MPC_XY_CRUISE = 1.5"
    listing = gcs("param", "list").stdout.splitlines()
    assert len(listing) == len(PARAMS) and any(line.split() == ["MPC_XY_CRUISE", "1.5"] for line in listing)
    r = gcs("param", "set", "NAV_DLL_ACT", "2")  # an integer: PX4's bytewise encoding both ways
    assert r.returncode == 0 and r.stdout.strip() == "NAV_DLL_ACT = 2", r.stderr
    assert any(line.split() == ["NAV_DLL_ACT", "2"] for line in gcs("param", "list").stdout.splitlines())
    assert gcs("param", "set", "NAV_DLL_ACT", "0").returncode == 0
    r = gcs("param", "set", "MPC_XY_CRUISE", "99")
    assert r.returncode == 1 and "refused" in r.stderr and "outside" in r.stderr, r.stderr
    r = gcs("param", "get", "NO_SUCH_PARAM")
    assert r.returncode == 1 and "no parameter NO_SUCH_PARAM" in r.stderr


def test_upload_download_clear_and_bad_input(sitl):
    gcs, tmp, _ = sitl
    mission = tmp / "m.plan"
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_TAKEOFF, z=1.5, x=e7(0, 0)[0], y=e7(0, 0)[1]),
             m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_WAYPOINT, x=e7(1, 0)[0], y=e7(1, 0)[1], z=1.5)]
    save_plan(mission, items, DEFAULT_HOME)
    r = gcs("upload", str(mission))
    assert r.returncode == 0 and "upload: 2/2 items" in r.stdout, r.stderr
    r = gcs("download", str(tmp / "down.plan"))
    assert r.returncode == 0, r.stderr
    down = load_mission(tmp / "down.plan")
    assert [(i.command, i.x, i.y, i.z) for i in down.items] == [(i.command, i.x, i.y, i.z) for i in items]
    # Home is the first position fix (RTK: centimetres of noise about the simulator's home).
    assert down.home[:2] == pytest.approx(DEFAULT_HOME[:2], abs=1e-6)
    assert down.home[2] == pytest.approx(DEFAULT_HOME[2], abs=0.05)
    r = gcs("status")
    assert "mission    item 1/2  not started" in r.stdout, r.stdout
    assert gcs("clear").returncode == 0
    assert "no mission" in gcs("status").stdout
    r = gcs("upload", str(tmp / "missing.plan"))
    assert r.returncode == 2 and "no such file" in r.stderr
    r = gcs("mode", "acro")
    assert r.returncode == 2 and "unknown mode" in r.stderr
    r = gcs("takeoff")
    assert r.returncode == 1 and "DENIED" in r.stderr and "disarmed" in r.stderr, r.stderr


def test_fly_lands_a_mission_that_does_not_and_status_tells_the_flight(sitl):
    gcs, tmp, _ = sitl
    mission = tmp / "hover.plan"
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_TAKEOFF, z=1.5, x=e7(0, 0)[0], y=e7(0, 0)[1]),
             m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_WAYPOINT, x=e7(0.5, 0.5)[0], y=e7(0.5, 0.5)[1],
                           z=1.5)]
    save_plan(mission, items, DEFAULT_HOME)
    assert gcs("param", "set", "QP_TRAJ_TYPE", "1").returncode == 0  # fly the minimum-jerk reference
    r = gcs("fly", str(mission), "--timeout", "120", timeout=180)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr
    out = r.stdout
    assert "mission: item 2/2 reached" in out and "mission: complete, landing" in out
    assert out.rstrip().endswith("mission: landed and disarmed")
    status = gcs("status").stdout
    assert "disarmed" in status and "on ground" in status and "battery" in status and "energy used" in status
    assert "mission    item" in status and "complete" in status, status


def test_goto_orbit_and_offboard_from_the_command_line(sitl):
    gcs, tmp, _ = sitl
    assert gcs("arm").returncode == 0
    assert gcs("takeoff", "--altitude", "2").returncode == 0
    lat, lon = (v * 1e-7 for v in e7(2.0, 0.0))
    r = gcs("goto", f"{lat:.7f}", f"{lon:.7f}", "2")
    assert r.returncode == 0 and "arrived: holding" in r.stdout, r.stdout + r.stderr
    r = gcs("orbit", "--radius", "1.5", "--speed", "1", "--turns", "1")
    assert r.returncode == 0 and "orbiting" in r.stdout, r.stderr
    r = gcs("orbit", "--radius", "0.2")
    assert r.returncode == 1 and "radius 0.2 m outside" in r.stderr, r.stderr
    r = gcs("offboard", "--size", "1.5")
    assert r.returncode == 0 and r.stdout.count("reached") == 4, r.stdout + r.stderr
    assert gcs("land").returncode == 0
    log_path = next(tmp.glob("sitl-*.mcap"))
    log = read_log(log_path, ["/vehicle/truth", "/vehicle/status", "/offboard/setpoint"])
    t, p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
    modes, status_t = list(log.array("/vehicle/status", "mode")), log.array("/vehicle/status", "t")
    assert {"ORBIT", "OFFBOARD"} <= set(modes)
    assert np.min(np.linalg.norm(p - (2.0, 0.0, 2.0), axis=1)) < 0.1  # the goto target
    box = p[t >= status_t[modes.index("OFFBOARD")]]
    origin = log.array("/offboard/setpoint", "position")[0, :2]  # where the box starts: the first setpoint
    for corner in ((0.0, 1.5), (1.5, 1.5), (1.5, 0.0), (0.0, 0.0)):  # east, north of it
        assert np.min(np.linalg.norm(box[:, :2] - origin - corner, axis=1)) < 0.25, corner  # the station: 0.2
