"""Closed loop, end to end: `quadpilot fly` with real processes and UDP, judged from the MCAP log."""

from __future__ import annotations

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
from autopilot.mavlink.ports import ports
from sitl.ground.mission_file import load_mission, save_plan
from sitl.tools import summary

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "mission_files" / "square.plan"

pytestmark = pytest.mark.sitl


def fly(mission: Path, log: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(log), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def square_flight(tmp_path_factory):
    log = tmp_path_factory.mktemp("square") / "square.mcap"
    result = fly(SQUARE, log)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return log, result.stdout


def test_square_lands_disarmed_with_every_item_reached(square_flight):
    log_path, _ = square_flight
    log = read_log(log_path)
    assert not log.truncated
    progress = log.topics["/mission/current"]
    assert progress[-1]["state"] == "landed"
    assert log.topics["/actuator/command"][-1]["armed"] is False
    assert max(log.array("/vehicle/truth", "position")[-50:, 2]) < 0.05  # on the ground at the end
    n_items = len(load_mission(SQUARE).items)
    reached = [int(e["text"].split()[2]) for e in log.topics["/events"] if e["text"].startswith("Mission item ")]
    assert reached == list(range(n_items))


def test_square_tracking_power_and_solver_figures(square_flight):
    log_path, stdout = square_flight
    s = summary.summarize(log_path)
    assert s["rmse_m"] <= 0.10, s
    assert s["flight_time_s"] > 55  # the whole mission was flown, not a stub of it
    assert s["power_eq8_mean"] > 0 and s["shaft_power_w_mean"] > 0
    assert s["energy_j"] > 0 and s["energy_eq8"] > 0
    # Hovering 1 kg on these rotors costs ~135 W at the shafts: a sanity band, not a tuning target.
    assert 100 < s["shaft_power_w_mean"] < 200
    assert "tracking RMSE" in stdout and str(log_path) in stdout


def test_one_solver_status_per_control_tick(square_flight):
    log = read_log(square_flight[0])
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


def _spray_garbage(stop: threading.Event) -> None:
    """Random bytes and half MAVLink frames at every port a flight of low instance number uses."""
    rng = np.random.default_rng(1)
    targets = [address for i in range(4) for address in (ports(i).sim_address, ports(i).gcs_bind_address)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        while not stop.wait(0.005):
            junk = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
            for address in targets:
                s.sendto(junk, address)
                s.sendto(b"\xfd\xff" + junk[:10], address)


def test_lockstep_runs_are_repeatable_even_under_garbage(tmp_path):
    mission = _short_mission(tmp_path / "short.plan")
    first = fly(mission, tmp_path / "a.mcap", "--seed", "7")
    assert first.returncode == 0, first.stderr[-3000:]
    stop = threading.Event()
    sprayer = threading.Thread(target=_spray_garbage, args=(stop,), daemon=True)
    sprayer.start()
    try:
        second = fly(mission, tmp_path / "b.mcap", "--seed", "7")
    finally:
        stop.set()
        sprayer.join()
    assert second.returncode == 0, second.stderr[-3000:]
    a, b = read_log(tmp_path / "a.mcap"), read_log(tmp_path / "b.mcap")
    for topic, field in [("/vehicle/truth", "position"), ("/vehicle/truth", "quaternion"),
                         ("/control/input", "thrust_n"), ("/power", "energy_j")]:
        np.testing.assert_array_equal(a.array(topic, field), b.array(topic, field), err_msg=topic)
    assert a.topics["/mission/current"][-1]["state"] == "landed"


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
