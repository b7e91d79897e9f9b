"""The realistic world's rotor aerodynamics: the truth derivative with rotor drag, translational lift,
blade flapping, ground effect and a spread between the motors (parameters: airframe.RealisticParameters,
with their sources). Pure module: CasADi expressions, which dynamics.py compiles with its own (the world's flags select
these effects at run time).

Per rotor i at r_i = (x_i, y_i, 0) in the body frame, spinning at w_i (RotorPy's Multirotor model,
rotorpy/vehicles/multirotor.py compute_body_wrench, which the tests cross-check to 1e-9):

    u_i   = v_b + omega x r_i                      local airspeed at the hub, v_b = R^T (v - wind)
    T_i   = kT_i w_i|w_i| g_i  +  k_h (u_ix^2 + u_iy^2)          thrust (translational lift)
    H_i   = -w_i diag(k_d, k_d, k_z) u_i                         rotor drag ("H force")
    M_i   = r_i x (H_i + T_i e_z) - k_flap w_i (u_i x e_z) + spin_i kM kT_i w_i|w_i| e_z
    g_i   = 1 / (1 - (R / 4 h_i)^2)   ground effect (Cheeseman & Bennett 1955), h_i the rotor's height
            above ground, z + rotor_height + (R r_i)_z, held at R/2 or more (the formula's pole is at R/4)
    D     = -|v_b| diag(c_D) v_b  (RotorPy's parasitic drag; the ideal world's eq. 4 is per axis, v|v|)
    w_i'  = (w_cmd,i - w_i) / tau_i

with kT_i, tau_i each rotor's own (motor spread). The rigid body, the rotational drag (eq. 6) and the
gyroscopic torque (eq. 5) are dynamics.py's.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from autopilot.airframe import REALISTIC, RealisticParameters
from autopilot.geometry import quat_to_rot_floats

DRAG_FORMS = ("axis", "norm")


@dataclass(frozen=True)
class MotorSpread:
    """Each rotor's thrust coefficient and time constant relative to the airframe's."""

    thrust_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    time_constant_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)

    @staticmethod
    def draw(rng: np.random.Generator, params: RealisticParameters = REALISTIC) -> "MotorSpread":
        """Normal draws of the parameters' sigmas, clipped at 3 sigma (no motor is off by more)."""
        def scales(sigma):
            return tuple(float(1.0 + sigma * z) for z in np.clip(rng.standard_normal(4), -3.0, 3.0))
        return MotorSpread(scales(params.thrust_spread), scales(params.time_constant_spread))


def ground_effect_gain(rotor_height_m, radius_m):
    """Cheeseman-Bennett T_IGE / T_OGE at a rotor height (held at R/2 or more); floats or CasADi symbols."""
    half = 0.5 * radius_m
    h = (ca.if_else(half > rotor_height_m, half, rotor_height_m) if isinstance(rotor_height_m, ca.SX)
         else max(rotor_height_m, half))
    return 1.0 / (1.0 - (radius_m / (4.0 * h)) ** 2)


def full(c, x, wc, om_fixed, wind, fext, rigid):
    """The 17-state derivative (a list of CasADi scalars) with this module's effects. c: the named
    parameters of dynamics.PARAMETERS (their flags select the effects), x: the state's 17 scalars,
    wc: the commanded rotor speeds, om_fixed: Omega when c["gyro_linearised"], `rigid`: dynamics'
    rigid-body derivative."""
    vx, vy, vz, qw, qx, qy, qz, wbx, wby, wbz = x[3:13]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_to_rot_floats((qw, qx, qy, qz))  # body -> world
    ax_, ay_, az_ = vx - wind[0], vy - wind[1], vz - wind[2]
    bx = r00 * ax_ + r10 * ay_ + r20 * az_
    by = r01 * ax_ + r11 * ay_ + r21 * az_
    bz = r02 * ax_ + r12 * ay_ + r22 * az_
    kd, kz, kh, kf, km = c["kd"], c["kz"], c["kh"], c["kf"], c["km"]
    fbx = fby = 0.0  # body force apart from the rotors' thrust along z
    thrust = tx = ty = tz = om = 0.0
    rotor_accel = []
    for i, (w, cmd) in enumerate(zip(x[13:17], wc)):
        rx, ry, spin, kt, inv_tau = c[f"rx{i}"], c[f"ry{i}"], c[f"s{i}"], c[f"kt{i}"], c[f"inv_tau{i}"]
        ux, uy, uz = bx - wbz * ry, by + wbz * rx, bz + wbx * ry - wby * rx
        t_static = kt * w * ca.fabs(w)
        gain = ground_effect_gain(x[2] + c["hub"] + r20 * rx + r21 * ry, c["radius"])
        t = ca.if_else(c["ground_effect"], t_static * gain, t_static)
        t = t + kh * (ux * ux + uy * uy)
        hx, hy, hz = -w * kd * ux, -w * kd * uy, -w * kz * uz
        fz = t + hz
        fbx = fbx + hx
        fby = fby + hy
        thrust = thrust + fz
        tx = tx + (ry * fz - kf * w * uy)
        ty = ty + (-rx * fz + kf * w * ux)
        tz = tz + (rx * hy - ry * hx + spin * km * t_static)
        om = om + spin * w
        rotor_accel.append(ca.if_else(c["lag"], (cmd - w) * inv_tau, 0.0))
    speed = ca.sqrt(bx * bx + by * by + bz * bz)
    sx, sy, sz = (ca.if_else(c["norm_drag"], speed, ca.fabs(b)) for b in (bx, by, bz))
    drag = c["drag"]
    fbx = ca.if_else(drag, fbx - c["kvx"] * bx * sx, fbx)
    fby = ca.if_else(drag, fby - c["kvy"] * by * sy, fby)
    thrust = ca.if_else(drag, thrust - c["kvz"] * bz * sz, thrust)
    tx = ca.if_else(drag, tx - c["kex"] * wbx * ca.fabs(wbx), tx)
    ty = ca.if_else(drag, ty - c["key"] * wby * ca.fabs(wby), ty)
    tz = ca.if_else(drag, tz - c["kez"] * wbz * ca.fabs(wbz), tz)
    # the body x/y forces enter the rigid body as world forces, the rest through its [F, tau] input
    fext = (fext[0] + r00 * fbx + r01 * fby, fext[1] + r10 * fbx + r11 * fby, fext[2] + r20 * fbx + r21 * fby)
    d = rigid(c, x, thrust, tx, ty, tz, ca.if_else(c["gyro_linearised"], om_fixed, om), 0, wind, fext)
    return d + rotor_accel
