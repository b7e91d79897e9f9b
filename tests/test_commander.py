"""The commander's transition table, driven in-process with a fake vehicle state (no processes)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from autopilot import commander as cmdr
from autopilot.commander import ACCEPTED, DENIED, FAILED, Commander
from autopilot.mission import MissionItem
from autopilot.msgs import OffboardSetpoint
from test_navigator import PROJ, takeoff, wp

MISSION = [takeoff(0, 2.0), wp(1, 3, 0, 2.0), wp(2, 3, 3, 2.0)]


@dataclass
class FakeState:
    """What the commander reads of a VehicleState."""

    position: tuple = (0.0, 0.0, 0.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    quaternion: tuple = (1.0, 0.0, 0.0, 0.0)


def commander(state="idle", mission=MISSION, **params) -> Commander:
    """A commander in flight state `state` (idle and landed disarmed, the others armed)."""
    c = Commander(PROJ)
    for name, value in params.items():
        c.params.set(name, value)
    c.update(0.0, FakeState())
    c.set_mission(mission)
    if state == "landed":
        c.state = "landed"
    elif state != "idle":
        assert c.arm() == ACCEPTED
        start = {"takeoff": lambda: c.takeoff(math.nan), "mission": c.start_mission}.get(state)
        if start is None:  # hold, land, offboard and orbit are reached from the air
            c.takeoff(math.nan)
            c.offboard_setpoint(setpoint(0.0, position=(0.0, 0.0, 1.0)))
            start = {"hold": c.hold, "land": c.land, "orbit": lambda: c.orbit(*ORBIT),
                     "offboard": lambda: c.set_mode(cmdr.MAIN_OFFBOARD, 0)}[state]
        assert start() == ACCEPTED
        c.update(1.0, FakeState(position=(0.0, 0.0, 1.0)))
    assert c.state == state
    c.drain_notices()
    return c


NAN3 = (math.nan,) * 3
ORBIT = (2.0, 1.0, math.nan, math.nan, math.nan, math.nan, math.nan)  # radius, speed: round where it is


def setpoint(t, position=NAN3, velocity=NAN3, acceleration=NAN3, yaw=math.nan, yaw_rate=math.nan):
    return OffboardSetpoint(t, position, velocity, acceleration, yaw, yaw_rate)


def texts(c: Commander) -> list[str]:
    return [n.text for n in c.drain_notices()]


STATES = [(False, "idle"), (False, "landed")] + [(True, s) for s in ("idle",) + cmdr.FLYING_STATES]


def test_every_event_has_a_row_for_every_state_and_no_row_is_shadowed():
    taken = set()
    for event, rows in cmdr._ROWS.items():
        for armed, state in STATES:
            if event in ("plan_done", "touchdown") and state not in cmdr.FLYING_STATES:
                continue  # the vehicle's own events: update() raises them in flight only
            c = Commander(PROJ)
            c.armed, c.state = armed, state
            matching = [r for r in rows if cmdr.SOURCES[r.source](c)]
            assert matching, (event, armed, state)
            taken.add(id(matching[0]))  # the first matching row is the one taken
    assert taken == {id(r) for r in cmdr.TRANSITIONS}
    assert set(cmdr.MODE_EVENTS) == set(cmdr.MODE_NAMES) and set(cmdr.MODE_EVENTS.values()) <= set(cmdr._ROWS)


def test_rows_lead_where_the_table_says():
    """Each request that the table accepts ends in one of its row's `to` states (or where it was)."""
    requests = {
        "arm": lambda c: c.arm(), "disarm": lambda c: c.disarm(force=True), "takeoff": lambda c: c.takeoff(3.0),
        "land": lambda c: c.land(), "rtl": lambda c: c.return_to_launch(), "hold": lambda c: c.hold(),
        "mission": lambda c: c.start_mission(), "set_current": lambda c: c.set_current(1),
        "change_speed": lambda c: c.change_speed(2.0), "datalink_lost": lambda c: c.datalink_lost(),
        "mode MISSION": lambda c: c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION),
        "mode TAKEOFF": lambda c: c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_TAKEOFF),
        "mode READY": lambda c: c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_READY),
        "mode OFFBOARD": lambda c: c.set_mode(cmdr.MAIN_OFFBOARD, 0),
        "setpoint": lambda c: c._request("setpoint", setpoint(c.t, velocity=(1.0, 0.0, 0.0))),
        "offboard_lost": lambda c: c._request("offboard_lost"),
        "reposition": lambda c: c.reposition(math.nan, math.nan, 3.0, math.nan, math.nan),
        "orbit": lambda c: c.orbit(*ORBIT),
    }
    for state in ("idle", "landed") + cmdr.FLYING_STATES:
        for event, request in requests.items():
            c = commander(state, NAV_DLL_ACT=1)
            row = next(r for r in cmdr._ROWS[event] if cmdr.SOURCES[r.source](c))
            before = c.state
            result = request(c)
            if result == ACCEPTED:
                assert c.state in row.to + (before,), (event, before, c.state)


@pytest.mark.parametrize("state, ask, result, text", [
    ("idle", lambda c: c.takeoff(2.0), DENIED, "Takeoff denied: disarmed"),
    ("idle", lambda c: c.start_mission(), DENIED, "Mission start denied: disarmed"),
    ("land", lambda c: c.start_mission(), DENIED, "Mission start denied: landing"),
    ("mission", lambda c: c.disarm(), DENIED, "Disarming denied: in flight (use force)"),
    ("mission", lambda c: c.set_current(9), DENIED, "Mission item 9 does not exist (0..2)"),
    ("mission", lambda c: c.change_speed(50.0), DENIED, "Speed change denied: MPC_XY_CRUISE: 50 is outside 0.1..10"),
    ("mission", lambda c: c.change_speed(math.nan), DENIED, None),
    ("idle", lambda c: c.return_to_launch(), DENIED, None),
    ("idle", lambda c: c.land(), ACCEPTED, None),
    ("idle", lambda c: c.set_mode(cmdr.MAIN_POSCTL, 0), DENIED, "Mode 3.0 is not supported (AUTO and OFFBOARD modes only)"),
    ("idle", lambda c: c.set_mode(cmdr.MAIN_AUTO, 9), DENIED, "Mode 4.9 is not supported (AUTO and OFFBOARD modes only)"),
])
def test_denials_answer_their_result_and_say_why(state, ask, result, text):
    c = commander(state)
    assert ask(c) == result
    assert texts(c) == ([text] if text else [])


def test_arming_guards_in_order():
    c = Commander(PROJ)
    assert c.arm() == DENIED and texts(c) == ["Arming denied: no state estimate yet"]
    c.update(0.0, FakeState(position=(0.0, 0.0, 1.0)))
    c.arm_check = lambda: "estimator not converged"
    assert c.arm() == DENIED and texts(c) == ["Arming denied: estimator not converged"]
    c.arm_check = lambda: None
    assert c.arm() == DENIED and texts(c) == ["Arming denied: not on the ground"]
    c.update(0.1, FakeState())
    assert c.arm() == ACCEPTED and c.armed and texts(c) == ["Armed"]
    assert c.arm() == ACCEPTED and texts(c) == []  # idempotent: clients resend


def test_mission_mode_on_the_ground_is_selected_then_flown_on_arming():
    c = commander("idle", mission=[])
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) == DENIED
    assert texts(c) == ["Mission mode denied: no mission uploaded"]
    c.set_mission(MISSION)
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) == ACCEPTED
    assert (c.mode_name, c.state) == ("MISSION", "idle")
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) == ACCEPTED and texts(c) == []  # already selected
    assert c.arm() == ACCEPTED and c.state == "mission"
    assert texts(c)[0] == "Armed"


def test_takeoff_mode_on_the_ground_takes_off_on_arming():
    c = commander("idle")
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_TAKEOFF) == ACCEPTED and c.state == "idle"
    assert c.arm() == ACCEPTED and (c.state, c.mode_name) == ("takeoff", "TAKEOFF")


def test_hold_keeps_the_current_item_and_mission_resumes_there():
    c = commander("mission")  # climbing toward item 0
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_LOITER) == ACCEPTED and c.state == "hold"
    assert c.current_seq == 0  # leaving the mission kept its place
    assert c.set_current(2) == ACCEPTED and c.state == "hold"  # not flown until MISSION
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) == ACCEPTED
    assert c.plan.visits[0][0] == 2
    assert texts(c)[-1].startswith("Mission resumed at item 2")


def test_a_mission_the_navigator_cannot_plan_fails():
    c = commander("idle", mission=[takeoff(0), MissionItem(1, 6, 31337)])
    c.arm()
    texts(c)
    assert c.start_mission() == FAILED
    assert texts(c) == ["Mission rejected: item 1: command 31337 is not supported"]


@pytest.mark.parametrize("action, state, mode", [(1, "hold", "HOLD"), (2, "land", "RTL"), (3, "land", "LAND")])
def test_datalink_failsafe_once_per_flight(action, state, mode):
    c = commander("mission", NAV_DLL_ACT=action)
    c.datalink_lost()
    assert (c.state, c.mode_name) == (state, mode)
    assert texts(c)[0] == f"Data link lost: failsafe {cmdr.DATALINK_ACTIONS[action].upper()}"
    assert c.set_mode(cmdr.MAIN_AUTO, cmdr.AUTO_MISSION) in (ACCEPTED, DENIED)
    texts(c)
    c.datalink_lost()
    assert texts(c) == []  # once per flight


def test_progress_is_the_new_plans_when_the_plan_changes_at_the_same_instant():
    """phase() and mission_seq() are looked up once per plan and time: a plan started at the same
    instant (here a jump to item 2) must be asked afresh, not answered from the old one."""
    c = commander("mission")
    assert (c.mission_seq(), c.phase()) == (0, "takeoff")
    assert c.set_current(2) == ACCEPTED  # a new plan, at the same c.t
    assert (c.mission_seq(), c.phase()) == (c.plan.current_seq(c.t), c.plan.phase(c.t))
    assert c.mission_seq() == 2 and c.phase() == "mission"


def test_plan_end_holds_and_touchdown_disarms():
    c = commander("takeoff")
    c.update(c.plan.end_time + 0.1, FakeState(position=c.plan.final_position))
    assert c.state == "hold" and texts(c) == ["Plan complete: holding position"]
    c.land()
    end = c.plan.end_time
    c.update(end, FakeState())
    assert c.state == "land"  # on the ground, but the land detector has not said so
    c.update(end + 0.1, FakeState(), landed=True)
    assert (c.state, c.armed, c.plan) == ("landed", False, None)
    assert texts(c) == ["Landed: disarmed"]


# ---- offboard, goto, orbit -------------------------------------------------------------------------

def test_offboard_needs_a_stream_keeps_the_last_valid_setpoint_and_fails_safe_when_it_stops():
    c = commander("hold")
    c.offboard = None
    assert c.set_mode(cmdr.MAIN_OFFBOARD, 0) == DENIED
    assert texts(c) == ["Offboard denied: no setpoint stream (>= 2 Hz)"]
    c.offboard_setpoint(setpoint(1.0, position=(2.0, 0.0, 0.0)))
    assert c.set_mode(cmdr.MAIN_OFFBOARD, 0) == ACCEPTED and c.state == "offboard"
    assert c.custom_mode == cmdr.custom_mode(cmdr.MAIN_OFFBOARD) and c.mode_name == "OFFBOARD"
    # a position alone: reached at MPC_XY_CRUISE (1 m/s) from the reference, then held
    assert c.plan.reference(2.0).position == pytest.approx((1.0, 0.0, 0.0))
    assert c.plan.reference(5.0).position == pytest.approx((2.0, 0.0, 0.0))
    for t in (1.4, 1.8, 2.2, 2.6, 3.0):  # the stream goes on
        c.offboard_setpoint(setpoint(t, position=(2.0, 0.0, 0.0)))
        c.update(t, FakeState(position=(2.0, 0.0, 0.0)))
    assert c.plan.reference(3.0).position == pytest.approx((2.0, 0.0, 0.0))
    c.offboard_setpoint(setpoint(3.2, velocity=(9.0, 0.0, 0.0)))  # beyond MPC_XY_VEL_MAX: refused
    assert texts(c)[-1] == "Offboard setpoint refused: 9.0 m/s > MPC_XY_VEL_MAX"
    assert c.plan.reference(5.0).position == pytest.approx((2.0, 0.0, 0.0))
    c.offboard_setpoint(setpoint(3.3, velocity=(1.0, 0.0, 0.0)))  # a velocity: extrapolated from the reference
    r = c.plan.reference(4.3)
    assert r.position == pytest.approx((3.0, 0.0, 0.0)) and r.velocity == pytest.approx((1.0, 0.0, 0.0))
    c.update(4.0, FakeState(position=(2.5, 0.0, 1.0)))
    assert c.state == "offboard"
    c.update(4.4, FakeState(position=(3.0, 0.0, 1.0)))  # 1.1 s without a setpoint > COM_OF_LOSS_T
    assert c.state == "hold" and c.mode_name == "HOLD"
    assert "Offboard setpoints lost: failsafe POSITION" in texts(c)


def test_offboard_loss_action_is_com_obl_rc_act():
    c = commander("offboard", COM_OBL_RC_ACT=4)
    c.update(5.0, FakeState(position=(0.0, 0.0, 1.0)))
    assert c.state == "land" and c.mode_name == "LAND"


def test_reposition_flies_there_and_holds_and_bad_targets_are_refused():
    c = commander("hold", GF_MAX_HOR_DIST=50.0)
    lat, lon, _ = PROJ.to_global((10.0, 5.0, 0.0))
    assert c.reposition(lat, lon, 3.0, math.nan, 2.0) == ACCEPTED
    assert c.state == "hold" and c.mode_name == "HOLD"
    assert c.plan.reference(c.plan.end_time).position == pytest.approx((10.0, 5.0, 3.0), abs=0.02)
    assert c.plan.end_time - c.plan.start_time == pytest.approx(math.hypot(10.0, 5.0) / 2.0, rel=0.05)
    far = PROJ.to_global((100.0, 0.0, 0.0))
    assert c.reposition(far[0], far[1], 3.0, math.nan, 2.0) == DENIED
    assert texts(c)[-1] == "Reposition refused: beyond GF_MAX_HOR_DIST 50 m"
    assert commander("idle").reposition(lat, lon, 3.0, math.nan, 2.0) == DENIED


def test_orbit_circles_the_centre_at_its_radius_and_speed():
    c = commander("hold")
    lat, lon, _ = PROJ.to_global((4.0, 0.0, 0.0))
    assert c.orbit(3.0, 1.5, 0, math.nan, lat, lon, 2.0) == ACCEPTED
    assert c.state == "orbit" and c.mode_name == "ORBIT"
    assert cmdr.split_custom_mode(c.custom_mode) == (cmdr.MAIN_POSCTL, cmdr.POSCTL_ORBIT)
    plan = c.plan
    times = plan.t_circle + np.array([0.0, 1.0, 5.0, 9.0])
    pos, vel, yaw = plan.sample(times)
    assert [math.hypot(p[0] - 4.0, p[1]) for p in pos] == pytest.approx([3.0] * 4)
    assert [math.hypot(*v[:2]) for v in vel] == pytest.approx([1.5] * 4)
    facing = [math.atan2(-p[1], 4.0 - p[0]) for p in pos]  # toward the centre
    assert yaw == pytest.approx(facing, abs=1e-6)
    assert c.orbit(0.5, 1.0, 0, math.nan, lat, lon, 2.0) == DENIED  # radius below 1 m
    assert c.orbit(3.0, 9.0, 0, math.nan, lat, lon, 2.0) == DENIED  # faster than MPC_XY_VEL_MAX
    assert commander("idle").orbit(*ORBIT) == DENIED
