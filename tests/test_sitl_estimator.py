"""The EKF in the closed loop: `quadpilot fly` on simulated sensors, judged from the MCAP log.

Cost: three flights in the default run (the rtk square, which test_sitl.py's tests read too, a 25 s
mission with a GNSS dropout, the crop mission on gps), about 100 s here. The gps profile's "every
bundled mission lands" is crop in the default run (the longest mission, 15 items; the square's
geometry is flown by the rtk test) and all three missions under `-m benchmark`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from autopilot import mission as m  # noqa: E402
from autopilot.geometry import DEFAULT_HOME, LocalProjection  # noqa: E402
from autopilot.logging.reader import read_log  # noqa: E402
from sitl.ground.mission_file import load_mission, save_plan  # noqa: E402
from sitl.tools import summary  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "mission_files"

pytestmark = pytest.mark.sitl


def fly(mission: Path, log: Path, *extra: str, timeout: float = 400) -> Path:
    result = subprocess.run([sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(log), *extra],
                            cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "estimator error" in result.stdout
    return log


def estimate_error(log):
    """Times, position error norm and attitude error (deg) of /estimator/state against /vehicle/truth."""
    t_est, t_true = log.array("/estimator/state", "t"), log.array("/vehicle/truth", "t")
    common, i_true, i_est = np.intersect1d(np.round(t_true, 6), np.round(t_est, 6), return_indices=True)
    dp = log.array("/estimator/state", "position")[i_est] - log.array("/vehicle/truth", "position")[i_true]
    dot = np.abs(np.sum(log.array("/estimator/state", "quaternion")[i_est]
                        * log.array("/vehicle/truth", "quaternion")[i_true], axis=1))
    return common, np.linalg.norm(dp, axis=1), np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0)))


def lands_with_every_item(log, mission: Path) -> None:
    assert not log.truncated
    assert log.topics["/mission/current"][-1]["state"] == "landed"
    assert log.topics["/actuator/command"][-1]["armed"] is False
    assert max(log.array("/vehicle/truth", "position")[-50:, 2]) < 0.05
    reached = [int(e["text"].split()[2]) for e in log.topics["/events"] if e["text"].startswith("Mission item ")]
    assert reached == list(range(len(load_mission(mission).items)))


@pytest.fixture(scope="module")
def rtk_square(fly_once):
    """The square on rtk sensors, seed 0: fly's defaults, so test_sitl's square flight, flown once for
    both files (conftest's fly_once); the log's metadata says the defaults still are rtk and seed 0."""
    log_path, result = fly_once(MISSIONS / "square.plan")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "estimator error" in result.stdout
    log = read_log(log_path)
    meta = log.metadata["quadpilot"]
    assert "--sensors rtk" in meta["sim_args"] and meta["seed"] == "0", meta
    return log


def test_rtk_square_meets_the_estimation_and_tracking_targets(rtk_square):
    log = rtk_square
    lands_with_every_item(log, MISSIONS / "square.plan")
    t, pos_err, att_err = estimate_error(log)
    mission = summary.phase_at(log, t) == "mission"
    assert np.sqrt(np.mean(pos_err[mission] ** 2)) <= 0.02
    assert np.sqrt(np.mean(att_err[mission] ** 2)) <= 0.5
    s = summary.figures(log)
    assert s["rmse_m"] <= 0.05  # truth against reference
    assert s["estimator_mission_position_rmse_m"] <= 0.02 and s["estimator_mission_attitude_rmse_deg"] <= 0.5
    assert s["estimator"] == "ekf" and s["estimator_rejected"] == {}


def test_the_estimator_logs_its_innovations_covariance_and_status(rtk_square):
    log = rtk_square
    for sensor in ("gnss_pos", "gnss_vel", "baro", "mag"):
        innov = log.topics[f"/estimator/innovation/{sensor}"]
        assert len(innov) > 100 and all(i["accepted"] for i in innov)
        assert max(i["test_ratio"] for i in innov) < 1.0
    status = log.topics["/estimator/status"]
    assert all(len(s["covariance_diagonal"]) == 16 for s in status)
    assert status[-1]["converged"]
    # 400 Hz state, as the IMU; GNSS at 10 Hz
    assert np.median(np.diff(log.array("/estimator/state", "t"))) == pytest.approx(0.0025)
    assert np.median(np.diff(log.array("/sensors/gnss", "t"))) == pytest.approx(0.1)


def test_arming_waits_for_the_estimator_to_converge(rtk_square):
    events = rtk_square.topics["/events"]
    converged = next(e["t"] for e in events if e["text"].startswith("EKF converged"))
    armed = next(e["t"] for e in events if e["text"] == "Armed")
    initialised = next(e["t"] for e in events if e["text"].startswith("EKF initialised"))
    assert initialised < converged <= armed


def _dropout_mission(path: Path) -> Path:
    """Takeoff to 2 m, an L of two 3 m legs at 0.5 m/s, land: ~20 s of flight, 12 s of it the mission."""
    proj = LocalProjection(*DEFAULT_HOME)

    def at(e, n):
        lat, lon, _ = proj.to_global((e, n, 0.0))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    home = at(0.0, 0.0)
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=2.0, x=home[0], y=home[1]),
             m.MissionItem(1, m.FRAME_MISSION, m.DO_CHANGE_SPEED, param1=1.0, param2=0.5, param3=-1.0),
             m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, x=at(3, 0)[0], y=at(3, 0)[1], z=2.0),
             m.MissionItem(3, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, x=at(3, 3)[0], y=at(3, 3)[1], z=2.0),
             m.MissionItem(4, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=at(3, 3)[0], y=at(3, 3)[1])]
    save_plan(path, items, DEFAULT_HOME)
    return path


DROPOUT_START_S, DROPOUT_S = 6.0, 5.0  # sim time: the mission proper runs from ~4.3 s to ~16 s


def test_a_5_s_gnss_dropout_mid_mission_is_flown_through_and_the_estimate_recovers_within_2_s(tmp_path):
    mission = _dropout_mission(tmp_path / "dropout.plan")
    log = read_log(fly(mission, tmp_path / "dropout.mcap", "--sensors", "rtk",
                       "--fault", f"gnss_dropout@{DROPOUT_START_S:g}:{DROPOUT_S:g}"))
    lands_with_every_item(log, mission)
    end = DROPOUT_START_S + DROPOUT_S
    fix_t = log.array("/sensors/gnss", "t")
    assert not np.any((fix_t >= DROPOUT_START_S) & (fix_t < end))  # the fault happened
    t, pos_err, _ = estimate_error(log)
    phases = summary.phase_at(log, t)
    assert set(phases[(t >= DROPOUT_START_S) & (t < end + 2.0)]) == {"mission"}  # mid-mission
    texts = [e["text"] for e in log.topics["/events"]]
    assert any("dead reckoning" in x for x in texts) and any("position fixes back" in x for x in texts)
    before = pos_err[(t > DROPOUT_START_S - 2.0) & (t < DROPOUT_START_S)]
    during = pos_err[(t >= DROPOUT_START_S) & (t < end)]
    after = pos_err[(t >= end + 2.0) & (phases == "mission")]
    assert before.max() < 0.05 and during.max() < 0.5  # inertial only: drifts, but not far
    assert len(after) > 100 and after.max() <= 0.05, (before.max(), during.max(), after.max())


def _gps_lands(mission: Path, tmp: Path) -> None:
    log = read_log(fly(mission, tmp / f"{mission.stem}-gps.mcap", "--sensors", "gps"))
    lands_with_every_item(log, mission)
    s = summary.figures(log)
    # standard GNSS: metre-level estimate, so metre-level tracking of the truth; the vehicle still
    # flies the mission (against its estimate) and lands
    assert s["estimator_mission_position_rmse_m"] < 3.0
    assert s["estimator_mission_attitude_rmse_deg"] < 2.0


def test_gps_profile_crop_mission_completes_and_lands(tmp_path):
    _gps_lands(MISSIONS / "crop.plan", tmp_path)


@pytest.mark.benchmark
@pytest.mark.parametrize("name", ["square", "crop", "helical"])
def test_gps_profile_every_bundled_mission_completes_and_lands(tmp_path, name):
    start = time.monotonic()
    _gps_lands(MISSIONS / f"{name}.plan", tmp_path)
    print(f"{name} on gps: {time.monotonic() - start:.0f} s wall")
