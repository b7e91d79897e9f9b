"""The simulator's truth dynamics: a rigid quadrotor with motor lag, drag, gyroscopic torque and ground.

Written independently of the autopilot's CasADi model (autopilot/control/) so that the two can
cross-check each other. Pure module: no I/O, no controllers.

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
derivative here is the ideal world's, the OCP's model, unchanged to the bit.

Ground contact (z = 0 is home ground level), a simple hard contact applied after each RK4 step:
if the new z is below 0, the vehicle is on the ground: z = 0, v = 0 (vertical stop and full static
friction), omega = 0 and the attitude is levelled to its yaw only (it stands on its legs; a vehicle
that was already resting keeps its attitude bit for bit, so ground rest has no round-off drift). A vehicle
resting with thrust below its weight thus stays exactly at rest (each step's fall of g dt^2/2 is
projected back); with thrust above its weight the step ends above ground and it lifts off. Rotor
speeds are untouched by contact. The accelerometer on the ground reads the contact force: with the
vehicle held still, the specific force is R^T [0, 0, g].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from autopilot.airframe import GRAVITY, REALISTIC, Airframe, RealisticParameters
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


@lru_cache(maxsize=32)
def _make_rhs(airframe: Airframe):
    """Scalar (pure-Python float) right-hand sides, with the airframe's constants in closures."""
    m = float(airframe.mass_kg)
    inv_m = 1.0 / m
    g = float(GRAVITY)
    jx, jy, jz = (float(j) for j in airframe.inertia_kg_m2)
    ijx, ijy, ijz = 1.0 / jx, 1.0 / jy, 1.0 / jz
    kvx, kvy, kvz = (float(k) for k in airframe.drag_translational)
    kex, key, kez = (float(k) for k in airframe.drag_rotational)
    jr = float(airframe.rotor_inertia_kg_m2)
    kt = float(airframe.k_thrust)
    M = airframe.mixer
    (m00, m01, m02, m03), (m10, m11, m12, m13), (m20, m21, m22, m23), (m30, m31, m32, m33) = (
        [float(v) for v in row] for row in M)
    s0, s1, s2, s3 = (float(s) for s in airframe.rotor_spin)
    lin_gain = 1.0 / (2.0 * airframe.k_moment * airframe.k_thrust * airframe.hover_rotor_speed_rad_s)
    inv_tau = 1.0 / float(airframe.motor_time_constant_s)

    def rigid(x, F, tx, ty, tz, om, drag, wind, fext):
        """13-state derivative (tuple) for U = [F, tx, ty, tz] and gyro rotor-speed sum om."""
        vx, vy, vz, qw, qx, qy, qz, wbx, wby, wbz = x[3:13]
        # rotation matrix body -> world
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        r00 = 1.0 - 2.0 * (yy + zz)
        r01 = 2.0 * (xy - wz_)
        r02 = 2.0 * (xz + wy_)
        r10 = 2.0 * (xy + wz_)
        r11 = 1.0 - 2.0 * (xx + zz)
        r12 = 2.0 * (yz - wx_)
        r20 = 2.0 * (xz - wy_)
        r21 = 2.0 * (yz + wx_)
        r22 = 1.0 - 2.0 * (xx + yy)
        fx, fy, fz = fext
        fx += F * r02
        fy += F * r12
        fz += F * r22
        if drag:
            ax_, ay_, az_ = wind
            ax_ = vx - ax_
            ay_ = vy - ay_
            az_ = vz - az_
            # body-frame air-relative velocity, R^T (v - wind)
            bx = r00 * ax_ + r10 * ay_ + r20 * az_
            by = r01 * ax_ + r11 * ay_ + r21 * az_
            bz = r02 * ax_ + r12 * ay_ + r22 * az_
            dx = -kvx * bx * abs(bx)
            dy = -kvy * by * abs(by)
            dz = -kvz * bz * abs(bz)
            fx += r00 * dx + r01 * dy + r02 * dz
            fy += r10 * dx + r11 * dy + r12 * dz
            fz += r20 * dx + r21 * dy + r22 * dz
            tx -= kex * wbx * abs(wbx)
            ty -= key * wby * abs(wby)
            tz -= kez * wbz * abs(wbz)
        # gyroscopic torque, eq. 5
        tx += jr * wby * om
        ty -= jr * wbx * om
        # Euler: J w' = tau - w x J w
        hx, hy, hz = jx * wbx, jy * wby, jz * wbz
        return (
            vx, vy, vz,
            fx * inv_m, fy * inv_m, fz * inv_m - g,
            -0.5 * (qx * wbx + qy * wby + qz * wbz),
            0.5 * (qw * wbx + qy * wbz - qz * wby),
            0.5 * (qw * wby - qx * wbz + qz * wbx),
            0.5 * (qw * wbz + qx * wby - qy * wbx),
            (tx - (wby * hz - wbz * hy)) * ijx,
            (ty - (wbz * hx - wbx * hz)) * ijy,
            (tz - (wbx * hy - wby * hx)) * ijz,
        )

    def mix(w0, w1, w2, w3):
        """[F, tx, ty, tz] from rotor speeds (F_i = kT w|w|, signed for reversed rotors)."""
        f0, f1, f2, f3 = kt * w0 * abs(w0), kt * w1 * abs(w1), kt * w2 * abs(w2), kt * w3 * abs(w3)
        return (m00 * f0 + m01 * f1 + m02 * f2 + m03 * f3,
                m10 * f0 + m11 * f1 + m12 * f2 + m13 * f3,
                m20 * f0 + m21 * f1 + m22 * f2 + m23 * f3,
                m30 * f0 + m31 * f1 + m32 * f2 + m33 * f3)

    def full(x, wc, om_fixed, drag, wind, fext, lag):
        """17-state derivative (tuple). wc: commanded rotor speeds; om_fixed: Omega or None (actual)."""
        w0, w1, w2, w3 = x[13:17]
        F, tx, ty, tz = mix(w0, w1, w2, w3)
        om = s0 * w0 + s1 * w1 + s2 * w2 + s3 * w3 if om_fixed is None else om_fixed
        d = rigid(x, F, tx, ty, tz, om, drag, wind, fext)
        if lag:
            c0, c1, c2, c3 = wc
            return d + ((c0 - w0) * inv_tau, (c1 - w1) * inv_tau,
                        (c2 - w2) * inv_tau, (c3 - w3) * inv_tau)
        return d + (0.0, 0.0, 0.0, 0.0)

    return rigid, mix, full, lin_gain


def _vec3(v) -> tuple[float, float, float]:
    a, b, c = (v.tolist() if isinstance(v, np.ndarray) else v)
    return float(a), float(b), float(c)


def rigid_body_derivative(airframe: Airframe, x13, U, drag: bool = True, wind=(0.0, 0.0, 0.0),
                          f_ext=(0.0, 0.0, 0.0), omega_sum=None) -> np.ndarray:
    """Derivative of the 13-state [p, v, q, omega] for the input U = [F, tau_x, tau_y, tau_z] (N, N·m).

    `omega_sum` is Omega = sum_i spin_i w_i (rad/s) for the gyroscopic term; None uses the paper's
    linearised value from U[3] (linearised_omega_sum). `wind` (ENU m/s) and `f_ext` (ENU N) as in
    Dynamics.step. No motor lag, rotor limits or ground here: U acts directly. Extra entries of x13
    beyond 13 (rotor speeds) are ignored.
    """
    rigid, _, _, lin_gain = _make_rhs(airframe)
    x = np.asarray(x13, dtype=float).tolist()
    F, tx, ty, tz = (float(u) for u in np.asarray(U, dtype=float).ravel())
    om = tz * lin_gain if omega_sum is None else float(omega_sum)
    return np.array(rigid(x, F, tx, ty, tz, om, bool(drag), _vec3(wind), _vec3(f_ext)))


class Dynamics:
    """The truth vehicle: an airframe, the effects switched on, and the integration step dt (s)."""

    def __init__(self, airframe: Airframe, effects: Effects = Effects(), dt: float = 0.002,
                 params: RealisticParameters = REALISTIC, spread: aero.MotorSpread = aero.MotorSpread()):
        if not dt > 0:
            raise ValueError("dt must be positive")
        self.airframe = airframe
        self.effects = effects
        self.dt = float(dt)
        self._rigid, self._mix, self._full, self._lin_gain = _make_rhs(airframe)
        if effects.realistic or spread != aero.MotorSpread():
            self._full = aero.make_full(airframe, params, spread, effects.rotor_aero, effects.ground_effect,
                                        effects.drag_form, self._rigid)
        self._wmax = float(airframe.rotor_speed_max_rad_s)
        self._wmin = float(airframe.rotor_speed_min_rad_s)
        # The highest rotor speed the power supply allows (battery.py lowers it as the voltage sags).
        self.rotor_speed_cap = self._wmax

    # -- helpers -------------------------------------------------------------------------------
    def rotor_speed_command(self, motor_cmd_normalised) -> tuple[float, float, float, float]:
        """w_cmd = u * rotor_speed_max, clipped to the rotor range when rotor_limits is on."""
        u = motor_cmd_normalised.tolist() if isinstance(motor_cmd_normalised, np.ndarray) \
            else list(motor_cmd_normalised)
        wmax = self._wmax
        wc = [float(ui) * wmax for ui in u]
        if len(wc) != 4:
            raise ValueError("motor command must have 4 entries")
        if self.effects.rotor_limits:
            lo, hi = self._wmin, self.rotor_speed_cap
            wc = [lo if w < lo else hi if w > hi else w for w in wc]
        return tuple(wc)

    def _omega_fixed(self, wc):
        """Omega for the gyro term if it does not come from the rotor states, else None."""
        if self.effects.gyro_rotor_speeds == "linearised":
            return self._mix(*wc)[3] * self._lin_gain  # from the commanded tau_z
        return None

    # -- the step ------------------------------------------------------------------------------
    def step(self, x17: np.ndarray, motor_cmd_normalised, wind=(0.0, 0.0, 0.0),
             f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
        """One RK4 step of dt from x17 with the motor command (4 values in [0, 1]) held; a new array."""
        eff = self.effects
        wc = self.rotor_speed_command(motor_cmd_normalised)
        wind = _vec3(wind)
        f_ext = _vec3(f_ext)
        s = x17.tolist()
        lag = eff.motor_lag
        if not lag:
            s[13:17] = wc
        om = self._omega_fixed(wc)
        drag = eff.drag
        full = self._full
        h = self.dt
        h2 = 0.5 * h
        k1 = full(s, wc, om, drag, wind, f_ext, lag)
        k2 = full([a + h2 * b for a, b in zip(s, k1)], wc, om, drag, wind, f_ext, lag)
        k3 = full([a + h2 * b for a, b in zip(s, k2)], wc, om, drag, wind, f_ext, lag)
        k4 = full([a + h * b for a, b in zip(s, k3)], wc, om, drag, wind, f_ext, lag)
        h6 = h / 6.0
        n = [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
        # unit quaternion
        qw, qx, qy, qz = n[6:10]
        inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        n[6:10] = qw * inv, qx * inv, qy * inv, qz * inv
        if eff.rotor_limits:
            lo, hi = self._wmin, self.rotor_speed_cap
            n[13:17] = [lo if w < lo else hi if w > hi else w for w in n[13:17]]
        if eff.ground and n[2] < 0.0:
            n[2] = 0.0
            if s[2] <= 0.0 and s[7] == 0.0 and s[8] == 0.0 and not any(s[3:6]) and not any(s[10:13]):
                qw, qz = s[6], s[9]  # was resting already: contact holds it exactly as it was
            else:  # touchdown: level to the yaw-only attitude of the same heading
                qw, qx, qy, qz = n[6:10]
                yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                qw, qz = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
            n[3:13] = (0.0, 0.0, 0.0, qw, 0.0, 0.0, qz, 0.0, 0.0, 0.0)
        return np.array(n)

    def derivative(self, x17: np.ndarray, motor_cmd_normalised, wind=(0.0, 0.0, 0.0),
                   f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
        """The 17-state derivative in the air (no ground contact), with this object's effects."""
        wc = self.rotor_speed_command(motor_cmd_normalised)
        s = np.asarray(x17, dtype=float).tolist()
        if not self.effects.motor_lag:
            s[13:17] = wc
        return np.array(self._full(s, wc, self._omega_fixed(wc), self.effects.drag, _vec3(wind),
                                   _vec3(f_ext), self.effects.motor_lag))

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
