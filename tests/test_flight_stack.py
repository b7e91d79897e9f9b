"""The autopilot's nodes (estimator to mixer, autopilot.main.flight_stack) in one process, closed over
the simulator's truth dynamics through the bus: what the processes do, minus the sockets. Fast lane."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot import controllers, mission as m
from autopilot.airframe import QUADX_1KG
from autopilot.bus import Bus
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.main import AutopilotConfig, flight_stack
from autopilot.msgs import ImuSample, MissionUploaded, VehicleState
from autopilot.params import ParamStore
from sitl.vehicle import dynamics

PHYSICS_HZ = 400


def _store(values: dict) -> ParamStore:
    store = ParamStore()
    for name, value in values.items():
        store.set(name, value)
    return store


class Loop:
    """The truth plant and the stack on one bus; /actuator/command closes the loop, as SimLink does."""

    def __init__(self, controller: str, **params: float):
        config = AutopilotConfig(controller=controller, estimator="truth")
        self.bus = Bus()
        self.seen: dict[str, list] = {}
        self.bus.subscribe_all(lambda topic, msg: self.seen.setdefault(topic, []).append(msg))
        self.projection = LocalProjection(*DEFAULT_HOME)
        self.commander, _, self.control = flight_stack(self.bus, config, self.projection, _store(params),
                                                       controllers.build_library(controller))
        self.plant = dynamics.Dynamics(QUADX_1KG, dt=1.0 / PHYSICS_HZ)
        self.x = dynamics.initial_state(QUADX_1KG, position=np.zeros(3), yaw=np.pi / 2)
        self.k = 0

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds * PHYSICS_HZ)):
            t = self.k / PHYSICS_HZ
            x = self.x
            self.bus.publish("/vehicle/truth", VehicleState(t, tuple(x[0:3]), tuple(x[3:6]), tuple(x[6:10]),
                                                            tuple(x[10:13])))
            self.bus.publish("/sensors/imu", ImuSample(t, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)))
            cmd = self.bus.latest.get("/actuator/command")
            motors = np.array(cmd.motors) if cmd is not None else np.zeros(4)
            self.x = self.plant.step(self.x, motors)
            self.k += 1


def item(seq, command, east=0.0, z=2.0, **params):
    lat, lon, _ = LocalProjection(*DEFAULT_HOME).to_global((east, 0.0, 0.0))
    return m.MissionItem(seq, m.FRAME_GLOBAL_RELATIVE_ALT_INT, command, x=round(lat * 1e7), y=round(lon * 1e7),
                         z=z, **params)


@pytest.mark.parametrize("controller", ["nmpc-aero", "lqi", "px4", "se3"])
def test_the_stack_flies_a_mission_and_lands(controller):
    loop = Loop(controller)
    mission = (item(0, m.NAV_TAKEOFF), item(1, m.NAV_WAYPOINT, east=2.0), item(2, m.NAV_LAND, east=2.0))
    loop.bus.publish("/mission/uploaded", MissionUploaded(0.0, mission))
    loop.run(0.5)
    assert loop.commander.arm() == 0 and loop.commander.start_mission() == 0
    loop.run(14.0)
    seen = loop.seen
    assert [r.seq for r in seen["/mission/reached"]] == [0, 1, 2]
    assert seen["/vehicle/status"][-1].state == "landed" and not loop.commander.armed
    # landed at the waypoint (PX4's soft position loop, MPC_XY_P 0.95/s, is still closing in on it)
    assert abs(loop.x[0] - 2.0) < (0.15 if controller == "px4" else 0.05) and loop.x[2] < 0.05
    inputs = seen["/control/input"]
    assert {i.controller for i in inputs} == {controller}
    for i in inputs:  # a thrust the mixer changed is reported saturated, and only then
        changed = ~np.isclose(i.rotor_thrust_setpoint_n, i.rotor_thrust_n, rtol=1e-9, atol=1e-12)
        assert tuple(changed) == i.saturated, i
    np.testing.assert_array_equal(np.array(inputs[-1].rotor_speed_rad_s), 0.0)  # disarmed: motors stopped
    refs = seen["/reference"]
    assert refs and max(r.position[2] for r in refs) == pytest.approx(2.0)
    # One control tick per 10 ms while flying, and the controller's horizon was what it asked for.
    horizons = [h for h in seen["/reference/horizon"] if h.active]
    assert all(len(h.yaw) == loop.control.controller.preview_steps + 1 for h in horizons)
    assert seen["/power"][-1].energy_j > 0


def test_an_item_the_vehicle_cannot_reach_in_time_is_reported_missed_and_landing_does_not_mark_it():
    # 12 m/s asked for a 30 m leg: the reference arrives in 2.5 s, the NMPC (5 m/s velocity box) more
    # than 3 s later, after the landing has begun: item 3 is missed, the landing item 4 is reached. Item
    # 1 holds 2 s within 2 m (the NMPC's preview of the fast leg sets off before the hold ends).
    loop = Loop("nmpc-aero", MPC_XY_VEL_MAX=12.0)  # the reference may outrun the vehicle
    mission = (item(0, m.NAV_TAKEOFF), item(1, m.NAV_WAYPOINT, param1=2.0, param2=2.0), item(2, m.DO_CHANGE_SPEED, param2=12.0),
               item(3, m.NAV_WAYPOINT, east=30.0), item(4, m.NAV_LAND, east=30.0))
    loop.bus.publish("/mission/uploaded", MissionUploaded(0.0, mission))
    loop.run(0.5)
    assert loop.commander.arm() == 0 and loop.commander.start_mission() == 0
    loop.run(20.0)
    assert [r.seq for r in loop.seen["/mission/reached"]] == [0, 1, 2, 4]
    assert loop.commander.missed == [3]
    assert any("Mission item 3 missed" in e.text for e in loop.seen["/events"])
    assert loop.seen["/vehicle/status"][-1].state == "landed"
