"""The commander on the bus: the vehicle state in, the flight's state and progress out.

On every `/estimator/state` the land detector (land_detector.py, fed `/sensors/imu` and
`/control/input`) judges ground contact, published as `/vehicle/land_detected` when it changes, and
the commander (commander.py, no I/O) updates its flight state machine with it (touchdown), after
acting on what the failsafes (failsafe.py, fed by their own topics) ask;
this node then publishes what changed: `/events` for its notices, `/mission/reached` for each item
reached (once per pass; a camera or gimbal item also as an event, there being no camera),
`/navigator/plan` and `/navigator/path` when a new plan starts, `/mission/current` when the item or
phase changes, and `/vehicle/status`, which drives the navigator's control tick. Missions and rally points arrive as
`/mission/uploaded` (the geofence too, which the failsafe takes) and offboard setpoints as
`/offboard/setpoint` from the ground-station link.
"""

from __future__ import annotations

from pymavlink.dialects.v20.common import MAV_MISSION_TYPE_MISSION, MAV_MISSION_TYPE_RALLY

from autopilot import mission as m
from autopilot.commander import Commander
from autopilot.failsafe import Failsafe
from autopilot.land_detector import LandDetector
from autopilot.msgs import (ActivePlan, Event, ImuSample, MissionItemReached, MissionProgress, MissionUploaded,
                            VehicleState, VehicleStatus)


class CommanderNode:
    def __init__(self, bus, commander: Commander, land: LandDetector, failsafe: Failsafe):
        self.bus = bus
        self.commander = commander
        self.land = land
        self.failsafe = failsafe
        self._imu: ImuSample | None = None
        self._land_state = None  # the LandDetected last published
        self._epoch = commander.reached_epoch
        self._announced = 0  # entries of commander.reached already published
        self._plan = None
        self._progress = None
        bus.subscribe("/estimator/state", self._on_state)
        bus.subscribe("/mission/uploaded", self._on_mission)
        bus.subscribe("/sensors/imu", self._on_imu)
        bus.subscribe("/control/input", lambda _t, msg: land.on_command(msg))
        bus.subscribe("/offboard/setpoint", lambda _topic, sp: commander.offboard_setpoint(sp))

    def _on_imu(self, _topic: str, imu: ImuSample) -> None:
        self._imu = imu

    def _on_mission(self, _topic: str, msg: MissionUploaded) -> None:
        if msg.mission_type == MAV_MISSION_TYPE_MISSION:
            self.commander.set_mission(list(msg.items))
        elif msg.mission_type == MAV_MISSION_TYPE_RALLY:
            self.commander.set_rally(list(msg.items))
        what = {MAV_MISSION_TYPE_MISSION: "Mission", MAV_MISSION_TYPE_RALLY: "Rally points"}.get(msg.mission_type,
                                                                                               "Geofence")
        self.bus.publish("/events", Event(msg.t, "info", f"{what} accepted: {len(msg.items)} items"))

    def _on_state(self, _topic: str, state: VehicleState) -> None:
        c, bus, t = self.commander, self.bus, state.t
        landed = False
        if self._imu is not None:
            detected = self.land.update(self._imu, state, c.flying and c.phase() == "land")
            if detected is not self._land_state:  # the detector makes a new one when a stage changes
                self._land_state = detected
                bus.publish("/vehicle/land_detected", detected)
            landed = detected.landed
        for ask in self.failsafe.check(t, c.flying, state):
            c.failsafe(ask.action, ask.reason)
        c.update(t, state, landed)
        if c.notices:
            for notice in c.drain_notices():
                bus.publish("/events", Event(t, notice.level, notice.text))
        if c.reached_epoch != self._epoch:  # a mission (re)started from its first item: the list was cleared
            self._epoch, self._announced = c.reached_epoch, 0
        while self._announced < len(c.reached):
            seq = c.reached[self._announced]
            self._announced += 1
            bus.publish("/mission/reached", MissionItemReached(t, seq))
            bus.publish("/events", Event(t, "info", f"Mission item {seq} reached"))
            command = c.mission[seq].command if seq < len(c.mission) else None
            if command in m.CAMERA_COMMANDS:  # as PX4 SITL without a camera: said, and nothing else
                bus.publish("/events", Event(t, "info", f"{m.command_name(command)}: no camera attached"))
        if c.plan is not self._plan:
            self._plan = c.plan
            bus.publish("/navigator/plan", ActivePlan(t, c.plan))
            if c.plan is not None:
                bus.publish("/navigator/path", c.plan.path(t))
        progress = (c.mission_seq(), len(c.mission), c.phase())
        if progress != self._progress:
            self._progress = progress
            bus.publish("/mission/current", MissionProgress(t, *progress))
        bus.publish("/vehicle/status", VehicleStatus(t, c.armed, c.flying, c.state, c.mode_name))
