"""The navigator's reference horizon as the OCP's state trajectory: the reference every controller
compares its state with."""

from __future__ import annotations

import numpy as np

from autopilot.control import ocp
from autopilot.msgs import ReferenceHorizon


def reference_states(reference: ReferenceHorizon, q_now: np.ndarray) -> np.ndarray:
    """(steps+1, 13): the reference's position and velocity, level attitude at its yaw, no rates."""
    return ReferenceStates()(reference, q_now)


class ReferenceStates:
    """reference_states tick after tick, the same figures in one buffer that the next call overwrites.

    The navigator hands a constant-velocity segment's velocity and yaw rows as the same read-only
    arrays from tick to tick (navigator.Plan.horizon): their columns, and the attitude's cos and sin,
    are written again only when those arrays (or the attitude's sign) change."""

    def __init__(self) -> None:
        self._ref = np.zeros((0, ocp.NX))
        self._velocity = self._yaw = None  # the arrays the buffer's columns were written from
        self._quaternions = (np.zeros((0, 4)),) * 2  # the yaw's [cos, 0, 0, sin] rows, and negated
        self._first = (0.0, 0.0)  # cos and sin of the first sample's half yaw
        self._flipped: bool | None = None  # which of the two is in the buffer

    def __call__(self, reference: ReferenceHorizon, q_now: np.ndarray) -> np.ndarray:
        ref, yaw = self._ref, reference.yaw
        if len(ref) != len(yaw):
            ref = self._ref = np.zeros((len(yaw), ocp.NX))
            self._velocity = self._yaw = None
        ref[:, 0:3] = reference.position
        if reference.velocity is not self._velocity:
            ref[:, 3:6] = self._velocity = reference.velocity
        if yaw is not self._yaw:
            half = yaw / 2
            q = np.zeros((len(yaw), 4))
            q[:, 0] = np.cos(half)
            q[:, 3] = np.sin(half)
            self._quaternions, self._first = (q, q * -1), (float(q[0, 0]), float(q[0, 3]))
            self._yaw, self._flipped = yaw, None
        # q and -q are the same attitude: pick the sign nearest the vehicle's so the error is small.
        # (in plain floats: numpy's scalar arithmetic was most of this test's cost)
        w, _, _, z = q_now.tolist()
        flipped = self._first[0] * w + self._first[1] * z < 0
        if flipped is not self._flipped:
            ref[:, 6:10] = self._quaternions[flipped]
            self._flipped = flipped
        return ref
