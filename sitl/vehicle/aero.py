"""The realistic world's rotor aerodynamics: the truth derivative with rotor drag, translational lift,
blade flapping, ground effect and a spread between the motors (parameters: airframe.RealisticParameters,
with their sources). Pure module, used by dynamics.Dynamics when any of these effects is on.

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

import math
from dataclasses import dataclass

import numpy as np

from autopilot.airframe import REALISTIC, Airframe, RealisticParameters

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


def ground_effect_gain(rotor_height_m: float, radius_m: float) -> float:
    """Cheeseman-Bennett T_IGE / T_OGE at a rotor height (held at R/2 or more)."""
    h = max(rotor_height_m, 0.5 * radius_m)
    return 1.0 / (1.0 - (radius_m / (4.0 * h)) ** 2)


def make_full(airframe: Airframe, params: RealisticParameters, spread: MotorSpread, rotor_aero: bool,
              ground_effect: bool, drag_form: str, rigid):
    """The 17-state derivative full(x, wc, om_fixed, drag, wind, fext, lag) of dynamics._make_rhs with
    this module's effects; `rigid` is dynamics' rigid-body derivative."""
    if drag_form not in DRAG_FORMS:
        raise ValueError(f"drag_form must be one of {DRAG_FORMS}, not {drag_form!r}")
    norm_drag = drag_form == "norm"
    rotors = [(float(x), float(y), float(s), float(airframe.k_thrust * k), 1.0 / (airframe.motor_time_constant_s * t))
              for (x, y), s, k, t in zip(airframe.rotor_xy, airframe.rotor_spin, spread.thrust_scale,
                                         spread.time_constant_scale)]
    kd, kz, kh, kf = params.rotor_drag_xy, params.rotor_drag_z, params.translational_lift, params.flapping
    if not rotor_aero:
        kd = kz = kh = kf = 0.0
    km = float(airframe.k_moment)
    radius, hub = params.rotor_radius_m, params.rotor_height_m
    cdx, cdy, cdz = (float(c) for c in airframe.drag_translational)
    kex, key, kez = (float(k) for k in airframe.drag_rotational)

    def full(x, wc, om_fixed, drag, wind, fext, lag):
        vx, vy, vz, qw, qx, qy, qz, wbx, wby, wbz = x[3:13]
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz_), 2.0 * (xz + wy_)
        r10, r11, r12 = 2.0 * (xy + wz_), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx_)
        r20, r21, r22 = 2.0 * (xz - wy_), 2.0 * (yz + wx_), 1.0 - 2.0 * (xx + yy)
        ax_, ay_, az_ = vx - wind[0], vy - wind[1], vz - wind[2]
        bx = r00 * ax_ + r10 * ay_ + r20 * az_
        by = r01 * ax_ + r11 * ay_ + r21 * az_
        bz = r02 * ax_ + r12 * ay_ + r22 * az_
        fbx = fby = fbz = 0.0  # body force apart from the rotors' thrust along z
        thrust = tx = ty = tz = 0.0
        om = 0.0
        rotor_accel = []
        for (rx, ry, spin, kt, inv_tau), w, c in zip(rotors, x[13:17], wc):
            ux, uy, uz = bx - wbz * ry, by + wbz * rx, bz + wbx * ry - wby * rx
            t_static = kt * w * abs(w)
            t = t_static
            if ground_effect:
                t *= ground_effect_gain(x[2] + hub + r20 * rx + r21 * ry, radius)
            t += kh * (ux * ux + uy * uy)
            hx, hy, hz = -w * kd * ux, -w * kd * uy, -w * kz * uz
            fz = t + hz
            fbx += hx
            fby += hy
            thrust += fz
            tx += ry * fz - kf * w * uy
            ty += -rx * fz + kf * w * ux
            tz += rx * hy - ry * hx + spin * km * t_static
            om += spin * w
            rotor_accel.append((c - w) * inv_tau if lag else 0.0)
        if drag:
            if norm_drag:
                speed = math.sqrt(bx * bx + by * by + bz * bz)
                fbx -= cdx * bx * speed
                fby -= cdy * by * speed
                thrust -= cdz * bz * speed
            else:
                fbx -= cdx * bx * abs(bx)
                fby -= cdy * by * abs(by)
                thrust -= cdz * bz * abs(bz)
            tx -= kex * wbx * abs(wbx)
            ty -= key * wby * abs(wby)
            tz -= kez * wbz * abs(wbz)
        # the body x/y forces enter the rigid body as world forces, the rest through its [F, tau] input
        fext = (fext[0] + r00 * fbx + r01 * fby, fext[1] + r10 * fbx + r11 * fby, fext[2] + r20 * fbx + r21 * fby)
        d = rigid(x, thrust, tx, ty, tz, om if om_fixed is None else om_fixed, False, wind, fext)
        return d + tuple(rotor_accel)

    return full
