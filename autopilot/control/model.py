"""The autopilot's model of the vehicle, in CasADi symbols (paper section 2, eqs. 1-6).

State x = [p(3), v(3), q(4), w(3)] (ENU position and velocity, quaternion body FLU -> world, body
rates), input U = [F, tau_x, tau_y, tau_z]. Two variants: "plain" (rigid body, eqs. 1 and 3) and
"aero" (adds translational drag eq. 4, rotational drag eq. 6 and the gyroscopic torque eq. 5 with
the section 2.1 rotor-speed linearisation, and, when its coefficients are not zero, rotor drag
-(sum_i w_i) R diag(k_d, k_d, k_z) v_b, Faessler et al. RA-L 2018, with w_i = sqrt(t_i / kT) from the
rotor thrusts the OCP decides, ocp.thrust_step). This is the model the OCP is built from; the
simulator's truth dynamics are written separately (sitl/vehicle/dynamics.py) and the two cross-check.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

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


def dynamics_expr(airframe: Airframe, variant: str, x: ca.SX, u: ca.SX, force_ext=None,
                  rotor_speed_sum=None, rotor_drag=(0.0, 0.0)) -> ca.SX:
    """dx/dt for state x and input u (CasADi expressions); `force` is an external force in the world
    frame (N), the disturbance the offset-free NMPC estimates; the aero variant adds rotor drag for a
    rotor speed sum (rad/s) and coefficients (k_d, k_z) that are not zero."""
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
        if rotor_speed_sum is not None and any(rotor_drag):
            kd, kz = rotor_drag
            force -= rot @ (rotor_speed_sum * np.array([kd, kd, kz]) * v_body)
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
             with_force: bool = False, rotor_drag=None) -> ca.Function:
    """F(x, u) -> x after dt of fixed-step RK4 with u held; F(x, u, d) with an external world force d
    (N, held too) when `with_force`; F(x, u, d, s) with the rotor speed sum s (rad/s, held) when
    `rotor_drag` = (k_d, k_z) is given."""
    x, u, d, ws = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", 3), ca.SX.sym("s")
    xd = ca.SX.sym("xd", NX)
    f = ca.Function("f", [xd, u, d, ws], [dynamics_expr(airframe, variant, xd, u, d if with_force else None,
                                                        ws if rotor_drag else None, rotor_drag or (0.0, 0.0))])
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u, d, ws)
        k2 = f(xk + h / 2 * k1, u, d, ws)
        k3 = f(xk + h / 2 * k2, u, d, ws)
        k4 = f(xk + h * k3, u, d, ws)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if rotor_drag:
        return ca.Function("F", [x, u, d, ws], [xk], ["x", "u", "d", "s"], ["x_next"])
    if with_force:
        return ca.Function("F", [x, u, d], [xk], ["x", "u", "d"], ["x_next"])
    return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])


# ---- an identified model (MODEL.json, written by `quadpilot identify`) ------------------------------

MODEL_FIELDS = ("hover_thrust_scale", "rotor_drag_xy", "rotor_drag_z", "drag_translational")
HOVER_SCALE_RANGE = (1 / 1.5, 1 / 0.5)  # a model mass off by more than 50% is refused


class ModelFileError(ValueError):
    """A MODEL.json that cannot be used; the message is one line naming the file and the field."""


@dataclass(frozen=True)
class IdentifiedModel:
    """What identify fits, as the OCP uses it: the thrust a newton of command really gives (the model's
    mass becomes mass / scale), rotor drag (k_d, k_z) and the eq. 4 drag coefficients."""

    hover_thrust_scale: float
    rotor_drag_xy: float
    rotor_drag_z: float
    drag_translational: tuple[float, float, float]

    def airframe(self, base: Airframe) -> Airframe:
        return replace(base, mass_kg=base.mass_kg / self.hover_thrust_scale,
                       drag_translational=tuple(self.drag_translational))


def load_model_file(path) -> IdentifiedModel:
    """Read and check a MODEL.json: present, JSON, every field a finite number, drag not negative,
    the mass within 50%."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{path}: not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ModelFileError(f"{path}: not a JSON object")
    model = data.get("model", data)
    values = {}
    for name in MODEL_FIELDS:
        if name not in model:
            raise ModelFileError(f"{path}: field {name!r} is missing")
        raw = model[name]
        items = raw if name == "drag_translational" else [raw]
        if (name == "drag_translational" and (not isinstance(raw, list) or len(raw) != 3)) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in items):
            raise ModelFileError(f"{path}: field {name!r} must be "
                                 + ("three finite numbers" if name == "drag_translational" else "a finite number"))
        if name != "hover_thrust_scale" and any(v < 0 for v in items):
            raise ModelFileError(f"{path}: field {name!r} is negative ({raw}): drag cannot push")
        values[name] = tuple(float(v) for v in items) if name == "drag_translational" else float(raw)
    lo, hi = HOVER_SCALE_RANGE
    if not lo <= values["hover_thrust_scale"] <= hi:
        raise ModelFileError(f"{path}: field 'hover_thrust_scale' is {values['hover_thrust_scale']:g}: the "
                             f"model's mass would be off by more than 50% (allowed {lo:.3f} to {hi:g})")
    return IdentifiedModel(**values)
