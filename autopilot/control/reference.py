"""The navigator's plan as reference states over a horizon: what every controller tracks."""

from __future__ import annotations

import numpy as np

from autopilot.control import ocp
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
