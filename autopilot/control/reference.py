"""The navigator's reference horizon as the OCP's state trajectory: the reference every controller
compares its state with."""

from __future__ import annotations

import numpy as np

from autopilot.control import ocp
from autopilot.msgs import ReferenceHorizon


def reference_states(reference: ReferenceHorizon, q_now: np.ndarray) -> np.ndarray:
    """(steps+1, 13): the reference's position and velocity, level attitude at its yaw, no rates."""
    ref = np.zeros((len(reference.yaw), ocp.NX))
    ref[:, 0:3] = reference.position
    ref[:, 3:6] = reference.velocity
    half = reference.yaw / 2
    ref[:, 6] = np.cos(half)
    ref[:, 9] = np.sin(half)
    # q and -q are the same attitude: pick the sign nearest the vehicle's so the error is small.
    if ref[0, 6] * q_now[0] + ref[0, 9] * q_now[3] < 0:
        ref[:, 6:10] *= -1
    return ref
