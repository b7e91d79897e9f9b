"""The failsafe state machine (failsafe.py), the fence geometry (geofence.py), the commander's failsafe
transition and the failure injector, on a real bus with the real parameter table (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot import commander as cmdr
from autopilot import mission as m
from autopilot.bus import Bus
from autopilot.commander import Commander
from autopilot.failsafe import Failsafe
from autopilot.failure_injection import FailureInjector
from autopilot.geofence import Fence
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.mission import MissionError, MissionItem
from autopilot.msgs import (ActuatorCommand, ControlInput, EstimatorStatus, GnssFix, ImuSample, MissionUploaded,
                            Power, Prediction, ReferenceHorizon, VehicleState)
from autopilot.params import ParamStore

PROJ = LocalProjection(*DEFAULT_HOME)
REL = m.FRAME_GLOBAL_RELATIVE_ALT_INT


def at(east: float, north: float, command: int, seq: int = 0, **kw) -> MissionItem:
    lat, lon, _ = PROJ.to_global((east, north, 0.0))
    return MissionItem(seq, REL, command, x=round(lat * 1e7), y=round(lon * 1e7), **kw)


def state(position=(0.0, 0.0, 2.0), velocity=(0.0, 0.0, 0.0), t=0.0) -> VehicleState:
    return VehicleState(t, tuple(position), tuple(velocity), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def square(half: float, command=mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION) -> list[MissionItem]:
    corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
    return [at(e, n, command, k, param1=4.0) for k, (e, n) in enumerate(corners)]


def status(t: float, dead_reckoning: bool, position_std_m: float = 0.0) -> EstimatorStatus:
    z3 = (0.0, 0.0, 0.0)
    return EstimatorStatus(t, True, dead_reckoning, (), (position_std_m, 0.0, 0.0), z3, z3, z3, z3, 0.0, 0.0)


@pytest.fixture
def rig():
    bus, params = Bus(), ParamStore()
    return bus, params, Failsafe(bus, params, PROJ)


# ---- geometry ------------------------------------------------------------------------------------

def test_fence_inclusion_exclusion_circles_and_distance_limits():
    fence = Fence(square(10.0) + [at(3.0, 0.0, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 4, param1=1.0)])
    assert fence.breach((0.0, 0.0, 2.0), PROJ) is None
    assert fence.breach((11.0, 0.0, 2.0), PROJ) == "outside the inclusion areas"
    assert fence.breach((3.5, 0.0, 2.0), PROJ) == "inside an exclusion area"
    assert fence.breach((0.0, 6.0, 2.0), PROJ, max_hor_m=5.0) == "beyond GF_MAX_HOR_DIST 5 m"
    assert fence.breach((0.0, 0.0, 6.0), PROJ, max_ver_m=5.0) == "above GF_MAX_VER_DIST 5 m"
    # two inclusion areas: inside either is inside
    two = Fence(square(2.0) + [at(20.0, 0.0, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 4, param1=3.0)])
    assert two.breach((21.0, 0.0, 1.0), PROJ) is None and two.breach((10.0, 0.0, 1.0), PROJ) is not None


def test_incomplete_polygons_are_refused():
    with pytest.raises(MissionError, match="incomplete"):
        Fence(square(10.0)[:3])


# ---- the failsafe state machine ----------------------------------------------------------------

def test_battery_levels_warn_then_act_once_each_by_com_low_bat_act(rig):
    bus, params, fs = rig
    params.set("BAT1_CAPACITY", 100.0)  # 100 mAh: 5328 J
    params.set("COM_LOW_BAT_ACT", 3)  # return at critical, land at emergency
    capacity = 0.1 * 14.8 * 3600.0

    def after(fraction_used):
        bus.publish("/power", Power(0.0, 0.0, 0.0, 0.0, fraction_used * capacity))
        return [(a.action, a.reason) for a in fs.check(0.0, True, state())]
    assert after(0.5) == []
    assert after(0.86) == [("warn", "Low battery level: 14 % remaining")]
    assert after(0.87) == []  # said once
    assert after(0.94) == [("rtl", "Critical battery level: 6 % remaining")]
    assert after(0.96) == [("land", "Emergency battery level: 4 % remaining")]
    assert after(0.99) == []


def test_a_power_message_is_judged_once_but_again_after_a_parameter_change(rig):
    """The battery is judged once per /power message (the check runs at every estimate, the message
    is new every control tick); a parameter change must have the same message judged again."""
    bus, params, fs = rig
    params.set("BAT1_CAPACITY", 100.0)
    bus.publish("/power", Power(0.0, 0.0, 0.0, 0.0, 0.8 * 0.1 * 14.8 * 3600.0))  # 20 % left
    assert fs.check(0.0, True, state()) == [] and fs.check(0.0025, True, state()) == []
    params.set("BAT_LOW_THR", 0.25)
    asks = [(a.action, a.reason) for a in fs.check(0.005, True, state())]
    assert asks == [("warn", "Low battery level: 20 % remaining")]


def test_battery_state_of_one_figure_is_the_array_arithmetic():
    """battery_state's float path (the failsafe's, telemetry's) gives the doubles of its numpy path,
    signed zeros and NaN included (np.maximum keeps its second argument on a tie)."""
    import math

    from autopilot.mavlink.telemetry import BATTERY_CAPACITY_J, battery_state
    figures = [0.0, -0.0, math.nan, math.inf, -math.inf, 1.0, -1.0, 5e-324, BATTERY_CAPACITY_J,
               2 * BATTERY_CAPACITY_J, 0.3 * BATTERY_CAPACITY_J]
    for energy in figures:
        for power in figures:
            floats = battery_state(energy, power)
            with np.errstate(invalid="ignore"):
                arrays = battery_state(np.array([energy]), np.array([power]))
            for a, b in zip(floats, arrays):
                assert isinstance(a, float)
                assert (a == b[0] and math.copysign(1.0, a) == math.copysign(1.0, b[0])) or (
                    math.isnan(a) and math.isnan(b[0])), (energy, power, floats, arrays)


def test_geofence_acts_on_the_prediction_before_the_breach_once_per_breach(rig):
    bus, params, fs = rig

    def tick(t, predicted, position=(0.0, 0.0, 2.0), velocity=(0.0, 0.0, 0.0)):
        """One control tick: the horizon (ahead of the prediction, here with none) and the NMPC's prediction."""
        none = np.empty((0, 3))
        bus.publish("/reference/horizon", ReferenceHorizon(t, 0.05, False, none, none, none, none, np.empty(0)))
        bus.publish("/nmpc/prediction", Prediction(t, predicted))
        return [(a.action, a.reason) for a in fs.check(t, True, state(position, velocity))]
    bus.publish("/mission/uploaded", MissionUploaded(0.0, tuple(square(5.0)), mavlink.MAV_MISSION_TYPE_FENCE))
    assert tick(0.0, (0.0, 0.0, 2.0, 3.0, 0.0, 2.0)) == []
    assert tick(0.1, (4.0, 0.0, 2.0, 5.5, 0.0, 2.0), (4.0, 0.0, 2.0)) == [
        ("hold", "Geofence: breach ahead, outside the inclusion areas")]
    assert tick(0.2, (4.0, 0.0, 2.0, 5.5, 0.0, 2.0), (4.0, 0.0, 2.0)) == []  # the same breach: once
    assert tick(0.3, (0.0, 0.0, 2.0)) == []
    # braking from 3 m/s at MPC_ACC_HOR would end outside even with no prediction beyond
    params.set("GF_ACTION", 3)
    assert [a for a, _ in tick(0.4, (3.5, 0.0, 2.0), (3.5, 0.0, 2.0), (3.0, 0.0, 0.0))] == ["rtl"]
    assert tick(0.5, (0.0, 0.0, 2.0)) == []
    params.set("GF_ACTION", 0)
    assert tick(0.6, (9.0, 0.0, 2.0), (9.0, 0.0, 2.0)) == []
    params.set("GF_ACTION", 2)
    assert tick(0.7, (9.0, 0.0, 2.0), (9.0, 0.0, 2.0)) == [("hold", "Geofence: breached, outside the inclusion areas")]


def test_position_loss_lands_after_com_pos_fs_delay_and_a_stopped_motor_lands(rig):
    bus, params, fs = rig
    # dead reckoning alone: flown through for EKF2_NOAID_TOUT (5 s), then invalid; lost after COM_POS_FS_DELAY
    bus.publish("/estimator/status", status(1.0, True))
    assert fs.check(1.0, True, state()) == []
    assert fs.check(5.9, True, state()) == []
    assert fs.check(6.0, True, state()) == []
    assert fs.check(6.9, True, state()) == []
    (ask,) = fs.check(7.0, True, state())
    assert ask.action == "land" and ask.reason.startswith("Position lost")
    assert fs.check(8.0, True, state()) == []
    # aiding back, then dead reckoning with an accuracy past COM_POS_FS_EPH: invalid at once
    fs.check(8.5, False, state())
    bus.publish("/estimator/status", status(9.0, True, position_std_m=6.0))
    assert fs.check(9.0, True, state()) == [] and fs.check(9.9, True, state()) == []
    (ask,) = fs.check(10.0, True, state())
    assert ask.action == "land" and "accuracy 6.0 m" in ask.reason
    speeds = (500.0, 500.0, 500.0, 500.0)
    bus.publish("/control/input", ControlInput(3.0, 10.0, (0, 0, 0), speeds, "nmpc", (2.5,) * 4, (2.5,) * 4,
                                               (False,) * 4))
    bus.publish("/actuator/command", ActuatorCommand(3.0, (0.5, 0.0, 0.5, 0.5), True))
    assert fs.check(3.0, True, state()) == []
    (ask,) = fs.check(3.1, True, state())
    assert (ask.action, ask.reason) == ("land", "Motor 2 failure detected")


def test_arming_refused_with_a_low_battery_or_outside_the_fence(rig):
    bus, params, fs = rig
    bus.publish("/estimator/state", state((0.0, 0.0, 0.0)))
    bus.publish("/power", Power(0.0, 0.0, 0.0, 0.0, 0.0))
    assert fs.arm_check() is None
    bus.publish("/mission/uploaded", MissionUploaded(0.0, tuple(square(5.0)), mavlink.MAV_MISSION_TYPE_FENCE))
    bus.publish("/estimator/state", state((6.0, 0.0, 0.0)))
    assert fs.arm_check() == "outside the geofence (outside the inclusion areas)"
    params.set("GF_ACTION", 0)
    assert fs.arm_check() is None
    bus.publish("/power", Power(0.0, 0.0, 0.0, 0.0, 0.9 * 5.0 * 14.8 * 3600.0))
    assert fs.arm_check() == "battery low (10 % remaining, BAT_LOW_THR)"


# ---- the commander's failsafe transition ---------------------------------------------------------

def flying() -> Commander:
    c = Commander(PROJ, ParamStore())
    c.update(0.0, state((0.0, 0.0, 0.0)))
    assert c.arm() == cmdr.ACCEPTED and c.takeoff(2.0) == cmdr.ACCEPTED
    c.update(5.0, state((8.0, 0.0, 2.0)))
    c.drain_notices()
    return c


def test_a_weaker_failsafe_never_replaces_a_stronger_one():
    c = flying()
    c.failsafe("land", "Position lost")
    assert (c.mode_name, c.state) == ("LAND", "land")
    c.failsafe("hold", "Geofence: breached")
    assert c.mode_name == "LAND"
    assert [n.text for n in c.drain_notices()] == ["Position lost: failsafe LAND", "Geofence: breached: LAND kept"]
    c = flying()
    c.failsafe("hold", "Geofence: breach ahead")
    c.failsafe("rtl", "Critical battery level: 6 % remaining")
    assert c.mode_name == "RTL"


def test_rtl_goes_to_the_nearest_of_home_and_the_rally_points():
    c = flying()  # 8 m east of home
    c.set_rally([at(10.0, 1.0, mavlink.MAV_CMD_NAV_RALLY_POINT, z=3.0),
                 at(-20.0, 0.0, mavlink.MAV_CMD_NAV_RALLY_POINT, 1, z=3.0)])
    assert c.return_to_launch() == cmdr.ACCEPTED and c.mode_name == "RTL"
    end = np.array(c.plan.reference(c.plan.end_time).position)
    assert np.linalg.norm(end[:2] - (10.0, 1.0)) < 0.05 and end[2] < 0.0  # landing there
    c.set_rally([at(-20.0, 0.0, mavlink.MAV_CMD_NAV_RALLY_POINT, z=3.0)])  # farther than home: home
    c.return_to_launch()
    assert np.linalg.norm(np.array(c.plan.reference(c.plan.end_time).position)[:2]) < 0.05


# ---- failure injection ---------------------------------------------------------------------------

def test_injected_sensor_and_motor_failures_and_sys_failure_en():
    bus, params = Bus(), ParamStore()
    inj = FailureInjector(bus, params)
    assert inj.inject(mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_OFF, 0) == mavlink.MAV_RESULT_DENIED
    params.set("SYS_FAILURE_EN", 1)
    fix = GnssFix(1.0, 47.0, 8.0, 400.0, (0.0, 0.0, 0.0), 3)
    assert inj.inject(mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_OFF, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert inj.sensor("/sensors/gnss", fix) is None
    inj.inject(mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_STUCK, 0)
    assert inj.sensor("/sensors/gnss", fix) == fix
    stuck = inj.sensor("/sensors/gnss", GnssFix(2.0, 47.1, 8.0, 400.0, (1.0, 0.0, 0.0), 3))
    assert (stuck.t, stuck.lat_deg, stuck.velocity) == (2.0, 47.0, (0.0, 0.0, 0.0))
    inj.inject(mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_OK, 0)
    assert inj.sensor("/sensors/gnss", fix) == fix
    inj.inject(mavlink.FAILURE_UNIT_SENSOR_GYRO, mavlink.FAILURE_TYPE_GARBAGE, 0)
    imu = inj.sensor("/sensors/imu", ImuSample(1.0, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)))
    assert imu.accel_m_s2 == (0.0, 0.0, 9.8) and max(map(abs, imu.gyro_rad_s)) > 1.0
    assert inj.inject(mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 3) == mavlink.MAV_RESULT_ACCEPTED
    assert inj.actuators(ActuatorCommand(1.0, (0.5,) * 4, True)).motors == (0.5, 0.5, 0.0, 0.5)
    assert bus.latest["/events"].text == "Failure injected: motor 3 off"
