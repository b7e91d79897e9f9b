"""The navigator on the bus: the plan being flown, sampled into the reference every controller tracks.

Runs the control tick: on `/vehicle/status` (once per sensor step, after the commander's update) it
decides whether a tick is due, by the control period or at once when arming or flying changed (the
motors must stop at touchdown), and publishes `/reference/horizon` for it: the plan (from
`/navigator/plan`) sampled at the controller's preview steps, or an inactive horizon when nothing is
being flown; and `/reference`, its first sample, for the log.
"""

from __future__ import annotations

import dataclasses

from autopilot.msgs import ActivePlan, VehicleStatus
from autopilot.navigator import NO_REFERENCE, Plan, reference_at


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
            self.bus.publish("/reference", reference_at(horizon))
        else:
            horizon = dataclasses.replace(NO_REFERENCE, t=t, dt=self.period)
        self.bus.publish("/reference/horizon", horizon)

