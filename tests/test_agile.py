"""Agile references: the minimum-snap trajectory (QP_TRAJ_TYPE = 2), the tilt-limit parameter and the
agile bundled missions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.control import ocp
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.navigator import NavigatorConfig, Plan, config_from_params, minimum_snap_coefficients
from autopilot.params import ParamStore
from sitl.ground.mission_file import load_mission
from sitl.tools import make_missions

BUNDLED = Path(__file__).resolve().parents[1] / "mission_files"
AGILE = ("lemniscate", "circle_fast", "square_3x", "helical_3x", "crop_3x")
SNAP = NavigatorConfig(trajectory="minimum_snap", max_accel_m_s2=8.0, max_jerk_m_s3=40.0)


def plan_of(name, config):
    items = load_mission(BUNDLED / f"{name}.plan").items
    return Plan.from_mission(items, LocalProjection(*DEFAULT_HOME), DEFAULT_HOME[2], np.zeros(3), 0.0, 0.0, config)


@pytest.mark.parametrize("name", AGILE)
def test_agile_files_are_what_the_generator_writes(name, tmp_path):
    make_missions.write_all(tmp_path)
    for ext in ("plan", "waypoints"):
        assert (tmp_path / f"{name}.{ext}").read_text() == (BUNDLED / f"{name}.{ext}").read_text()


def test_agile_geometry_and_speeds():
    plans = {name: plan_of(name, NavigatorConfig()) for name in AGILE}
    t = np.arange(0, plans["lemniscate"].end_time, 0.01)
    pos, vel, _ = plans["lemniscate"].sample(t)
    mission = np.array([plans["lemniscate"].phase(ti) == "mission" for ti in t])
    np.testing.assert_allclose(np.ptp(pos[mission], axis=0), [8.0, 4.0, 0.0], atol=0.05)
    assert pos[mission, 2].min() == pytest.approx(2.5)
    assert np.linalg.norm(vel[mission], axis=1).max() == pytest.approx(5.0)
    pos, _, _ = plans["circle_fast"].sample(np.arange(4, plans["circle_fast"].end_time - 6, 0.01))
    assert np.hypot(pos[:, 0], pos[:, 1]).max() == pytest.approx(3.0, abs=0.01)  # 1e-7 deg lat/lon
    for base in ("square", "helical", "crop"):  # three times the paper's speed: a third of the cruise time
        slow, fast = plan_of(base, NavigatorConfig()), plans[f"{base}_3x"]
        s_slow = next(it.param2 for it in load_mission(BUNDLED / f"{base}.plan").items if it.command == m.DO_CHANGE_SPEED)
        s_fast = next(it.param2 for it in load_mission(BUNDLED / f"{base}_3x.plan").items if it.command == m.DO_CHANGE_SPEED)
        assert s_fast == pytest.approx(3 * s_slow) and fast.end_time < slow.end_time


def test_minimum_snap_pieces_by_hand():
    """One piece rest to rest is the 7th-order smoothstep 35 t^4 - 84 t^5 + 70 t^6 - 20 t^7."""
    c = minimum_snap_coefficients([[0, 0, 0], [1, 0, 0]], [1.0])
    np.testing.assert_allclose(c[0, 0], [0, 0, 0, 0, 35, -84, 70, -20], atol=1e-9)
    # Two pieces: through the middle point, continuous to the 6th derivative there.
    T = np.array([1.0, 2.0])
    c = minimum_snap_coefficients([[0, 0, 0], [1, 1, 0], [3, 0, 1]], T)
    from autopilot.navigator import _FALLING
    for d in range(7):
        left = (c[0] * _FALLING[d]).sum(axis=1) / T[0] ** d
        right = c[1][:, d] * _FALLING[d][d] / T[1] ** d
        np.testing.assert_allclose(left, right, atol=1e-8)


@pytest.mark.parametrize("name", ["lemniscate", "helical_3x", "circle_fast"])
def test_minimum_snap_is_continuous_passes_the_waypoints_and_keeps_the_limits(name):
    linear, plan = plan_of(name, NavigatorConfig()), plan_of(name, SNAP)
    dt = 0.002
    t = np.arange(plan.start_time, plan.end_time, dt)
    pos, vel, _ = plan.sample(t)
    acc, jerk = plan.derivatives(t)
    mission = np.array([s.poly is not None for s in (plan._segment_at(ti) for ti in t)])
    # smooth through every corner: no step in velocity or acceleration inside the run
    assert np.abs(np.diff(vel[mission], axis=0)).max() < 9.0 * dt * 1.05
    assert np.abs(np.diff(acc[mission], axis=0)).max() < 40.0 * dt * 1.05
    # the derivatives are the position's
    np.testing.assert_allclose(np.gradient(pos[mission], dt, axis=0)[2:-2], vel[mission][2:-2], atol=1e-3)
    np.testing.assert_allclose(np.gradient(vel[mission], dt, axis=0)[2:-2], acc[mission][2:-2], atol=1e-2)
    # within the speed, acceleration and jerk limits
    assert np.linalg.norm(vel[mission], axis=1).max() <= 5.0 * 1.001
    assert np.linalg.norm(acc[mission], axis=1).max() <= 8.0 * 1.001
    assert np.linalg.norm(jerk[mission], axis=1).max() <= 40.0 * 1.01
    # every waypoint is passed, in order, at its item time
    assert sorted(plan.item_times) == sorted(linear.item_times)
    for seq, t_item in linear.item_times.items():
        np.testing.assert_allclose(plan.reference(plan.item_times[seq]).position,
                                   linear.reference(t_item).position, atol=1e-6)


def test_trajectory_and_jerk_parameters_shape_the_plan():
    params = ParamStore()
    params.set("QP_TRAJ_TYPE", 2)
    params.set("MPC_JERK_AUTO", 12.0)
    config = config_from_params(params)
    assert config.trajectory == "minimum_snap" and config.max_jerk_m_s3 == 12.0


def test_tilt_limit_parameter_sets_the_path_bound():
    params = ParamStore()
    base = ocp.OcpConfig()
    assert ocp.with_params(base, params) == base  # the default flies as before
    params.set("QP_TILT_MAX", 60.0)
    lo, hi = ocp.path_bounds(ocp.with_params(base, params))
    assert hi[3] == hi[4] == pytest.approx(math.sin(math.radians(30.0)))
    with pytest.raises(Exception, match="outside"):
        params.set("QP_TILT_MAX", 70.0)
