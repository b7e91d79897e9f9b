"""The simulator's truth dynamics: a rigid quadrotor with motor lag, drag, gyroscopic torque and ground.

Written independently of the autopilot's CasADi model (autopilot/control/) so that the two can
cross-check each other. Pure module: no I/O, no controllers; the formulas are CasADi expressions,
compiled once into the solver cache (below).

Frames and conventions (shared/DESIGN.md): world ENU (z up, g = [0, 0, -9.81]), body FLU, quaternion
q = [w, x, y, z] rotating body vectors into the world. Rotors in PX4 quad-X order (airframe.py).

State, one flat float64 array of STATE_SIZE = 17:

    x[POS]          p, position ENU, m
    x[VEL]          v, velocity ENU, m/s
    x[QUAT]         q, attitude, body FLU -> world ENU
    x[OMEGA]        omega, body rates FLU, rad/s
    x[ROTOR_SPEED]  w_rotor[4], rotor speeds, rad/s, PX4 quad-X order

Physics (García & Rosero, JAMRIS 2022, section 2, eqs. 1-6):

    p'  = v
    m v' = R(q) [0, 0, F] + m g_vec + F_drag + F_ext
           F_drag = -R(q) (K_v * v_b * |v_b|),  v_b = R(q)^T (v - wind)   (eq. 4, v|v| so that drag
           always opposes the air-relative motion; the paper writes diag(v) v)
    q'  = 1/2 q (x) [0, omega]
    J omega' = tau - omega x J omega - K_eta * omega * |omega| + tau_gyro   (eq. 6)
           tau_gyro = J_r [omega_y, -omega_x, 0] Omega,  Omega = sum_i spin_i w_i   (eq. 5)
    [F, tau_x, tau_y, tau_z] = airframe.mixer @ [F_1..F_4],  F_i = kT w_i |w_i|     (eq. 2)
    w_i' = (w_cmd_i - w_i) / motor_time_constant   (motor lag)

Sign of the gyroscopic term: a rotor turning clockwise seen from above (spin +1) has angular momentum
along -z_body, so the rotors' total is h = -J_r Omega z_body, and the torque on the airframe is
-omega x h = J_r Omega (omega x z_body) = J_r Omega [omega_y, -omega_x, 0]: the paper's eq. 5 with
airframe.rotor_spin as its signs. Yaw: tau_z = kM sum spin_i F_i, so faster CW rotors give tau_z > 0,
a counter-clockwise (positive, ENU/FLU) yaw acceleration. Pitch: tau_y = -sum x_i F_i, so more thrust
on the rear rotors gives tau_y > 0, which tilts the body x axis toward -z (nose down).

The realistic world's rotor aerodynamics, ground effect and motor spread (Effects.rotor_aero,
ground_effect, drag_form = "norm", a MotorSpread) are aero.py's derivative; with all of them off the
derivative is the one here, the ideal world's, the OCP's model (the parameter vector's flags choose,
at run time, in one compiled library).

Ground contact (z = 0 is home ground level), a simple hard contact applied after each RK4 step:
if the new z is below 0, the vehicle is on the ground: z = 0, v = 0 (vertical stop and full static
friction), omega = 0 and the attitude is levelled to its yaw only (it stands on its legs; a vehicle
that was already resting keeps its attitude bit for bit, so ground rest has no round-off drift; the
simulator's gyro reads the touchdown step's levelling as a rate, sim.py). A vehicle
resting with thrust below its weight thus stays exactly at rest (each step's fall of g dt^2/2 is
projected back); with thrust above its weight the step ends above ground and it lifts off. Rotor
speeds are untouched by contact. The accelerometer on the ground reads the contact force: with the
vehicle held still, the specific force is R^T [0, 0, g].
"""

from __future__ import annotations

import ctypes
import functools
import math
import sys
from dataclasses import dataclass

import casadi as ca
import numpy as np

from autopilot import compiled
from autopilot.airframe import GRAVITY, REALISTIC, Airframe, RealisticParameters
from autopilot.geometry import quat_to_rot_floats
from autopilot.control import codegen
from sitl.vehicle import aero

STATE_SIZE = 17
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
OMEGA = slice(10, 13)
ROTOR_SPEED = slice(13, 17)
RIGID_BODY_SIZE = 13

GYRO_ROTOR_SPEED_MODES = ("actual", "linearised")


@dataclass(frozen=True)
class Effects:
    """Which physical effects the simulator applies (all on by default)."""

    motor_lag: bool = True  # first-order rotor lag; off: rotor speeds equal the command at once
    rotor_limits: bool = True  # clip commanded and actual rotor speeds to the airframe's range
    ground: bool = True  # hard ground contact at z = 0
    drag: bool = True  # translational (eq. 4) and rotational (eq. 6) drag
    gyro_rotor_speeds: str = "actual"  # Omega for eq. 5: "actual" rotor states or "linearised" (2.1)
    # The realistic world's (aero.py), off here: the ideal world is the OCP's model.
    rotor_aero: bool = False  # rotor drag, translational lift, blade flapping
    ground_effect: bool = False  # Cheeseman-Bennett thrust gain near the ground
    drag_form: str = "axis"  # parasitic drag per body axis v|v| (eq. 4) or RotorPy's |v| v ("norm")

    def __post_init__(self):
        if self.gyro_rotor_speeds not in GYRO_ROTOR_SPEED_MODES:
            raise ValueError(f"gyro_rotor_speeds must be one of {GYRO_ROTOR_SPEED_MODES}, "
                             f"not {self.gyro_rotor_speeds!r}")
        if self.drag_form not in aero.DRAG_FORMS:
            raise ValueError(f"drag_form must be one of {aero.DRAG_FORMS}, not {self.drag_form!r}")

    @property
    def realistic(self) -> bool:
        return self.rotor_aero or self.ground_effect or self.drag_form != "axis"


IDEAL_EFFECTS = Effects()
REALISTIC_EFFECTS = Effects(rotor_aero=True, ground_effect=True, drag_form="norm")


def initial_state(airframe: Airframe, position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """At rest at `position` (ENU, m) with heading `yaw` (rad, ENU: 0 = east, CCW positive), rotors stopped."""
    x = np.zeros(STATE_SIZE)
    x[POS] = position
    x[6] = math.cos(yaw / 2)
    x[9] = math.sin(yaw / 2)
    return x


def hover_motor_command(airframe: Airframe) -> float:
    """Normalised motor command (same on all four) whose rotor speed carries the vehicle's weight."""
    return airframe.hover_rotor_speed_rad_s / airframe.rotor_speed_max_rad_s


def linearised_omega_sum(airframe: Airframe, tau_z: float) -> float:
    """Paper section 2.1: Omega = sum spin_i w_i with rotor speeds linearised about hover.

    F_i ~ kT w_h^2 + 2 kT w_h dw_i and sum spin_i = 0 give tau_z = 2 kM kT w_h Omega.
    """
    return tau_z / (2.0 * airframe.k_moment * airframe.k_thrust * airframe.hover_rotor_speed_rad_s)


# -- the formulas, in CasADi symbols -------------------------------------------------------------
# Written once as CasADi expressions, generated to C and compiled into the solver cache
# (codegen.build_cached), and called through ctypes on arrays bound once (autopilot/compiled.py): a world step
# (four derivatives of RK4, the ground, the limits, the step's mean specific force) costs a few us
# from Python, against ~25 us as plain floats. tests/test_dynamics_compiled.py checks them against the
# same formulas as Python floats. The airframe's constants, the motor spread and the world's flags are
# numbers in one parameter vector, so one library serves every airframe, seed and world.

FLAGS = ("drag", "lag", "limits", "ground", "gyro_linearised", "aero", "ground_effect", "norm_drag")
PARAMETERS = (
    "inv_m", "g", "jx", "jy", "jz", "ijx", "ijy", "ijz", "kvx", "kvy", "kvz", "kex", "key", "kez", "jr", "kt",
    *(f"m{i}{j}" for i in range(4) for j in range(4)), *(f"s{i}" for i in range(4)), "lin_gain", "inv_tau",
    "wmin", "wmax", "cap", "dt", "rate",
    *(f"{name}{i}" for i in range(4) for name in ("rx", "ry", "kt", "inv_tau")),
    "kd", "kz", "kh", "kf", "km", "radius", "hub", *FLAGS)
_INDEX = {name: i for i, name in enumerate(PARAMETERS)}
CAP = _INDEX["cap"]


def parameters(airframe: Airframe, effects: Effects, dt: float, params: RealisticParameters = REALISTIC,
               spread: aero.MotorSpread = aero.MotorSpread()) -> np.ndarray:
    """The parameter vector of the compiled functions for this vehicle and world."""
    v = dict(inv_m=1.0 / airframe.mass_kg, g=GRAVITY, jr=airframe.rotor_inertia_kg_m2, kt=airframe.k_thrust,
             lin_gain=1.0 / (2.0 * airframe.k_moment * airframe.k_thrust * airframe.hover_rotor_speed_rad_s),
             inv_tau=1.0 / airframe.motor_time_constant_s, wmin=airframe.rotor_speed_min_rad_s,
             wmax=airframe.rotor_speed_max_rad_s, cap=airframe.rotor_speed_max_rad_s, dt=dt, rate=1.0 / dt)
    for axis, j, kv, ke in zip("xyz", airframe.inertia_kg_m2, airframe.drag_translational, airframe.drag_rotational):
        v.update({f"j{axis}": j, f"ij{axis}": 1.0 / j, f"kv{axis}": kv, f"ke{axis}": ke})
    v.update({f"m{i}{j}": airframe.mixer[i][j] for i in range(4) for j in range(4)})
    for i, ((x, y), spin, k, t) in enumerate(zip(airframe.rotor_xy, airframe.rotor_spin, spread.thrust_scale,
                                                 spread.time_constant_scale)):
        v.update({f"s{i}": spin, f"rx{i}": x, f"ry{i}": y, f"kt{i}": airframe.k_thrust * k,
                  f"inv_tau{i}": 1.0 / (airframe.motor_time_constant_s * t)})
    aero_on = effects.rotor_aero
    v.update(kd=params.rotor_drag_xy * aero_on, kz=params.rotor_drag_z * aero_on,
             kh=params.translational_lift * aero_on, kf=params.flapping * aero_on, km=airframe.k_moment,
             radius=params.rotor_radius_m, hub=params.rotor_height_m)
    v.update(drag=effects.drag, lag=effects.motor_lag, limits=effects.rotor_limits, ground=effects.ground,
             gyro_linearised=effects.gyro_rotor_speeds == "linearised", ground_effect=effects.ground_effect,
             norm_drag=effects.drag_form == "norm", aero=effects.realistic or spread != aero.MotorSpread())
    return np.array([float(v[name]) for name in PARAMETERS])


def _rigid(c, x, F, tx, ty, tz, om, drag, wind, fext):
    """13-state derivative (a list) for U = [F, tx, ty, tz] and gyro rotor-speed sum om; `drag` a flag."""
    vx, vy, vz, qw, qx, qy, qz, wbx, wby, wbz = x[3:13]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_to_rot_floats((qw, qx, qy, qz))  # body -> world
    fx, fy, fz = fext
    fx = fx + F * r02
    fy = fy + F * r12
    fz = fz + F * r22
    ax_, ay_, az_ = vx - wind[0], vy - wind[1], vz - wind[2]
    # body-frame air-relative velocity, R^T (v - wind)
    bx = r00 * ax_ + r10 * ay_ + r20 * az_
    by = r01 * ax_ + r11 * ay_ + r21 * az_
    bz = r02 * ax_ + r12 * ay_ + r22 * az_
    dx = -c["kvx"] * bx * ca.fabs(bx)
    dy = -c["kvy"] * by * ca.fabs(by)
    dz = -c["kvz"] * bz * ca.fabs(bz)
    fx = ca.if_else(drag, fx + (r00 * dx + r01 * dy + r02 * dz), fx)
    fy = ca.if_else(drag, fy + (r10 * dx + r11 * dy + r12 * dz), fy)
    fz = ca.if_else(drag, fz + (r20 * dx + r21 * dy + r22 * dz), fz)
    tx = ca.if_else(drag, tx - c["kex"] * wbx * ca.fabs(wbx), tx)
    ty = ca.if_else(drag, ty - c["key"] * wby * ca.fabs(wby), ty)
    tz = ca.if_else(drag, tz - c["kez"] * wbz * ca.fabs(wbz), tz)
    # gyroscopic torque, eq. 5
    jr = c["jr"]
    tx = tx + jr * wby * om
    ty = ty - jr * wbx * om
    # Euler: J w' = tau - w x J w
    hx, hy, hz = c["jx"] * wbx, c["jy"] * wby, c["jz"] * wbz
    inv_m = c["inv_m"]
    return [
        vx, vy, vz,
        fx * inv_m, fy * inv_m, fz * inv_m - c["g"],
        -0.5 * (qx * wbx + qy * wby + qz * wbz),
        0.5 * (qw * wbx + qy * wbz - qz * wby),
        0.5 * (qw * wby - qx * wbz + qz * wbx),
        0.5 * (qw * wbz + qx * wby - qy * wbx),
        (tx - (wby * hz - wbz * hy)) * c["ijx"],
        (ty - (wbz * hx - wbx * hz)) * c["ijy"],
        (tz - (wbx * hy - wby * hx)) * c["ijz"],
    ]


def _mix(c, w):
    """[F, tx, ty, tz] from rotor speeds (F_i = kT w|w|, signed for reversed rotors)."""
    kt = c["kt"]
    f = [kt * wi * ca.fabs(wi) for wi in w]
    return [c[f"m{i}0"] * f[0] + c[f"m{i}1"] * f[1] + c[f"m{i}2"] * f[2] + c[f"m{i}3"] * f[3] for i in range(4)]


def _full(c, x, wc, om_fixed, wind, fext):
    """17-state derivative (a list): the ideal world's, or aero.py's when c["aero"]."""
    w = x[13:17]
    F, tx, ty, tz = _mix(c, w)
    om = ca.if_else(c["gyro_linearised"], om_fixed, c["s0"] * w[0] + c["s1"] * w[1] + c["s2"] * w[2] + c["s3"] * w[3])
    ideal = _rigid(c, x, F, tx, ty, tz, om, c["drag"], wind, fext) + [
        ca.if_else(c["lag"], (ci - wi) * c["inv_tau"], 0.0) for ci, wi in zip(wc, w)]
    realistic = aero.full(c, x, wc, om_fixed, wind, fext, _rigid)
    return [ca.if_else(c["aero"], a, b) for a, b in zip(realistic, ideal)]


def _clip(w, lo, hi):
    return ca.if_else(w < lo, lo, ca.if_else(w > hi, hi, w))


def _inputs():
    """The symbols every function takes: state, motor command (normalised), wind (ENU m/s), external
    force (ENU N), parameters; and what they have in common: the named parameters, the state as a list
    (rotor speeds the command when motor lag is off), the commanded rotor speeds and Omega from them."""
    x, u = ca.SX.sym("x", STATE_SIZE), ca.SX.sym("u", 4)
    wind, fext, p = ca.SX.sym("wind", 3), ca.SX.sym("fext", 3), ca.SX.sym("p", len(PARAMETERS))
    c = {name: p[i] for i, name in enumerate(PARAMETERS)}
    wc = [ui * c["wmax"] for ui in ca.vertsplit(u)]
    wc = [ca.if_else(c["limits"], _clip(w, c["wmin"], c["cap"]), w) for w in wc]
    s = ca.vertsplit(x)
    s[13:17] = [ca.if_else(c["lag"], a, w) for a, w in zip(s[13:17], wc)]
    om_fixed = _mix(c, wc)[3] * c["lin_gain"]  # from the commanded tau_z
    return (x, u, wind, fext, p), c, s, wc, om_fixed, ca.vertsplit(wind), ca.vertsplit(fext)


def step_function() -> ca.Function:
    """truth_step(x, u, wind, fext, p) -> (x_next, specific_force): one RK4 step of dt with the command
    held, the quaternion renormalised, the rotor limits and the ground contact applied (module
    docstring), and the step's mean specific force in body FLU, R(q_next)^T ((v_next - v) / dt - g):
    what a delta-velocity IMU reads, the ground's impulse at touchdown included."""
    args, c, s, wc, om, wind, fext = _inputs()
    h = c["dt"]
    h2 = 0.5 * h
    k1 = _full(c, s, wc, om, wind, fext)
    k2 = _full(c, [a + h2 * b for a, b in zip(s, k1)], wc, om, wind, fext)
    k3 = _full(c, [a + h2 * b for a, b in zip(s, k2)], wc, om, wind, fext)
    k4 = _full(c, [a + h * b for a, b in zip(s, k3)], wc, om, wind, fext)
    h6 = h / 6.0
    n = [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
    # unit quaternion
    qw, qx, qy, qz = n[6:10]
    inv = 1.0 / ca.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    n[6:10] = qw * inv, qx * inv, qy * inv, qz * inv
    n[13:17] = [ca.if_else(c["limits"], _clip(w, c["wmin"], c["cap"]), w) for w in n[13:17]]
    # ground contact
    contact = ca.logic_and(c["ground"], n[2] < 0.0)
    resting = s[2] <= 0.0
    for k in (3, 4, 5, 7, 8, 10, 11, 12):
        resting = ca.logic_and(resting, s[k] == 0.0)
    qw, qx, qy, qz = n[6:10]
    yaw = ca.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    # was resting already: contact holds it exactly as it was; touchdown: level to the yaw-only
    # attitude of the same heading
    held = (0.0, 0.0, 0.0, 0.0, ca.if_else(resting, s[6], ca.cos(0.5 * yaw)), 0.0, 0.0,
            ca.if_else(resting, s[9], ca.sin(0.5 * yaw)), 0.0, 0.0, 0.0)
    n[2:13] = [ca.if_else(contact, a, b) for a, b in zip(held, n[2:13])]
    rate = c["rate"]
    dv = [(n[3] - s[3]) * rate, (n[4] - s[4]) * rate, (n[5] - s[5]) * rate + c["g"]]
    r_t = ca.reshape(ca.vertcat(*quat_to_rot_floats(n[6:10])), 3, 3)  # R's rows as columns: R^T
    return ca.Function("truth_step", list(args), [ca.vertcat(*n), r_t @ ca.vertcat(*dv)],
                       ["x", "u", "wind", "fext", "p"], ["x_next", "specific_force"])


def derivative_function() -> ca.Function:
    """truth_derivative(x, u, wind, fext, p) -> xdot: the 17-state derivative in the air (no ground)."""
    args, c, s, wc, om, wind, fext = _inputs()
    return ca.Function("truth_derivative", list(args), [ca.vertcat(*_full(c, s, wc, om, wind, fext))],
                       ["x", "u", "wind", "fext", "p"], ["xdot"])


def rigid_function() -> ca.Function:
    """truth_rigid(x, U, om, drag, wind, fext, p) -> xdot: the 13-state rigid-body derivative for the
    input U = [F, tau_x, tau_y, tau_z] and the gyro rotor-speed sum om."""
    x, U, om, drag = ca.SX.sym("x", RIGID_BODY_SIZE), ca.SX.sym("U", 4), ca.SX.sym("om"), ca.SX.sym("drag")
    wind, fext, p = ca.SX.sym("wind", 3), ca.SX.sym("fext", 3), ca.SX.sym("p", len(PARAMETERS))
    c = {name: p[i] for i, name in enumerate(PARAMETERS)}
    d = _rigid(c, ca.vertsplit(x), *ca.vertsplit(U), om, drag, ca.vertsplit(wind), ca.vertsplit(fext))
    return ca.Function("truth_rigid", [x, U, om, drag, wind, fext, p], [ca.vertcat(*d)],
                       ["x", "U", "om", "drag", "wind", "fext", "p"], ["xdot"])


def _generate(tmp) -> list[str]:
    cg = ca.CodeGenerator("truth.c", {"with_header": False, "casadi_int": "long long int"})
    for function in (step_function(), derivative_function(), rigid_function()):
        cg.add(function)
    cg.generate(str(tmp) + "/")
    return [str(tmp / "truth.c")]


@functools.cache
def library(cache_dir=None, log=codegen.progress) -> ctypes.CDLL:
    """The compiled truth functions, built into the solver cache on first use (keyed by this module's,
    aero's and codegen's source, the CasADi version and the compiler flags)."""
    key = codegen.content_key({"truth": STATE_SIZE}, (sys.modules[__name__], aero, codegen))
    path, _ = codegen.build_cached(key, "truth", "the simulator's truth dynamics", _generate,
                                   {"functions": ["truth_step", "truth_derivative", "truth_rigid"]},
                                   cache_dir, log, lib_name="truth.so")
    return ctypes.PyDLL(str(path))  # keeps the GIL: a call of a few us costs less than releasing it


class _Rigid:
    """truth_rigid bound to its own arrays, for one airframe."""

    def __init__(self, airframe: Airframe):
        self.x, self.U, self.om, self.drag = np.zeros(RIGID_BODY_SIZE), np.zeros(4), np.zeros(1), np.zeros(1)
        self.wind, self.fext, self.xdot = np.zeros(3), np.zeros(3), np.zeros(RIGID_BODY_SIZE)
        self.p = parameters(airframe, IDEAL_EFFECTS, 1.0)
        self.call = compiled.Bound(library(), "truth_rigid", [self.x, self.U, self.om, self.drag, self.wind,
                                                             self.fext, self.p], [self.xdot])
        self.lin_gain = self.p[_INDEX["lin_gain"]]


@functools.lru_cache(maxsize=32)
def _rigid_for(airframe: Airframe) -> _Rigid:
    return _Rigid(airframe)


def rigid_body_derivative(airframe: Airframe, x13, U, drag: bool = True, wind=(0.0, 0.0, 0.0),
                          f_ext=(0.0, 0.0, 0.0), omega_sum=None) -> np.ndarray:
    """Derivative of the 13-state [p, v, q, omega] for the input U = [F, tau_x, tau_y, tau_z] (N, N·m).

    `omega_sum` is Omega = sum_i spin_i w_i (rad/s) for the gyroscopic term; None uses the paper's
    linearised value from U[3] (linearised_omega_sum). `wind` (ENU m/s) and `f_ext` (ENU N) as in
    Dynamics.step. No motor lag, rotor limits or ground here: U acts directly. Extra entries of x13
    beyond 13 (rotor speeds) are ignored.
    """
    r = _rigid_for(airframe)
    r.x[:] = np.asarray(x13, dtype=float)[:RIGID_BODY_SIZE]
    r.U[:] = np.asarray(U, dtype=float).ravel()
    r.om[0] = r.U[3] * r.lin_gain if omega_sum is None else float(omega_sum)
    r.drag[0] = bool(drag)
    r.wind[:], r.fext[:] = wind, f_ext
    r.call()
    return r.xdot.copy()


class Dynamics:
    """The truth vehicle: an airframe, the effects switched on, and the integration step dt (s)."""

    def __init__(self, airframe: Airframe, effects: Effects = Effects(), dt: float = 0.002,
                 params: RealisticParameters = REALISTIC, spread: aero.MotorSpread = aero.MotorSpread()):
        if not dt > 0:
            raise ValueError("dt must be positive")
        self.airframe = airframe
        self.effects = effects
        self.dt = float(dt)
        self._wmax = float(airframe.rotor_speed_max_rad_s)
        # The compiled functions' arguments and results, bound once.
        self._x, self._u, self._wind, self._fext = np.zeros(STATE_SIZE), np.zeros(4), np.zeros(3), np.zeros(3)
        self._p = parameters(airframe, effects, self.dt, params, spread)
        self._x_next, self._xdot = np.zeros(STATE_SIZE), np.zeros(STATE_SIZE)
        self.mean_specific_force = np.zeros(3)  # over the last step, body FLU (step_function)
        lib, args = library(), [self._x, self._u, self._wind, self._fext, self._p]
        self._step = compiled.Bound(lib, "truth_step", args, [self._x_next, self.mean_specific_force])
        self._derivative = compiled.Bound(lib, "truth_derivative", args, [self._xdot])
        # advance()'s own arrays: a loop that steps one state (the simulator) sets its inputs where
        # they change and reads the state where it is, with nothing copied in or out per step.
        self.state, self.command = np.zeros(STATE_SIZE), np.zeros(4)
        self.wind, self.f_ext = np.zeros(3), np.zeros(3)
        self.next_state = np.zeros(STATE_SIZE)  # predict()'s
        self._advance = compiled.Bound(lib, "truth_step", [self.state, self.command, self.wind, self.f_ext, self._p],
                                       [self.next_state, self.mean_specific_force])

    @property
    def rotor_speed_cap(self) -> float:
        """The highest rotor speed the power supply allows (battery.py lowers it as the voltage sags)."""
        return float(self._p[CAP])

    @rotor_speed_cap.setter
    def rotor_speed_cap(self, value: float) -> None:
        self._p[CAP] = value

    def _set(self, x17, motor_cmd_normalised, wind, f_ext) -> None:
        if len(motor_cmd_normalised) != 4:
            raise ValueError("motor command must have 4 entries")
        self._x[:] = x17
        self._u[:] = motor_cmd_normalised
        self._wind[:] = wind
        self._fext[:] = f_ext

    # -- the step ------------------------------------------------------------------------------
    def step(self, x17: np.ndarray, motor_cmd_normalised, wind=(0.0, 0.0, 0.0),
             f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
        """One RK4 step of dt from x17 with the motor command (4 values in [0, 1]) held; a new array.
        The step's mean specific force is then in mean_specific_force (overwritten by the next step)."""
        self._set(x17, motor_cmd_normalised, wind, f_ext)
        self._step()
        return self._x_next.copy()

    def advance(self) -> None:
        """step() of `state` in place, with `command`, `wind` and `f_ext` as they are (the same arithmetic)."""
        self.predict()
        self.commit()

    def predict(self) -> None:
        """advance() without applying it: the next state in `next_state` (and the step's mean specific
        force in mean_specific_force), `state` untouched, until commit()."""
        self._advance()

    def commit(self) -> None:
        """Apply the step predict() worked out (advance() is predict() then commit())."""
        self.state[:] = self.next_state

    def derivative(self, x17: np.ndarray, motor_cmd_normalised, wind=(0.0, 0.0, 0.0),
                   f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
        """The 17-state derivative in the air (no ground contact), with this object's effects; a new array."""
        self._set(x17, motor_cmd_normalised, wind, f_ext)
        self._derivative()
        return self._xdot.copy()

    def on_ground(self, x17: np.ndarray, motor_cmd_normalised=None, wind=(0.0, 0.0, 0.0),
                  f_ext=(0.0, 0.0, 0.0)) -> bool:
        """True when ground contact holds the vehicle: z <= 0, not climbing, net force not upward."""
        if not self.effects.ground or x17[2] > 0.0 or x17[5] > 0.0:
            return False
        cmd = motor_cmd_normalised if motor_cmd_normalised is not None else \
            np.asarray(x17[ROTOR_SPEED]) / self._wmax
        return self.derivative(x17, cmd, wind, f_ext)[5] <= 0.0

    def specific_force_body(self, x17: np.ndarray, motor_cmd_normalised=None, wind=(0.0, 0.0, 0.0),
                            f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Accelerometer reading, body FLU, m/s²: (all forces except gravity) / m, rotated into body.

        Thrust comes from the rotor-speed states (or, with motor_lag off, from the command, which is
        then required). On the ground the contact force holds the vehicle still: R^T [0, 0, g].
        """
        x17 = np.asarray(x17, dtype=float)
        if motor_cmd_normalised is None:
            if not self.effects.motor_lag:
                raise ValueError("with motor_lag off the rotor speeds are the command: pass it")
            cmd = x17[ROTOR_SPEED] / self._wmax
        else:
            cmd = motor_cmd_normalised
        q = x17[QUAT].tolist()
        w, x, y, z = q
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        if self.on_ground(x17, cmd, wind, f_ext):
            return GRAVITY * np.array([r20, r21, r22])  # R^T [0, 0, g]: third row of R
        a = self.derivative(x17, cmd, wind, f_ext)[VEL]
        a_ng = a + np.array([0.0, 0.0, GRAVITY])  # world, non-gravitational
        R = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [r20, r21, r22],
        ])
        return R.T @ a_ng
