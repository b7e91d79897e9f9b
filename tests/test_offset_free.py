"""Offset-free tracking in SITL: the simulated vehicle is 15% heavier than the autopilot's model."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME
from autopilot.logging.reader import read_log
from sitl.ground.mission_file import save_plan
from tests.test_sitl import fly

pytestmark = pytest.mark.sitl
HOLD_S = 8.0


@pytest.fixture(scope="module")
def hover_plan(tmp_path_factory):
    lat, lon = (int(round(v * 1e7)) for v in DEFAULT_HOME[:2])
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=2.0, x=lat, y=lon),
             m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, param1=HOLD_S, x=lat, y=lon, z=2.0),
             m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=lat, y=lon)]
    path = tmp_path_factory.mktemp("hover") / "hover.plan"
    save_plan(path, items, DEFAULT_HOME)
    return path


def steady_state_error(log_path) -> tuple[float, np.ndarray]:
    """Mean position error and disturbance estimate over the last 3 s of the hold."""
    log = read_log(log_path)
    ref_t, ref_p = log.array("/reference", "t"), log.array("/reference", "position")
    ref_v = log.array("/reference", "velocity")
    holding = (np.linalg.norm(ref_v, axis=1) == 0) & (np.abs(ref_p[:, 2] - 2.0) < 1e-9)
    t_end = ref_t[holding][-1]
    window = holding & (ref_t > t_end - 3.0)
    truth_t, truth_p = log.array("/vehicle/truth", "t"), log.array("/vehicle/truth", "position")
    truth = np.column_stack([np.interp(ref_t[window], truth_t, truth_p[:, i]) for i in range(3)])
    error = np.linalg.norm(truth - ref_p[window], axis=1).mean()
    status_t = log.array("/nmpc/status", "t")
    in_window = (status_t > t_end - 3.0) & (status_t <= t_end)
    force = log.array("/nmpc/status", "disturbance_n")[in_window].mean(axis=0)
    return float(error), force


def test_mass_error_leaves_no_steady_state_offset(hover_plan, tmp_path):
    # On the true state in the ideal world: this tests the controller against the one model error it
    # is given (the EKF and the realistic world have their own tests).
    with_estimate = fly(hover_plan, tmp_path / "on.mcap", "--mass-scale", "1.15", "--estimator", "truth",
                        "--world", "ideal")
    without = fly(hover_plan, tmp_path / "off.mcap", "--mass-scale", "1.15", "--no-disturbance-estimate",
                  "--estimator", "truth", "--world", "ideal")
    assert with_estimate.returncode == 0 and without.returncode == 0, with_estimate.stderr + without.stderr
    error_on, force = steady_state_error(tmp_path / "on.mcap")
    error_off, _ = steady_state_error(tmp_path / "off.mcap")
    assert error_on < 0.02, error_on
    assert error_off > 0.05, error_off  # the test can fail: without the estimate the offset is there
    # 15% more mass is 0.15 * 9.81 N more weight: the estimate finds it (downward force).
    assert force[2] == pytest.approx(-0.15 * 9.81, rel=0.1)
