"""What every controller (NMPC, its fallback, the baselines) takes and gives: the navigator's plan as
reference states over a horizon, and the Decision a control tick returns."""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class Decision:
    u: np.ndarray  # the input to fly: U = [F, tau]
    solution: Solution | None  # None: a controller that solves nothing (the linear baselines)
    source: str  # "nmpc" or "lqr-fallback"
    force: np.ndarray  # the disturbance estimate the NMPC used (N, ENU)
    change: str | None  # a hand-over to report, or None
