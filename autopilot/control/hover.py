"""The model linearised at hover and the NMPC's weights seen by a linear design: shared by the NMPC's
LQR fallback (lqr.py) and the paper's linear baselines (linear.py), so all of them want the same thing.

The reduced state is the 12 states other than q_w (it has no first-order dynamics at hover); inputs
are the four rotor thrusts about hover. Errors are taken in the reference's heading frame, where the
model (linearised at yaw 0) holds for any heading.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from autopilot.control import model, ocp
from autopilot.geometry import quat_mul

REDUCED = [i for i in range(ocp.NX) if i != 6]  # all states but q_w
NR = len(REDUCED)  # 12


def hover_thrusts(config: ocp.OcpConfig) -> np.ndarray:
    return np.full(ocp.NU, config.airframe.hover_thrust_n / ocp.NU)


def hover_model(config: ocp.OcpConfig, dt: float | None = None):
    """(A, B, t_hover) of the reduced state with rotor-thrust inputs at hover: continuous if dt is None."""
    x, t = ca.SX.sym("x", ocp.NX), ca.SX.sym("t", ocp.NU)
    x_hover = np.zeros(ocp.NX)
    x_hover[6] = 1.0
    t_hover = hover_thrusts(config)
    if dt is None:
        out = model.dynamics_expr(config.airframe, "plain", x, config.airframe.mixer @ t)
    else:
        out = ocp.thrust_step(config, dt=dt)(x, t, np.zeros(3))
    jac = ca.Function("hover_jacobians", [x, t], [ca.jacobian(out, x), ca.jacobian(out, t)])
    a, b = (np.asarray(m) for m in jac(x_hover, t_hover))
    return a[np.ix_(REDUCED, REDUCED)], b[REDUCED, :], t_hover


def weights(config: ocp.OcpConfig, state_weights, input_weights, extra_state_weights=()):
    """The NMPC's H on the reduced state (then `extra_state_weights`, e.g. a design's integrators) and
    its R seen through the mixer, |M t - u_ref|^2_R: the same objective for every linear design."""
    diag = np.concatenate([np.asarray(state_weights, dtype=float)[REDUCED], extra_state_weights])
    mixer = config.airframe.mixer
    r = mixer.T @ np.diag(input_weights) @ mixer
    return np.diag(diag) + 1e-6 * np.eye(len(diag)), r


def heading_frame_error(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The reduced error state (12) in the reference's heading frame: positions and velocities rotated
    by -yaw_ref, and the attitude error q_ref^-1 q (its vector part)."""
    q_ref = ref[6:10]
    yaw = 2.0 * np.arctan2(q_ref[3], q_ref[0])
    c, s = np.cos(yaw), np.sin(yaw)
    to_heading = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    q_err = quat_mul(q_ref * np.array([1.0, -1.0, -1.0, -1.0]), x[6:10])
    if q_err[0] < 0:
        q_err = -q_err
    return np.concatenate([to_heading @ (x[0:3] - ref[0:3]), to_heading @ (x[3:6] - ref[3:6]),
                           q_err[1:4], x[10:13]])
