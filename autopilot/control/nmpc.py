"""The NMPC controller node: state + plan in, U = [F, tau] and the solver's report out.

Samples the navigator's plan over the horizon into reference states, calls the compiled solver, and
owns the failure policy: a solution that is not "ok" is reported and the last good input is held
(the next tick solves again from a cold start).
"""

from __future__ import annotations

import numpy as np

from autopilot.control import ocp
from autopilot.control.solver import Solution
from autopilot.navigator import Plan


def reference_states(plan: Plan, t: float, horizon: int, dt: float, q_now: np.ndarray) -> np.ndarray:
    """(N+1, 13) reference: plan position and velocity, level attitude at the plan's yaw, no rates."""
    times = t + dt * np.arange(horizon + 1)
    pos, vel, yaw = plan.sample(times)
    ref = np.zeros((horizon + 1, ocp.NX))
    ref[:, 0:3] = pos
    ref[:, 3:6] = vel
    ref[:, 6] = np.cos(yaw / 2)
    ref[:, 9] = np.sin(yaw / 2)
    # q and -q are the same attitude: pick the sign nearest the vehicle's so the error is small.
    if ref[0, 6] * q_now[0] + ref[0, 9] * q_now[3] < 0:
        ref[:, 6:10] *= -1
    return ref


class NmpcController:
    def __init__(self, solver, name: str):
        self.solver = solver
        self.name = name
        self.config = solver.config
        self.last_good_u = np.array([self.config.airframe.hover_thrust_n, 0.0, 0.0, 0.0])
        self.failures = 0

    def reset(self) -> None:
        self.solver.reset()

    def update(self, t: float, x: np.ndarray, plan: Plan) -> tuple[np.ndarray, Solution]:
        ref = reference_states(plan, t, self.config.horizon, self.config.dt, x[6:10])
        sol = self.solver.solve(x, ref)
        if sol.status == "ok":
            self.last_good_u = sol.u
            return sol.u, sol
        self.failures += 1
        return self.last_good_u, sol
