"""Mission features beyond the paper's square: DO_JUMP, NAV_LOITER_TIME, the ArduPilot home row,
resume from an item, the minimum-jerk reference, and the commander's pause/resume and current item."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import commander as cmdr
from autopilot import mission as m
from autopilot.commander import Commander
from autopilot.mission import MissionError, MissionItem
from autopilot.msgs import VehicleState
from autopilot.navigator import MIN_JERK_PEAK_ACCEL, MIN_JERK_PEAK_SPEED, NavigatorConfig, Plan
from autopilot.params import ParamStore
from test_navigator import CFG, HOME, PROJ, REL, land, plan_of, speed, takeoff, wp


def jump(seq, target, repeat):
    return MissionItem(seq, m.FRAME_MISSION, m.DO_JUMP, param1=target, param2=repeat)


def loiter(seq, e, n, z, seconds):
    item = wp(seq, e, n, z)
    return MissionItem(seq, REL, m.NAV_LOITER_TIME, param1=seconds, x=item.x, y=item.y, z=z)


def test_do_jump_unrolls_its_loop_and_reports_each_pass():
    items = [takeoff(0, 2.0), wp(1, 2, 0, 2.0), wp(2, 0, 0, 2.0), jump(3, 1, 2), land(4)]
    plan = plan_of(items)
    seqs = [s for s, _ in plan.visits]
    assert seqs == [0, 1, 2, 3, 1, 2, 3, 1, 2, 3, 4]  # two repeats: three passes through 1..2
    times = [t for _, t in plan.visits]
    assert times == sorted(times)
    # Three 2 m legs out and back at 1 m/s after a 2 s climb, then a 2.3 m descent at 0.5 m/s.
    assert plan.end_time - plan.start_time == pytest.approx(2.0 + 6 * 2.0 + 2.3 / 0.5, abs=0.05)


@pytest.mark.parametrize("item, result", [
    (jump(1, 0, -2), m.INVALID_PARAM2),  # -1 is forever; below it is nothing
    (jump(1, 0, 1.5), m.INVALID_PARAM2),
    (jump(1, math.nan, 1), m.INVALID_PARAM1),
    (jump(1, 7, 1), m.INVALID_PARAM1),  # no such item
    (jump(1, 1, 1), m.INVALID_PARAM1),  # itself
    (MissionItem(1, REL, m.NAV_LOITER_TIME, z=2.0), m.INVALID_PARAM1),  # no time
    (MissionItem(1, REL, 31337, z=2.0), m.UNSUPPORTED),
])
def test_bad_items_are_refused_with_the_result_that_names_the_field(item, result):
    with pytest.raises(MissionError) as e:
        m.check_mission([takeoff(0), item])
    assert e.value.result == result


def test_loiter_time_flies_there_and_holds():
    plan = plan_of([takeoff(0, 2.0), loiter(1, 3, 0, 2.0, 4.0)])
    assert plan.item_times[1] == pytest.approx(plan.start_time + 2.0 + 3.0 + 4.0, abs=0.05)
    pos, vel, _ = plan.sample(np.array([plan.item_times[1] - 2.0]))
    np.testing.assert_allclose(pos[0], [3, 0, 2], atol=0.02)
    assert np.allclose(vel, 0)


def test_ardupilot_home_row_is_reached_at_once_without_flying_down():
    home_row = MissionItem(0, m.FRAME_GLOBAL_INT, m.NAV_WAYPOINT, current=1,
                           x=round(HOME[0] * 1e7), y=round(HOME[1] * 1e7), z=HOME[2])
    plan = plan_of([home_row, takeoff(1, 2.0), wp(2, 2, 0, 2.0)])
    assert plan.visits[0] == (0, plan.start_time)
    assert min(s.p1[2] for s in plan.segments) >= 0.0  # never below the start
    assert plan.item_times[1] == pytest.approx(plan.start_time + 2.0, abs=0.05)


def test_resume_from_an_item_keeps_earlier_speed_changes():
    items = [takeoff(0, 2.0), speed(1, 2.0), wp(2, 4, 0, 2.0), wp(3, 4, 4, 2.0)]
    plan = Plan.from_mission(items, PROJ, HOME[2], (4.0, 0.0, 2.0), 0.0, 0.0, CFG, start_seq=3)
    assert [s for s, _ in plan.visits] == [3]
    assert plan.end_time == pytest.approx(4.0 / 2.0, abs=0.02)


def test_minimum_jerk_is_smooth_rests_at_waypoints_and_keeps_limits():
    cfg = NavigatorConfig(trajectory="minimum_jerk", cruise_speed_m_s=1.0, max_accel_m_s2=0.5)
    items = [takeoff(0, 2.0), wp(1, 4, 0, 2.0), wp(2, 4, 4, 2.0), land(3)]
    plan = plan_of(items, cfg=cfg)
    linear = plan_of(items)
    assert [s for s, _ in plan.visits] == [s for s, _ in linear.visits]
    t = np.linspace(plan.start_time, plan.end_time, 20001)
    pos, vel, _ = plan.sample(t)
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(pos, dt, axis=0)[1:-1], vel[1:-1], atol=2e-3)  # v = dp/dt
    assert np.max(np.abs(np.diff(vel, axis=0))) < 1e-3  # no velocity jumps anywhere
    acc = np.gradient(vel, dt, axis=0)
    assert np.max(np.linalg.norm(acc[1:-1], axis=1)) <= 0.5 * 1.01
    assert np.max(np.linalg.norm(vel[:, :2], axis=1)) <= 1.0 + 1e-9
    for seq in (1, 2):  # at rest on each waypoint
        _, v, _ = plan.sample(np.array([plan.item_times[seq]]))
        assert np.allclose(v, 0, atol=1e-9)
    # A 4 m leg is limited by acceleration here: T = sqrt(5.77 * 4 / 0.5) > 1.875 * 4 / 1.
    leg = next(s for s in plan.segments if s.seq == 1)
    assert leg.duration == pytest.approx(max(MIN_JERK_PEAK_SPEED * 4, math.sqrt(MIN_JERK_PEAK_ACCEL * 8)), rel=1e-3)


# ---- commander -------------------------------------------------------------------------------

def state(position=(0.0, 0.0, 0.0)):
    return VehicleState(0.0, tuple(position), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def flying_commander(items, params=None):
    c = Commander(PROJ, params)
    c.update(0.0, state())
    c.set_mission(items)
    assert c.arm() == cmdr.ACCEPTED
    assert c.start_mission() == cmdr.ACCEPTED
    return c


def fly_along(c, until, dt=0.05):
    """Follow the reference exactly (a perfect vehicle) until `until` s."""
    t = c.t
    while t < until and c.plan is not None:
        t += dt
        ref = c.plan.reference(t)
        c.update(t, state(ref.position))


def test_hold_pauses_and_mission_resumes_from_the_current_item():
    items = [takeoff(0, 2.0), wp(1, 3, 0, 2.0), wp(2, 3, 3, 2.0), wp(3, 0, 3, 2.0)]
    c = flying_commander(items)
    fly_along(c, 3.5)  # on the way to item 1
    assert c.mission_seq() == 1
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_LOITER) == cmdr.ACCEPTED
    assert c.mode_name == "HOLD" and c.current_seq == 1
    fly_along(c, 10.0)
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) == cmdr.ACCEPTED
    assert c.mode_name == "MISSION" and c.plan.visits[0][0] == 1  # resumed, not restarted
    fly_along(c, 60.0)
    assert c.reached == [0, 1, 2, 3] and c.mission_complete and c.mode_name == "HOLD"


def test_set_current_jumps_in_flight_and_is_denied_out_of_range():
    items = [takeoff(0, 2.0), wp(1, 3, 0, 2.0), wp(2, 3, 3, 2.0)]
    c = flying_commander(items)
    fly_along(c, 1.0)
    assert c.set_current(5) == cmdr.DENIED
    assert c.set_current(2) == cmdr.ACCEPTED
    assert c.mission_seq() == 2


def test_parameters_shape_the_next_plan():
    params = ParamStore()
    params.set("MIS_TAKEOFF_ALT", 3.5)
    c = Commander(PROJ, params)
    c.update(0.0, state())
    c.arm()
    c.takeoff(math.nan)
    assert c.plan.final_position[2] == pytest.approx(3.5)


def test_datalink_loss_failsafe_is_off_by_default_and_lands_when_asked():
    items = [takeoff(0, 2.0), wp(1, 3, 0, 2.0)]
    c = flying_commander(items)
    fly_along(c, 2.5)
    c.datalink_lost()
    assert c.state == "mission"  # NAV_DLL_ACT 0: nothing happens
    params = ParamStore()
    params.set("NAV_DLL_ACT", 3)
    c = flying_commander(items, params)
    fly_along(c, 2.5)
    c.datalink_lost()
    assert c.state == "land" and c.mode_name == "LAND"


def test_a_waypoint_is_reached_only_if_the_vehicle_stays_within_its_radius_for_its_hold():
    items = [takeoff(0, 2.0), wp(1, 3, 0, 2.0, hold=2.0), wp(2, 3, 3, 2.0)]
    c = flying_commander(items)
    t_end_of_hold = c.plan.item_times[1]
    fly_along(c, t_end_of_hold - 1.0)  # there for the first half of the hold ...
    while c.t < t_end_of_hold + 0.5:  # ... then 1 m off for the rest
        c.update(c.t + 0.05, state(np.array(c.plan.reference(c.t + 0.05).position) + (0.0, 1.0, 0.0)))
    fly_along(c, 60.0)
    assert c.reached == [0, 2] and c.missed == [1]
    assert c.mission_complete


def test_a_waypoint_held_within_its_radius_is_reached_at_the_end_of_its_hold():
    items = [takeoff(0, 2.0), wp(1, 3, 0, 2.0, hold=2.0), wp(2, 3, 3, 2.0)]
    c = flying_commander(items)
    fly_along(c, c.plan.item_times[1] - 0.1)
    assert c.reached == [0]
    fly_along(c, 60.0)
    assert c.reached == [0, 1, 2] and c.missed == []
