"""The NMPC controller: state + reference horizon in, rotor thrusts and the solver's report out
(controller contract, contract.py).

Turns the reference into reference states over the horizon, estimates the external force
(disturbance.py) for offset-free tracking, calls the compiled solver, and owns the failure policy:
a solution that is not "ok" (or that came too late, when running in real time) is not used; the
hover LQR (lqr.py) flies that tick, and the NMPC takes over again at its next good solution.
"""

from __future__ import annotations

import numpy as np

from autopilot.control.contract import Decision
from autopilot.control.disturbance import DisturbanceObserver
from autopilot.control.lqr import HoverLqr
from autopilot.control.reference import ReferenceStates
from autopilot.msgs import ReferenceHorizon


class NmpcController:
    def __init__(self, solver, name: str, period_s: float, disturbance_estimate: bool = True,
                 deadline_ms: float | None = None):
        self.solver = solver
        self.name = name
        self.config = solver.config
        self.preview_steps, self.preview_dt = self.config.horizon, self.config.dt
        self._reference_states = ReferenceStates()  # its buffer lives until the next tick: the solver copies it
        self.observer = DisturbanceObserver(self.config, period_s) if disturbance_estimate else None
        self.fallback = HoverLqr(self.config, period_s, solver.state_weights, solver.input_weights)
        self.deadline_ms = deadline_ms  # None in lockstep: simulated time waits for the solver
        self.source = "nmpc"
        self.fallback_ticks = 0
        self.handovers = 0

    def reset(self) -> None:
        self.solver.reset()
        if self.observer is not None:
            self.observer.reset()

    def update(self, t: float, x: np.ndarray, reference: ReferenceHorizon) -> Decision:
        ref = self._reference_states(reference, x[6:10])
        force = self.observer.update(x) if self.observer is not None else np.zeros(3)
        sol = self.solver.solve(x, ref, force)
        late = self.deadline_ms is not None and sol.solve_time_ms > self.deadline_ms
        usable = sol.status == "ok" and not late
        source = "nmpc" if usable else "lqr-fallback"
        thrusts = sol.thrusts if usable else self.fallback.rotor_thrusts(x, ref[0])
        change = None
        if source != self.source:
            self.handovers += 1
            why = "late" if late and sol.status == "ok" else sol.status
            change = ("NMPC back in control" if usable else f"NMPC {why}: LQR fallback engaged")
            self.source = source
        if not usable:
            self.fallback_ticks += 1
        return Decision(thrusts, sol, source, force, change)

    def applied(self, x: np.ndarray, rotor_thrusts_n: np.ndarray) -> None:
        if self.observer is not None:
            self.observer.applied(x, rotor_thrusts_n)
