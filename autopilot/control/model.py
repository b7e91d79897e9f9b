"""The autopilot's model of the vehicle, in CasADi symbols (paper section 2, eqs. 1-6).

State x = [p(3), v(3), q(4), w(3)] (ENU position and velocity, quaternion body FLU -> world, body
rates), input U = [F, tau_x, tau_y, tau_z]. Two variants: "plain" (rigid body, eqs. 1 and 3) and
"aero" (adds translational drag eq. 4, rotational drag eq. 6 and the gyroscopic torque eq. 5 with
the section 2.1 rotor-speed linearisation). This is the model the OCP is built from; the
simulator's truth dynamics are written separately (sitl/vehicle/dynamics.py) and the two cross-check.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from autopilot.airframe import GRAVITY, Airframe

NX, NU = 13, 4
VARIANTS = ("plain", "aero")


def quat_rotation(q: ca.SX) -> ca.SX:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def dynamics_expr(airframe: Airframe, variant: str, x: ca.SX, u: ca.SX, force_ext=None) -> ca.SX:
    """dx/dt for state x and input u (CasADi expressions); `force` is an external force in the world
    frame (N), the disturbance the offset-free NMPC estimates."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown model variant {variant!r}; expected one of {VARIANTS}")
    v, q, w = x[3:6], x[6:10], x[10:13]
    thrust, torque = u[0], u[1:4]
    rot = quat_rotation(q)
    inertia = np.array(airframe.inertia_kg_m2)

    force = rot @ ca.vertcat(0, 0, thrust)
    moment = torque - ca.cross(w, inertia * w)
    if variant == "aero":
        v_body = rot.T @ v
        force -= rot @ (np.array(airframe.drag_translational) * v_body * ca.fabs(v_body))
        moment -= np.array(airframe.drag_rotational) * w * ca.fabs(w)
        # Eq. 5 with rotor speeds linearised about hover (section 2.1): the signed rotor-speed sum
        # becomes tau_z / (2 kM kT w_hover).
        omega_sum = torque[2] / (
            2 * airframe.k_moment * airframe.k_thrust * airframe.hover_rotor_speed_rad_s
        )
        moment += airframe.rotor_inertia_kg_m2 * ca.vertcat(w[1], -w[0], 0) * omega_sum

    q_dot = 0.5 * ca.vertcat(
        -q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
        q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
        q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
        q[0] * w[2] + q[1] * w[1] - q[2] * w[0],
    )
    if force_ext is not None:
        force += force_ext
    accel = force / airframe.mass_kg + np.array([0.0, 0.0, -GRAVITY])
    return ca.vertcat(v, accel, q_dot, moment / inertia)


def continuous_dynamics(airframe: Airframe, variant: str) -> ca.Function:
    """f(x[13], u[4]) -> xdot[13]."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    return ca.Function("f", [x, u], [dynamics_expr(airframe, variant, x, u)], ["x", "u"], ["xdot"])


def rk4_step(airframe: Airframe, variant: str, dt: float, substeps: int = 1,
             with_force: bool = False) -> ca.Function:
    """F(x, u) -> x after dt of fixed-step RK4 with u held; F(x, u, d) with an external world force d
    (N, held too) when `with_force`."""
    x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", 3)
    xd = ca.SX.sym("xd", NX)
    f = ca.Function("f", [xd, u, d], [dynamics_expr(airframe, variant, xd, u, d if with_force else None)])
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u, d)
        k2 = f(xk + h / 2 * k1, u, d)
        k3 = f(xk + h / 2 * k2, u, d)
        k4 = f(xk + h * k3, u, d)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if with_force:
        return ca.Function("F", [x, u, d], [xk], ["x", "u", "d"], ["x_next"])
    return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])
