"""The simulator's compiled truth dynamics (CasADi-generated C, sitl/vehicle/dynamics.py and aero.py)
against the same formulas as plain Python floats (as the simulator computed them before they were
generated to C): derivatives and RK4 steps of every world and effect agree to floating-point noise,
through flight, touchdown, ground rest, rotor limits and the battery's cap, and so does the step's
mean specific force. A formula changed on one side only (a term dropped, a flag ignored, the ground
contact or the limits skipped) fails here."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from autopilot.airframe import GRAVITY, QUADX_1KG, REALISTIC, Airframe, RealisticParameters
from autopilot.geometry import quat_to_rot
from sitl.vehicle import aero, dynamics
from sitl.vehicle.dynamics import (IDEAL_EFFECTS, QUAT, REALISTIC_EFFECTS, ROTOR_SPEED, VEL, Dynamics, Effects,
                                   rigid_body_derivative)

RTOL, ATOL = 1e-12, 1e-12


# -- the reference: the formulas as Python floats ----------------------------------------------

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


def _ground_effect_gain(rotor_height_m: float, radius_m: float) -> float:
    """Cheeseman-Bennett T_IGE / T_OGE at a rotor height (held at R/2 or more)."""
    h = max(rotor_height_m, 0.5 * radius_m)
    return 1.0 / (1.0 - (radius_m / (4.0 * h)) ** 2)


def _make_full(airframe: Airframe, params: RealisticParameters, spread: aero.MotorSpread, rotor_aero: bool,
              ground_effect: bool, drag_form: str, rigid):
    """The 17-state derivative full(x, wc, om_fixed, drag, wind, fext, lag) of dynamics._make_rhs with
    this module's effects; `rigid` is dynamics' rigid-body derivative."""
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
        fbx = fby = 0.0  # body force apart from the rotors' thrust along z
        thrust = tx = ty = tz = 0.0
        om = 0.0
        rotor_accel = []
        for (rx, ry, spin, kt, inv_tau), w, c in zip(rotors, x[13:17], wc):
            ux, uy, uz = bx - wbz * ry, by + wbz * rx, bz + wbx * ry - wby * rx
            t_static = kt * w * abs(w)
            t = t_static
            if ground_effect:
                t *= _ground_effect_gain(x[2] + hub + r20 * rx + r21 * ry, radius)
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


class FloatDynamics:
    """Dynamics as plain Python floats: the reference."""

    def __init__(self, airframe: Airframe, effects: Effects = Effects(), dt: float = 0.002,
                 params: RealisticParameters = REALISTIC, spread: aero.MotorSpread = aero.MotorSpread()):
        self.airframe, self.effects, self.dt = airframe, effects, float(dt)
        self._rigid, self._mix, self._full, self._lin_gain = _make_rhs(airframe)
        if effects.realistic or spread != aero.MotorSpread():
            self._full = _make_full(airframe, params, spread, effects.rotor_aero, effects.ground_effect,
                                    effects.drag_form, self._rigid)
        self._wmax = float(airframe.rotor_speed_max_rad_s)
        self._wmin = float(airframe.rotor_speed_min_rad_s)
        self.rotor_speed_cap = self._wmax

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

    def derivative(self, x17, motor_cmd_normalised, wind=(0.0, 0.0, 0.0), f_ext=(0.0, 0.0, 0.0)):
        wc = self.rotor_speed_command(motor_cmd_normalised)
        s = np.asarray(x17, dtype=float).tolist()
        if not self.effects.motor_lag:
            s[13:17] = wc
        return np.array(self._full(s, wc, self._omega_fixed(wc), self.effects.drag, _vec3(wind),
                                   _vec3(f_ext), self.effects.motor_lag))




SPREAD = aero.MotorSpread((1.02, 0.97, 1.01, 0.99), (1.05, 0.96, 1.0, 1.03))
WORLDS = {
    "ideal": (IDEAL_EFFECTS, aero.MotorSpread()),
    "realistic": (REALISTIC_EFFECTS, SPREAD),
    "no lag, no drag": (Effects(motor_lag=False, drag=False), aero.MotorSpread()),
    "linearised gyro": (Effects(gyro_rotor_speeds="linearised"), aero.MotorSpread()),
    "no limits": (Effects(rotor_limits=False), aero.MotorSpread()),
    "ideal with spread": (IDEAL_EFFECTS, SPREAD),
    "axis drag, rotor aero": (replace(REALISTIC_EFFECTS, drag_form="axis", ground_effect=False), aero.MotorSpread()),
    "realistic, no lag": (replace(REALISTIC_EFFECTS, motor_lag=False), SPREAD),
}
AF = QUADX_1KG.scaled(1.1)


def _random_state(rng, airborne=True):
    x = np.zeros(dynamics.STATE_SIZE)
    x[0:3] = rng.uniform(-3, 3, 3)
    x[2] = rng.uniform(0.05, 3.0) if airborne else 0.0
    x[VEL] = rng.normal(0, 3, 3)
    q = rng.normal(size=4)
    x[QUAT] = q / np.linalg.norm(q)
    x[10:13] = rng.normal(0, 2, 3)
    x[ROTOR_SPEED] = rng.uniform(100, 1000, 4)
    return x


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=ATOL * max(1.0, float(np.abs(b).max())))


@pytest.mark.parametrize("world", WORLDS)
def test_derivative_matches_the_floats(world):
    effects, spread = WORLDS[world]
    ours, ref = Dynamics(AF, effects, 0.0025, spread=spread), FloatDynamics(AF, effects, 0.0025, spread=spread)
    rng = np.random.default_rng(3)
    for _ in range(200):
        x, cmd = _random_state(rng), rng.uniform(-0.1, 1.1, 4)
        wind, f_ext = tuple(rng.normal(0, 3, 3)), tuple(rng.normal(0, 1, 3))
        _close(ours.derivative(x, cmd, wind, f_ext), ref.derivative(x, cmd, wind, f_ext))


@pytest.mark.parametrize("world", WORLDS)
def test_flight_with_touchdowns_matches_the_floats(world):
    """Closed-loop-like flight: 4000 steps of a wandering command (climbs, drops to the ground, rests,
    lifts off), a cap that moves like the battery's, wind and pushes; the compiled state and mean
    specific force against the floats' at every step (both started from the same state each step, so
    round-off does not compound)."""
    effects, spread = WORLDS[world]
    dt = 0.0025
    ours, ref = Dynamics(AF, effects, dt, spread=spread), FloatDynamics(AF, effects, dt, spread=spread)
    rng = np.random.default_rng(7)
    x = dynamics.initial_state(AF, yaw=0.4)
    rested = touched = flew = 0
    for k in range(4000):
        phase = (k // 400) % 3  # climb, fall, rest
        cmd = np.clip(rng.normal([0.95, 0.3, 0.0][phase], 0.03, 4), 0.0, 1.0)
        cap = AF.rotor_speed_max_rad_s * (1.0 - 0.1 * math.sin(k / 300))
        ours.rotor_speed_cap = ref.rotor_speed_cap = cap
        wind, f_ext = tuple(rng.normal(0, 2, 3)), ((1.0, -0.5, 0.2) if k % 500 < 50 else (0.0, 0.0, 0.0))
        expected = ref.step(x, cmd, wind, f_ext)
        got = ours.step(x, cmd, wind, f_ext)
        _close(got, expected)
        dv_dt = (expected[VEL] - x[VEL]) / dt + np.array([0.0, 0.0, GRAVITY])
        _close(ours.mean_specific_force, quat_to_rot(expected[QUAT]).T @ dv_dt)
        rested += bool(x[2] == 0.0 and expected[2] == 0.0)
        touched += bool(x[2] > 0.0 and expected[2] == 0.0)
        flew += bool(expected[2] > 0.5)
        x = expected
    assert rested > 100 and touched >= 1 and flew > 100  # every branch was taken


def test_rigid_body_derivative_matches_the_floats():
    rigid, _, _, lin_gain = _make_rhs(AF)
    rng = np.random.default_rng(5)
    for drag in (True, False):
        for omega_sum in (None, 37.0):
            x, U = _random_state(rng)[:13], rng.normal([10, 0, 0, 0], [3, 0.2, 0.2, 0.05])
            wind, f_ext = tuple(rng.normal(0, 3, 3)), tuple(rng.normal(0, 1, 3))
            om = U[3] * lin_gain if omega_sum is None else omega_sum
            _close(rigid_body_derivative(AF, x, U, drag, wind, f_ext, omega_sum),
                   np.array(rigid(x.tolist(), *U.tolist(), om, drag, wind, f_ext)))


def test_nan_command_and_state_propagate_as_in_the_floats():
    """A NaN in the state passes the limits and the ground as Python's comparisons pass it."""
    ours, ref = Dynamics(AF, REALISTIC_EFFECTS, 0.0025), FloatDynamics(AF, REALISTIC_EFFECTS, 0.0025)
    x = _random_state(np.random.default_rng(1))
    x[13] = math.nan
    got, expected = ours.step(x, [0.5] * 4), ref.step(x, [0.5] * 4)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
