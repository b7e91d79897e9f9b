"""The navigator on the bus: the plan being flown, sampled into the reference every controller tracks.

Runs the control tick: on `/vehicle/status` (once per sensor step, after the commander's update) it
decides whether a tick is due, by the control period or at once when arming or flying changed (the
motors must stop at touchdown), and publishes `/reference/horizon` for it: the plan (from
`/navigator/plan`) sampled at the controller's preview steps, or an inactive horizon when nothing is
being flown; and `/reference`, its first sample, for the log.

Landing: once the ground carries the vehicle (`/vehicle/land_detected`), the reference goes no
lower than LAND_LEAD_M below the estimated height, and stops there: the plan's descent continues
below ground (so the vehicle settles with low thrust), but a reference the vehicle cannot reach
would only wind the controller up against the ground.
"""

from __future__ import annotations

import dataclasses

from autopilot.msgs import ActivePlan, LandDetected, ReferenceHorizon, VehicleState, VehicleStatus
from autopilot.navigator import NO_REFERENCE, Plan, reference_at


LAND_LEAD_M = 0.2


class NavigatorNode:
    def __init__(self, bus, period_s: float, preview_steps: int, preview_dt: float):
        self.bus = bus
        self.period = period_s
        self.preview_steps, self.preview_dt = preview_steps, preview_dt
        self.plan: Plan | None = None
        self._next_tick_t = 0.0
        self._last = (False, False)  # (armed, flying) at the last tick
        bus.subscribe("/navigator/plan", self._on_plan)
        bus.subscribe("/vehicle/status", self._on_status)
        self._z = 0.0
        self._supported = False
        bus.subscribe("/estimator/state", self._on_state)
        bus.subscribe("/vehicle/land_detected", self._on_land)

    def _on_state(self, _topic: str, state: VehicleState) -> None:
        self._z = state.position[2]

    def _on_land(self, _topic: str, msg: LandDetected) -> None:
        self._supported = msg.supported

    def _on_plan(self, _topic: str, msg: ActivePlan) -> None:
        self.plan = msg.plan

    def _on_status(self, _topic: str, status: VehicleStatus) -> None:
        t = status.t
        changed = (status.armed, status.flying) != self._last
        if not (changed or t + 1e-9 >= self._next_tick_t):
            return
        self._last = (status.armed, status.flying)
        self._next_tick_t = t + self.period
        if status.flying and self.plan is not None:
            horizon = self.plan.horizon(t, self.preview_steps, self.preview_dt)
            if self._supported and self.plan.phase(t) == "land":
                horizon = _floored(horizon, self._z - LAND_LEAD_M)
            self.bus.publish("/reference/horizon", horizon)
            # after the tick, which answers the step (sim_link.py): only the log and the GCS read it
            self.bus.publish("/reference", reference_at(horizon))
        else:
            self.bus.publish("/reference/horizon", dataclasses.replace(NO_REFERENCE, t=t, dt=self.period))



def _floored(h: ReferenceHorizon, floor_z: float) -> ReferenceHorizon:
    """The horizon with z no lower than floor_z, and still where it is held there."""
    below = h.position[:, 2] < floor_z
    if not below.any():
        return h
    pos, vel, acc, jerk = (a.copy() for a in (h.position, h.velocity, h.acceleration, h.jerk))
    pos[below, 2] = floor_z
    for a in (vel, acc, jerk):
        a[below, 2] = 0.0
    for a in (pos, vel, acc, jerk):
        a.flags.writeable = False
    return dataclasses.replace(h, position=pos, velocity=vel, acceleration=acc, jerk=jerk)
