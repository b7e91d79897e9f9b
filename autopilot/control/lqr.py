"""The NMPC's fallback: a discrete LQR designed on the model linearised at hover.

Used for the ticks where the NMPC has no usable solution (failed, non-finite, or late in real time):
it needs no solver, so it always answers, and the NMPC takes over again as soon as it solves. It uses
the NMPC's own weights, so the two controllers want the same thing and the hand-over is smooth.

The quaternion's scalar part has no first-order dynamics at hover, which makes the 13-state model
unstabilisable; the design drops it and controls (p, v, q_x, q_y, q_z, w). Inputs are the four rotor
thrusts about their hover value, clipped to the rotor limits.
"""

from __future__ import annotations

import casadi as ca
import control
import numpy as np

from autopilot.control import ocp

REDUCED = [i for i in range(ocp.NX) if i != 6]  # all states but q_w


class HoverLqr:
    def __init__(self, config: ocp.OcpConfig, period_s: float,
                 state_weights=ocp.DEFAULT_STATE_WEIGHTS, input_weights=ocp.DEFAULT_INPUT_WEIGHTS):
        step = ocp.thrust_step(config, dt=period_s)
        x, t = ca.SX.sym("x", ocp.NX), ca.SX.sym("t", ocp.NU)
        jac = ca.Function("hover_jacobians", [x, t], [ca.jacobian(step(x, t, np.zeros(3)), x),
                                          ca.jacobian(step(x, t, np.zeros(3)), t)])
        x_hover = np.zeros(ocp.NX)
        x_hover[6] = 1.0
        self.t_hover = np.full(ocp.NU, config.airframe.hover_thrust_n / ocp.NU)
        a, b = (np.asarray(m) for m in jac(x_hover, self.t_hover))
        a, b = a[np.ix_(REDUCED, REDUCED)], b[REDUCED, :]
        mixer = config.airframe.mixer
        q = np.diag(np.asarray(state_weights, dtype=float)[REDUCED]) + 1e-6 * np.eye(len(REDUCED))
        r = mixer.T @ np.diag(input_weights) @ mixer  # the NMPC's |M t - u_ref|^2_R
        self.gain, _, _ = control.dlqr(a, b, q, r)
        self.mixer = mixer
        self.t_min, self.t_max = ocp.rotor_thrust_bounds(config)

    def rotor_thrusts(self, x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        err = np.asarray(x, dtype=float) - np.asarray(x_ref, dtype=float)
        if np.dot(x[6:10], x_ref[6:10]) < 0:  # q and -q are one attitude: compare like with like
            err[6:10] = x[6:10] + x_ref[6:10]
        t = self.t_hover - self.gain @ err[REDUCED]
        return np.clip(t, self.t_min, self.t_max)

    def input(self, x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        """U = [F, tau] for state x and reference state x_ref (13 each)."""
        return self.mixer @ self.rotor_thrusts(x, x_ref)
