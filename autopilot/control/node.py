"""The controller on the bus: one control tick per `/reference/horizon`.

An active horizon is flown by the controller (any that keeps the contract of contract.py, built by
the registry, autopilot/controllers.py) on the latest `/estimator/state`; its rotor thrusts go out
as `/control/setpoint`, with `/nmpc/status` and `/nmpc/prediction` when it solved an OCP and an
`/events` entry at each hand-over. An inactive horizon (nothing being flown) gives an inactive
setpoint. What the mixer then really flew (`/control/input`) goes back to the controller.

At the first tick of each flight the controller is reset, and rebuilt first if a parameter it is
built from changed since (so a retuned weight takes effect at the next takeoff, never mid-flight).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from autopilot.control.contract import Controller, Decision
from autopilot.msgs import ControlInput, Event, Prediction, ReferenceHorizon, RotorSetpoint, SolverStatus


class ControlNode:
    def __init__(self, bus, build: Callable[[], Controller], rebuild_on: tuple[str, ...] = (), params=None):
        self.bus = bus
        self.build = build
        self.controller = build()
        self._stale = False  # a parameter the controller is built from changed
        self._flying = False
        self._x: np.ndarray | None = None  # the state of this tick, for `applied`
        if params is not None:
            params.subscribe(lambda name, _: setattr(self, "_stale", self._stale or name in rebuild_on))
        bus.subscribe("/reference/horizon", self._on_reference)
        bus.subscribe("/control/input", self._on_applied)

    def _on_reference(self, _topic: str, reference: ReferenceHorizon) -> None:
        t, bus = reference.t, self.bus
        if not reference.active:
            self._flying, self._x = False, None
            bus.publish("/control/setpoint", RotorSetpoint(t, False, (0.0, 0.0, 0.0, 0.0), self.controller.name))
            return
        if not self._flying:
            if self._stale:
                self._stale = False
                self.controller = self.build()
            self.controller.reset()
            self._flying = True
        state = bus.latest["/estimator/state"]
        x = np.array((*state.position, *state.velocity, *state.quaternion, *state.angular_velocity), dtype=float)
        decision = self.controller.update(t, x, reference)
        if decision.change is not None:
            bus.publish("/events", Event(t, "warning" if decision.source != "nmpc" else "info",
                                         f"{decision.change} at t={t:.2f}s"))
        self._x = x
        bus.publish("/control/setpoint", RotorSetpoint(t, True, _floats(decision.thrusts), self.controller.name))
        if decision.solution is not None:  # after the setpoint: the step is answered by then (sim_link.py)
            self._publish_solution(t, decision)

    def _on_applied(self, _topic: str, flown: ControlInput) -> None:
        if self._x is not None:
            self.controller.applied(self._x, np.array(flown.rotor_thrust_n))

    def _publish_solution(self, t: float, decision: Decision) -> None:
        sol = decision.solution
        self.bus.publish("/nmpc/status", SolverStatus(t, sol.solve_time_ms, sol.iterations, sol.status, sol.cost,
                                                      sol.qp, decision.source,
                                                      _floats(decision.force)))
        self.bus.publish("/nmpc/prediction", Prediction(t, _floats(sol.states[:, 0:3])))


def _floats(a) -> tuple[float, ...]:
    """An array's values as a flat tuple of Python floats, for a message."""
    return tuple(np.asarray(a, dtype=float).ravel().tolist())
