"""Navigator: mission items -> piecewise-linear, time-parameterised reference."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.geometry import LocalProjection
from autopilot.mission import MissionItem
from autopilot.msgs import Reference
from autopilot.navigator import HANDLERS, NavigatorConfig, Plan, _Sampled, mavlink_yaw_to_enu

HOME = (47.397742, 8.545594, 488.0)
PROJ = LocalProjection(*HOME)
REL = m.FRAME_GLOBAL_RELATIVE_ALT_INT
AMSL = m.FRAME_GLOBAL_INT
T0 = 10.0
CFG = NavigatorConfig()
TOL = 0.02  # m: lat/lon as deg*1e7 integers quantise positions to about a centimetre


def xy_int(e: float, n: float) -> tuple[int, int]:
    lat, lon, _ = PROJ.to_global((e, n, 0.0))
    return round(lat * 1e7), round(lon * 1e7)


def wp(seq, e, n, z, frame=REL, hold=math.nan, yaw_deg=math.nan):
    x, y = xy_int(e, n)
    return MissionItem(seq, frame, m.NAV_WAYPOINT, param1=hold, param4=yaw_deg, x=x, y=y, z=z)


def takeoff(seq, z=2.0, frame=REL, e=None, n=None, yaw_deg=math.nan):
    x, y = (0, 0) if e is None else xy_int(e, n)
    return MissionItem(seq, frame, m.NAV_TAKEOFF, param4=yaw_deg, x=x, y=y, z=z)


def speed(seq, v):
    return MissionItem(seq, m.FRAME_MISSION, m.DO_CHANGE_SPEED, param1=1.0, param2=v, param3=-1.0)


def land(seq, e=None, n=None):
    x, y = (0, 0) if e is None else xy_int(e, n)
    return MissionItem(seq, REL, m.NAV_LAND, x=x, y=y, z=0.0)


def rtl(seq):
    return MissionItem(seq, m.FRAME_MISSION, m.NAV_RETURN_TO_LAUNCH)


def plan_of(items, start=(0.0, 0.0, 0.0), yaw=0.3, t0=T0, cfg=CFG):
    m.check_mission(items)  # the tests' missions are valid ones
    return Plan.from_mission(items, PROJ, HOME[2], start, yaw, t0, cfg)


SQUARE_CORNERS = [(0, 0), (2, 0), (2, 2), (0, 2), (0, 0)]


def square_items():
    items = [takeoff(0, 2.0), speed(1, 0.5)]
    items += [wp(2 + i, e, n, 2.0) for i, (e, n) in enumerate(SQUARE_CORNERS)]
    items.append(land(len(items)))
    return items


@pytest.fixture
def square():
    return plan_of(square_items())


def moving(plan):
    return [s for s in plan.segments if s.t1 > s.t0]


# ---- geometry, timing, velocities ----------------------------------------------------------------

def test_square_segments_geometry_and_durations(square):
    segs = moving(square)
    # climb, four sides, descent (the first waypoint is on the takeoff point: zero length, zero time)
    assert [s.phase for s in segs] == ["takeoff"] + ["mission"] * 4 + ["land"]
    assert [s.seq for s in segs] == [0, 3, 4, 5, 6, 7]
    climb = segs[0]
    np.testing.assert_allclose(climb.p0, (0, 0, 0), atol=1e-12)
    np.testing.assert_allclose(climb.p1, (0, 0, 2), atol=1e-12)
    assert climb.duration == pytest.approx(2.0 / CFG.climb_speed_m_s)
    for s, (a, b) in zip(segs[1:5], zip(SQUARE_CORNERS, SQUARE_CORNERS[1:])):
        np.testing.assert_allclose(s.p0, (*a, 2.0), atol=TOL)
        np.testing.assert_allclose(s.p1, (*b, 2.0), atol=TOL)
        assert s.duration == pytest.approx(2.0 / 0.5, abs=0.05)
        length = np.linalg.norm(np.subtract(s.p1, s.p0))
        assert s.duration == pytest.approx(length / 0.5, rel=1e-9)
    descent = segs[5]
    np.testing.assert_allclose(descent.p1, (0, 0, -CFG.land_sink_m), atol=TOL)
    assert descent.duration == pytest.approx((2.0 + CFG.land_sink_m) / CFG.land_speed_m_s)
    # chained: each segment starts where and when the previous ended
    for a, b in zip(square.segments, square.segments[1:]):
        assert b.t0 == a.t1
        assert b.p0 == a.p1


def test_square_item_times_and_end(square):
    want = {0: 12.0, 1: 12.0, 2: 12.0, 3: 16.0, 4: 20.0, 5: 24.0, 6: 28.0, 7: 28.0 + 2.3 / 0.5}
    assert set(square.item_times) == set(want)
    for seq, t in want.items():
        assert square.item_times[seq] == pytest.approx(t, abs=0.1), seq
    assert square.end_time == pytest.approx(want[7], abs=0.1)
    assert square.end_time == square.item_times[7]
    assert square.start_time == T0


def test_square_velocities_constant_and_jump_at_corners(square):
    t = np.array([11.0, 14.0, 18.0, 22.0, 26.0, 30.0])
    _, vel, _ = square.sample(t)
    want = [(0, 0, 1), (0.5, 0, 0), (0, 0.5, 0), (-0.5, 0, 0), (0, -0.5, 0), (0, 0, -0.5)]
    np.testing.assert_allclose(vel, want, atol=5e-3)
    # the velocity reference jumps at a corner: right-continuous (next side's velocity at the corner)
    corner = square.item_times[3]
    _, v, _ = square.sample(np.array([corner - 1e-6, corner]))
    np.testing.assert_allclose(v[0], (0.5, 0, 0), atol=5e-3)
    np.testing.assert_allclose(v[1], (0, 0.5, 0), atol=5e-3)


def test_positions_continuous_and_velocity_is_derivative(square):
    t = np.linspace(square.start_time, square.end_time, 4001)
    pos, vel, _ = square.sample(t)
    dt = t[1] - t[0]
    assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) <= 1.0 * dt * 1.001
    mid = 0.5 * (t[1:] + t[:-1])
    fd = np.diff(pos, axis=0) / dt
    _, vmid, _ = square.sample(mid)
    # away from corners the finite difference equals the velocity reference
    corners = np.array([s.t1 for s in square.segments])
    away = np.min(np.abs(mid[:, None] - corners[None, :]), axis=1) > dt
    np.testing.assert_allclose(fd[away], vmid[away], atol=1e-6)


def test_square_positions_at_times(square):
    pos, _, _ = square.sample(np.array([11.0, 14.0, 20.0, 30.0]))
    np.testing.assert_allclose(pos, [(0, 0, 1), (1, 0, 2), (2, 2, 2), (0, 0, 2 - 0.5 * 2)], atol=TOL)


# ---- hold, yaw, speed ------------------------------------------------------------------------------

def test_hold_time():
    items = [takeoff(0, 2.0), wp(1, 2, 0, 2.0, hold=3.0), wp(2, 2, 2, 2.0), land(3)]
    plan = plan_of(items)
    assert plan.item_times[1] == pytest.approx(2.0 + 2.0 + 3.0 + T0, abs=0.05)
    assert plan.item_times[2] == pytest.approx(plan.item_times[1] + 2.0, abs=0.05)
    hold = [s for s in plan.segments if s.seq == 1][-1]
    assert hold.p0 == hold.p1 and hold.duration == pytest.approx(3.0)
    pos, vel, _ = plan.sample(np.array([hold.t0 + 0.5, hold.t0 + 2.5]))
    np.testing.assert_allclose(vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(pos, [(2, 0, 2)] * 2, atol=TOL)
    assert plan.current_seq(hold.t0 + 1.0) == 1
    assert plan.current_seq(hold.t1) == 2


def test_yaw_conversion_values():
    assert mavlink_yaw_to_enu(90.0) == pytest.approx(0.0)  # east
    assert mavlink_yaw_to_enu(0.0) == pytest.approx(math.pi / 2)  # north
    assert mavlink_yaw_to_enu(180.0) == pytest.approx(-math.pi / 2)  # south
    assert abs(mavlink_yaw_to_enu(270.0)) == pytest.approx(math.pi)  # west
    assert mavlink_yaw_to_enu(45.0) == pytest.approx(math.pi / 4)


def test_yaw_held_and_changed_from_segment_start():
    items = [takeoff(0, 2.0), wp(1, 2, 0, 2.0), wp(2, 2, 2, 2.0, yaw_deg=90.0), wp(3, 0, 2, 2.0),
             wp(4, 0, 0, 2.0, yaw_deg=0.0), land(5)]
    plan = plan_of(items, yaw=0.3)
    by_seq = {s.seq: s for s in moving(plan)}
    assert by_seq[0].yaw == pytest.approx(0.3)  # start yaw during takeoff
    assert by_seq[1].yaw == pytest.approx(0.3)  # NaN keeps
    assert by_seq[2].yaw == pytest.approx(0.0)  # param4 = 90 deg -> ENU 0, from the start of the segment
    assert by_seq[3].yaw == pytest.approx(0.0)
    assert by_seq[4].yaw == pytest.approx(math.pi / 2)
    assert by_seq[5].yaw == pytest.approx(math.pi / 2)
    _, _, yaw = plan.sample(np.array([plan.item_times[1] - 1e-3, plan.item_times[1] + 1e-3]))
    np.testing.assert_allclose(yaw, [0.3, 0.0], atol=1e-12)


def test_speed_change_takes_effect_immediately():
    items = [takeoff(0, 2.0), wp(1, 3, 0, 2.0), speed(2, 1.5), wp(3, 3, 3, 2.0), land(4)]
    plan = plan_of(items)
    assert plan.item_times[1] - plan.item_times[0] == pytest.approx(3.0 / CFG.cruise_speed_m_s, abs=0.05)
    assert plan.item_times[2] == plan.item_times[1]
    assert plan.item_times[3] - plan.item_times[2] == pytest.approx(3.0 / 1.5, abs=0.05)
    _, vel, _ = plan.sample(np.array([plan.item_times[2] + 0.5]))
    np.testing.assert_allclose(vel[0], (0, 1.5, 0), atol=0.01)


# ---- frames ----------------------------------------------------------------------------------------

def test_amsl_and_relative_frames_agree():
    rel = plan_of([takeoff(0, 3.0), wp(1, 4, -1, 5.0), land(2)])
    amsl = plan_of([takeoff(0, HOME[2] + 3.0, frame=AMSL), wp(1, 4, -1, HOME[2] + 5.0, frame=AMSL),
                    land(2)])
    for a, b in zip(rel.segments, amsl.segments):
        np.testing.assert_allclose(a.p1, b.p1, atol=1e-9)
        assert a.t1 == pytest.approx(b.t1)
    wp_seg = [s for s in rel.segments if s.seq == 1][0]
    np.testing.assert_allclose(wp_seg.p1, (4, -1, 5), atol=TOL)
    # legacy float frames too
    amsl0 = plan_of([MissionItem(0, m.FRAME_GLOBAL, m.NAV_TAKEOFF, z=HOME[2] + 3.0), land(1)])
    assert amsl0.segments[0].p1[2] == pytest.approx(3.0)


def test_home_altitude_is_subtracted_not_projection_altitude():
    # the projection's own altitude must not leak in: home_alt_amsl is what AMSL items are relative to
    items = [takeoff(0, 510.0, frame=AMSL), land(1)]
    plan = Plan.from_mission(items, PROJ, 500.0, (0, 0, 0), 0.0, 0.0, CFG)
    assert plan.segments[0].p1[2] == pytest.approx(10.0)


# ---- takeoff ---------------------------------------------------------------------------------------

def test_takeoff_without_altitude_uses_default():
    for z in (0.0, -5.0):
        plan = plan_of([takeoff(0, z), land(1)])
        assert plan.segments[0].p1[2] == pytest.approx(CFG.takeoff_altitude_m)
    cfg = NavigatorConfig(takeoff_altitude_m=4.0, climb_speed_m_s=2.0)
    plan = plan_of([takeoff(0, 0.0), land(1)], cfg=cfg)
    assert plan.segments[0].p1[2] == pytest.approx(4.0)
    assert plan.item_times[0] == pytest.approx(T0 + 2.0)


def test_takeoff_from_start_position_then_to_its_position():
    plan = plan_of([takeoff(0, 3.0, e=4.0, n=3.0), land(1)], start=(1.0, -1.0, 0.05))
    climb, leg = plan.segments[0], plan.segments[1]
    np.testing.assert_allclose(climb.p0, (1, -1, 0.05))
    np.testing.assert_allclose(climb.p1, (1, -1, 3.0))
    assert climb.phase == leg.phase == "takeoff" and climb.seq == leg.seq == 0
    np.testing.assert_allclose(leg.p1, (4, 3, 3), atol=TOL)
    assert leg.duration == pytest.approx(5.0 / CFG.cruise_speed_m_s, abs=0.05)
    assert plan.item_times[0] == pytest.approx(leg.t1)


def test_implicit_takeoff_when_on_ground():
    items = [speed(0, 2.0), wp(1, 4, 0, 3.0), land(2)]
    plan = plan_of(items, start=(0.0, 0.0, 0.1))
    climb = plan.segments[0]
    assert climb.phase == "takeoff" and climb.seq == 1
    np.testing.assert_allclose(climb.p0, (0, 0, 0.1))
    np.testing.assert_allclose(climb.p1, (0, 0, 3.0))
    assert climb.duration == pytest.approx(2.9 / CFG.climb_speed_m_s)
    leg = plan.segments[1]
    assert leg.phase == "mission" and leg.seq == 1
    np.testing.assert_allclose(leg.p1, (4, 0, 3), atol=TOL)
    assert leg.duration == pytest.approx(4.0 / 2.0, abs=0.05)
    assert plan.phase(T0 + 1.0) == "takeoff" and plan.current_seq(T0 + 1.0) == 1


def test_no_implicit_takeoff_when_airborne():
    plan = plan_of([wp(0, 4, 0, 3.0), land(1)], start=(0.0, 0.0, 3.0))
    assert plan.segments[0].phase == "mission"
    np.testing.assert_allclose(plan.segments[0].p1, (4, 0, 3), atol=TOL)
    assert all(s.phase != "takeoff" for s in plan.segments)


# ---- land, RTL, end of plan ------------------------------------------------------------------------

def test_land_at_position_goes_there_first():
    plan = plan_of([takeoff(0, 2.0), land(1, e=3.0, n=0.0)])
    leg, descent = plan.segments[1], plan.segments[2]
    assert leg.phase == descent.phase == "land"
    np.testing.assert_allclose(leg.p1, (3, 0, 2), atol=TOL)
    np.testing.assert_allclose(descent.p1, (3, 0, -CFG.land_sink_m), atol=TOL)
    assert descent.duration == pytest.approx(2.3 / CFG.land_speed_m_s)
    assert plan.end_time == pytest.approx(T0 + 2.0 + 3.0 + 4.6, abs=0.05)


def test_land_within_5cm_descends_in_place():
    plan = plan_of([takeoff(0, 2.0), wp(1, 1.0, 1.0, 2.0), land(2, e=1.02, n=1.02)])
    land_segs = [s for s in plan.segments if s.phase == "land"]
    assert len(land_segs) == 1
    np.testing.assert_allclose(land_segs[0].p0[:2], land_segs[0].p1[:2])


def test_rtl_returns_above_home_at_cruise_speed_then_lands():
    items = [takeoff(0, 3.0), speed(1, 0.5), wp(2, 4, 3, 3.0), rtl(3), wp(4, 9, 9, 9.0)]
    plan = plan_of(items)
    ret, descent = [s for s in plan.segments if s.seq == 3]
    np.testing.assert_allclose(ret.p0, (4, 3, 3), atol=TOL)
    np.testing.assert_allclose(ret.p1, (0, 0, 3), atol=TOL)
    assert ret.duration == pytest.approx(5.0 / CFG.cruise_speed_m_s, abs=0.05)
    np.testing.assert_allclose(descent.p1, (0, 0, -CFG.land_sink_m))
    assert descent.duration == pytest.approx(3.3 / CFG.land_speed_m_s)
    assert plan.end_time == pytest.approx(plan.item_times[3])
    assert 4 not in plan.item_times  # nothing is flown after landing
    assert plan.phase(plan.end_time - 1.0) == "land"


def test_no_land_ends_holding_at_last_waypoint():
    plan = plan_of([takeoff(0, 2.0), wp(1, 3, 0, 2.0), speed(2, 3.0)])
    assert plan.end_time == pytest.approx(plan.item_times[2])
    assert plan.end_time == pytest.approx(T0 + 2.0 + 3.0, abs=0.05)
    pos, vel, _ = plan.sample(np.array([plan.end_time, plan.end_time + 100.0]))
    np.testing.assert_allclose(pos, [(3, 0, 2)] * 2, atol=TOL)
    np.testing.assert_allclose(vel, 0.0)


def test_empty_mission_holds_at_start():
    plan = plan_of([], start=(1.0, 2.0, 0.0), yaw=0.7)
    pos, vel, yaw = plan.sample(np.array([0.0, T0, T0 + 5.0]))
    np.testing.assert_allclose(pos, [(1, 2, 0)] * 3)
    np.testing.assert_allclose(vel, 0.0)
    np.testing.assert_allclose(yaw, 0.7)
    assert plan.end_time == T0


# ---- clamping, sample vs reference, phases ---------------------------------------------------------

def test_clamps_before_start_and_after_end(square):
    pos, vel, yaw = square.sample(np.array([0.0, T0 - 1.0, square.end_time + 1.0, 1e6]))
    np.testing.assert_allclose(pos[:2], [(0, 0, 0)] * 2, atol=1e-12)
    np.testing.assert_allclose(pos[2:], [(0, 0, -CFG.land_sink_m)] * 2, atol=TOL)
    np.testing.assert_allclose(vel, 0.0)
    np.testing.assert_allclose(yaw, 0.3)
    # at the start the climb has begun
    _, v, _ = square.sample(np.array([T0]))
    np.testing.assert_allclose(v[0], (0, 0, CFG.climb_speed_m_s))


def test_sample_matches_reference_at_random_times(square):
    rng = np.random.default_rng(1)
    times = rng.uniform(T0 - 5.0, square.end_time + 5.0, 200)
    pos, vel, yaw = square.sample(times)
    assert pos.shape == (200, 3) and vel.shape == (200, 3) and yaw.shape == (200,)
    for k, t in enumerate(times):
        ref = square.reference(t)
        assert isinstance(ref, Reference)
        assert ref.t == t
        np.testing.assert_allclose(ref.position, pos[k], atol=1e-12)
        np.testing.assert_allclose(ref.velocity, vel[k], atol=1e-12)
        assert ref.yaw == yaw[k]
        # and both against an independent per-segment evaluation
        seg = next((s for s in square.segments if s.t0 <= t < s.t1), None)
        if seg is not None:
            want = np.add(seg.p0, np.multiply(seg.velocity, t - seg.t0))
            np.testing.assert_allclose(pos[k], want, atol=1e-9)
            np.testing.assert_allclose(vel[k], seg.velocity, atol=1e-12)


def test_phases_and_current_seq(square):
    assert square.phase(0.0) == "takeoff"
    assert square.phase(T0 + 1.0) == "takeoff" and square.current_seq(T0 + 1.0) == 0
    assert square.phase(13.0) == "mission" and square.current_seq(13.0) == 3
    assert square.current_seq(17.0) == 4
    assert square.current_seq(27.9) == 6
    assert square.phase(28.5) == "land" and square.current_seq(28.5) == 7
    assert square.phase(square.end_time + 10.0) == "land"
    assert square.current_seq(square.end_time + 10.0) == 7


@pytest.mark.parametrize("trajectory", ["linear", "minimum_jerk", "minimum_snap"])
def test_horizon_is_the_general_sampling_to_the_bit(trajectory):
    """Plan.horizon's one-segment case must give what sample()/derivatives() give, bit for bit (the
    flights must not change), across corners, holds, the start and the end."""
    plan = plan_of(square_items(), cfg=NavigatorConfig(trajectory=trajectory))
    shared = 0
    for t in np.arange(T0 - 1.0, plan.end_time + 1.0, 0.0125):
        got, want = plan.horizon(t, 20, 0.05), _Sampled.horizon(plan, t, 20, 0.05)
        assert (got.t, got.dt, got.active) == (want.t, want.dt, want.active)
        for name in ("position", "velocity", "acceleration", "jerk", "yaw"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), (t, name)
            assert not a.flags.writeable
        shared += got.velocity is plan.horizon(t + 0.0125, 20, 0.05).velocity
    if trajectory == "linear":
        assert shared > 0  # the one-segment case was taken


@pytest.mark.benchmark
def test_sample_speed():
    plan = plan_of(square_items())
    times = np.linspace(15.0, 17.0, 21)
    for _ in range(200):
        plan.sample(times)
    n = 2000
    t = time.perf_counter()
    for _ in range(n):
        plan.sample(times)
    us = (time.perf_counter() - t) / n * 1e6
    print(f"Plan.sample with 21 times: {us:.1f} us per call")
    assert us < 300.0  # generous: the target is < 30 us, this only catches a non-vectorised regression


def test_one_handler_for_each_command_an_upload_accepts():
    assert set(HANDLERS) == set(m.SUPPORTED_COMMANDS)


# ---- PX4's other mission items and limits ------------------------------------------------------------

def item(seq, command, frame=m.FRAME_MISSION, e=None, n=None, z=0.0, **params):
    x, y = (0, 0) if e is None else xy_int(e, n)
    return MissionItem(seq, frame, command, x=x, y=y, z=z, **params)


def test_delays_hold_where_the_vehicle_is():
    for command in (m.NAV_DELAY, m.CONDITION_DELAY):
        plan = plan_of([takeoff(0, 2.0), wp(1, 2, 0, 2.0), item(2, command, param1=3.0), wp(3, 2, 2, 2.0)])
        t_delay, t_next = plan.item_times[2], plan.item_times[3]  # when each is done
        pos, vel, _ = plan.sample(np.linspace(plan.item_times[1], plan.item_times[1] + 2.99, 7))
        assert np.allclose(pos, (2.0, 0.0, 2.0), atol=TOL) and np.allclose(vel, 0.0)
        assert t_delay - plan.item_times[1] == pytest.approx(3.0, abs=0.01)
        assert t_next - t_delay == pytest.approx(2.0, abs=0.01)  # then 2 m at 1 m/s


def test_loiter_turns_circle_the_centre_and_loiter_unlim_holds_forever():
    plan = plan_of([takeoff(0, 2.0), item(1, m.NAV_LOITER_TURNS, REL, 3, 0, 2.0, param1=2, param3=1.5),
                    item(2, m.NAV_LOITER_UNLIM, REL, 0, 0, 2.0), wp(3, 5, 5, 2.0)])
    t = np.linspace(plan.item_times[0], plan.item_times[1], 400)  # to the centre, out to the circle, 2 turns
    pos, _, _ = plan.sample(t)
    circling = np.linalg.norm(pos[:, :2] - (3.0, 0.0), axis=1)
    assert np.mean(np.abs(circling - 1.5) < 0.05) > 0.6  # a 36-gon's sides come within 3 cm of the circle
    assert plan.item_times[1] - plan.item_times[0] == pytest.approx(3.0 + 1.5 + 2 * 36 * 3.0 * math.sin(math.pi / 36),
                                                                    abs=0.05)
    assert plan.end_time == math.inf and 3 not in plan.item_times  # the item after the loiter waits
    assert plan.reference(1e6).position == pytest.approx((0.0, 0.0, 2.0), abs=TOL)


def test_condition_yaw_turns_in_place_and_an_roi_is_faced():
    plan = plan_of([takeoff(0, 2.0), item(1, m.CONDITION_YAW, param1=180.0, param2=45.0, param4=0)])
    assert plan.final_yaw == pytest.approx(mavlink_yaw_to_enu(180.0), abs=1e-6)
    assert plan.end_time - plan.item_times[1] == pytest.approx(0.0, abs=0.01)
    turn = plan.end_time - plan.segments[0].t1
    assert turn == pytest.approx(abs(mavlink_yaw_to_enu(180.0) - 0.3) / math.radians(45.0), rel=0.01)
    roi = plan_of([takeoff(0, 2.0), item(1, m.DO_SET_ROI_LOCATION, REL, 0, 10, 0.0), wp(2, 3, 0, 2.0),
                   item(3, m.DO_SET_ROI_NONE), wp(4, 3, 3, 2.0, yaw_deg=90.0)])
    assert roi.reference(roi.item_times[2] - 0.01).yaw == pytest.approx(math.atan2(10, -3), abs=1e-3)
    assert roi.final_yaw == pytest.approx(0.0, abs=1e-6)  # ROI cleared: the waypoint's yaw (east)


def test_do_jump_forever_and_markers_and_camera_items():
    items = [takeoff(0, 2.0), wp(1, 1, 0, 2.0), item(2, m.DO_LAND_START),
             item(3, mavlink_cmd("IMAGE_START_CAPTURE"), param3=1), wp(4, 0, 0, 2.0),
             item(5, m.DO_JUMP, param1=1, param2=-1)]
    plan = plan_of(items)
    from autopilot.navigator import MAX_VISITS
    assert len(plan.visits) >= MAX_VISITS and plan.end_time - plan.start_time > 3600  # hours of laps


def mavlink_cmd(name):
    return getattr(m.mavlink, f"MAV_CMD_{name}")


def test_speed_limits_rtl_altitude_and_first_waypoint_distance():
    fast = NavigatorConfig(max_xy_speed_m_s=2.0, max_up_m_s=0.5)
    plan = plan_of([takeoff(0, 2.0), speed(1, 8.0), wp(2, 10, 0, 2.0), wp(3, 10, 0, 4.0)], cfg=fast)
    assert plan.item_times[2] - plan.item_times[1] == pytest.approx(10 / 2.0, abs=0.01)  # MPC_XY_VEL_MAX
    assert plan.item_times[3] - plan.item_times[2] == pytest.approx(2 / 0.5, abs=0.01)  # MPC_Z_VEL_MAX_UP
    high = NavigatorConfig(rtl_altitude_m=5.0)
    plan = plan_of([takeoff(0, 2.0), wp(1, 3, 0, 2.0), rtl(2)], cfg=high)
    assert max(s.p1[2] for s in plan.segments) == pytest.approx(5.0)  # climbed to RTL_RETURN_ALT first
    with pytest.raises(m.MissionError, match="MIS_DIST_1WP"):
        plan_of([takeoff(0, 2.0), wp(1, 50, 0, 2.0)], cfg=NavigatorConfig(first_wp_max_dist_m=20.0))


def test_reference_states_tick_after_tick_are_a_fresh_computation():
    """The NMPC's ReferenceStates keeps one buffer and rewrites the velocity and attitude columns only
    when the navigator's rows or the attitude's sign change: over a square whose legs each face their
    own way (corners, the shared rows of constant-velocity segments, yaw changes, the vehicle's
    quaternion flipping sign) every tick's states are what a fresh computation gives, bit for bit, and
    its attitude is the one nearest the vehicle's."""
    from autopilot.control.reference import ReferenceStates, reference_states

    items = [takeoff(0, 2.0), speed(1, 2.0)]
    items += [wp(2 + i, e, n, 2.0, yaw_deg=90.0 * i) for i, (e, n) in enumerate(SQUARE_CORNERS)]
    plan = plan_of(items + [land(len(items))])
    states, rng = ReferenceStates(), np.random.default_rng(5)
    flips = 0
    for k, t in enumerate(np.arange(T0, plan.end_time + 1.0, 0.01)):
        horizon = plan.horizon(float(t), 20, 0.05)
        q_now = np.array([1.0, 0.0, 0.0, 0.0]) * (-1.0 if (k // 7) % 2 else 1.0) + rng.normal(0.0, 0.01, 4)
        got, want = states(horizon, q_now), reference_states(horizon, q_now)
        assert got.tobytes() == want.tobytes(), t
        flips += got[0, 6] < 0.0
        assert got[0, 6] * q_now[0] + got[0, 9] * q_now[3] >= 0.0
    assert flips > 0
