"""PX4's multicopter cascade (v1.14-v1.15), as a baseline users of PX4 would fly instead of the NMPC.

The stages and their laws follow PX4's modules, each stage's parameters under PX4's names and with
PX4's defaults (PARAMS below, in the parameter table):

- mc_pos_control, PositionControl: position P (MPC_XY_P, MPC_Z_P) plus the trajectory's velocity,
  limited to MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP|DN; velocity PID (MPC_*_VEL_P|I|D_ACC, D on the
  measured velocity's derivative) plus the trajectory's acceleration; thrust vector from the
  acceleration with the hover thrust (MPC_THR_HOVER), tilt limited to MPC_TILTMAX_AIR, collective
  within MPC_THR_MIN..MAX with the vertical priority and MPC_THR_XY_MARG margin, PX4's vertical and
  horizontal (tracking) anti-windup; attitude from thrust direction and the trajectory's yaw.
- mc_att_control, AttitudeControl: quaternion P (MC_ROLL_P, MC_PITCH_P, MC_YAW_P) with roll/pitch
  prioritised over yaw (MC_YAW_WEIGHT), yaw-rate feedforward, rates limited to MC_*RATE_MAX.
- mc_rate_control, RateControl: body-rate PID in PX4's "K" form (MC_*RATE_K x (P, I, D)), D on the
  measured rate, the integral limited (MC_*R_INT_LIM), shrunk for large errors and frozen in the
  direction the allocator saturates.
- control_allocator: PX4's normalised pseudo-inverse of the rotor effectiveness with the sequential
  desaturation of airmode off (thrust only reduced; roll/pitch, then yaw, scaled back); the output is
  a normalised command per motor, times the rotor's maximum thrust as in PX4's SIH (thrust linear in
  the command), which our mixer then flies.

Differences from PX4, on purpose: every stage runs in our 100 Hz control tick (PX4 runs the rate loop
at the gyro rate, 400 Hz-1 kHz, and attitude at 250 Hz), in ENU/FLU (PX4 works in NED/FRD; the laws
and gains are symmetric, so the results are the same); MPC_THR_HOVER defaults to this vehicle's true
hover thrust, where PX4's hover-thrust estimator (MPC_USE_HTE) converges to; the setpoints are the
navigator's reference (position, velocity, acceleration, yaw), where PX4's mission flight task makes
its own jerk-limited ones; velocity derivative low-passed at 5 Hz and rate derivative at 30 Hz
(PX4's IMU_DGYRO_CUTOFF), finite differences of the state we are given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.airframe import GRAVITY, Airframe
from autopilot.control import ocp
from autopilot.control.contract import Decision
from autopilot.geometry import quat_from_rot, quat_mul, quat_to_rot
from autopilot.msgs import ReferenceHorizon
from autopilot.param_store import FLOAT, ParamSpec


def _p(name, default, lo, hi, unit, what):
    return ParamSpec(name, default, lo, hi, FLOAT, unit, "px4", f"PX4 cascade: {what}")


_HOVER = Airframe().hover_thrust_n / (4 * Airframe().rotor_thrust_max_n)
PARAMS = (
    _p("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "horizontal position P"),
    _p("MPC_Z_P", 1.0, 0.1, 1.5, "1/s", "vertical position P"),
    _p("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, "1/s", "horizontal velocity P (acceleration per m/s)"),
    _p("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s^2", "horizontal velocity I"),
    _p("MPC_XY_VEL_D_ACC", 0.2, 0.1, 2.0, "", "horizontal velocity D"),
    _p("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "1/s", "vertical velocity P"),
    _p("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0, "1/s^2", "vertical velocity I"),
    _p("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "", "vertical velocity D"),
    _p("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "tilt limit"),
    _p("MPC_THR_HOVER", round(_HOVER, 4), 0.1, 0.8, "", "hover thrust (normalised)"),
    _p("MPC_THR_MIN", 0.12, 0.05, 1.0, "", "minimum collective thrust (normalised)"),
    _p("MPC_THR_MAX", 1.0, 0.0, 1.0, "", "maximum collective thrust (normalised)"),
    _p("MPC_THR_XY_MARG", 0.3, 0.0, 0.5, "", "horizontal thrust margin kept at full thrust"),
    _p("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "roll attitude P"),
    _p("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "pitch attitude P"),
    _p("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "yaw attitude P"),
    _p("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "yaw weight against roll/pitch"),
    _p("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "roll rate limit"),
    _p("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "pitch rate limit"),
    _p("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "yaw rate limit"),
    _p("MC_ROLLRATE_P", 0.15, 0.01, 0.5, "", "roll rate P"),
    _p("MC_ROLLRATE_I", 0.2, 0.0, 10.0, "", "roll rate I"),
    _p("MC_ROLLRATE_D", 0.003, 0.0, 0.01, "", "roll rate D"),
    _p("MC_ROLLRATE_K", 1.0, 0.01, 5.0, "", "roll rate controller gain"),
    _p("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "", "roll rate integral limit"),
    _p("MC_PITCHRATE_P", 0.15, 0.01, 0.6, "", "pitch rate P"),
    _p("MC_PITCHRATE_I", 0.2, 0.0, 10.0, "", "pitch rate I"),
    _p("MC_PITCHRATE_D", 0.003, 0.0, 0.01, "", "pitch rate D"),
    _p("MC_PITCHRATE_K", 1.0, 0.01, 5.0, "", "pitch rate controller gain"),
    _p("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "", "pitch rate integral limit"),
    _p("MC_YAWRATE_P", 0.2, 0.0, 0.6, "", "yaw rate P"),
    _p("MC_YAWRATE_I", 0.1, 0.0, 10.0, "", "yaw rate I"),
    _p("MC_YAWRATE_D", 0.0, 0.0, 0.01, "", "yaw rate D"),
    _p("MC_YAWRATE_K", 1.0, 0.01, 5.0, "", "yaw rate controller gain"),
    _p("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "", "yaw rate integral limit"),
)
PARAM_NAMES = tuple(p.name for p in PARAMS)
# The velocity limits are the navigator's parameters (they cap every mode); PX4's defaults stand in
# when the cascade is built without a parameter table.
VELOCITY_LIMITS = {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5}
DEFAULTS = {p.name: p.default for p in PARAMS} | VELOCITY_LIMITS
VEL_DERIVATIVE_HZ, RATE_DERIVATIVE_HZ = 5.0, 30.0


def _lowpass_alpha(cutoff_hz: float, dt: float) -> float:
    rc = 1.0 / (2 * math.pi * cutoff_hz)
    return dt / (dt + rc)


def normalised_allocation(airframe: Airframe) -> np.ndarray:
    """(4 motors, 4 axes [roll, pitch, yaw, thrust]) PX4's normalised allocation matrix.

    ControlAllocationPseudoInverse: the pseudo-inverse of the effectiveness of normalised motor
    commands, its roll and pitch columns scaled alike by sqrt(|col|^2 / (n_nonzero / 2)), yaw by its
    largest entry and thrust by its mean magnitude, so a thrust command c sets every motor to c."""
    effectiveness = airframe.mixer[[1, 2, 3, 0], :] * airframe.rotor_thrust_max_n
    mix = np.linalg.pinv(effectiveness)
    scale = np.ones(4)
    rp = [math.sqrt(np.sum(mix[:, i] ** 2) / (np.count_nonzero(np.abs(mix[:, i]) > 1e-3) / 2)) for i in (0, 1)]
    scale[0] = scale[1] = max(rp)
    scale[2] = mix[:, 2].max()
    scale[3] = np.abs(mix[:, 3]).mean()
    return mix / scale


@dataclass
class _Allocation:
    motors: np.ndarray  # (4,) normalised commands in [0, 1]
    saturated_positive: np.ndarray  # (3,) bool per torque axis: more of it could not be allocated
    saturated_negative: np.ndarray


def _desaturation_gain(u: np.ndarray, d: np.ndarray, u_max: float = 1.0) -> float:
    """PX4's computeDesaturationGain: the k that brings u + k d the nearest to within [0, u_max]."""
    k_min = k_max = 0.0
    for ui, di in zip(u, d):
        if abs(di) < 1e-7:
            continue
        for bound in ((0.0,) if ui < 0.0 else (u_max,) if ui > u_max else ()):
            k = (bound - ui) / di
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(u: np.ndarray, d: np.ndarray, reduce_only: bool = False, u_max: float = 1.0) -> np.ndarray:
    gain = _desaturation_gain(u, d, u_max)
    if reduce_only and gain > 0.0:
        return u
    u = u + gain * d
    return u + 0.5 * _desaturation_gain(u, d, u_max) * d


def allocate(mix: np.ndarray, torque: np.ndarray, thrust: float) -> _Allocation:
    """ControlAllocationSequentialDesaturation, airmode off: roll, pitch and thrust; thrust only
    reduced to unsaturate, then roll and pitch scaled back; yaw added last, scaled back with 15%
    headroom above full, then thrust reduced again."""
    u = mix[:, 0] * torque[0] + mix[:, 1] * torque[1] + mix[:, 3] * thrust
    u = _desaturate(u, mix[:, 3], reduce_only=True)
    u = _desaturate(u, mix[:, 0])
    u = _desaturate(u, mix[:, 1])
    u = u + mix[:, 2] * torque[2]
    u = _desaturate(u, mix[:, 2], u_max=1.15)
    u = _desaturate(u, mix[:, 3], reduce_only=True)
    motors = np.clip(u, 0.0, 1.0)
    achieved = np.linalg.pinv(mix)[0:3] @ motors
    unallocated = torque - achieved
    return _Allocation(motors, unallocated > 1e-3, unallocated < -1e-3)


def _limit_tilt(body_z: np.ndarray, max_tilt: float) -> np.ndarray:
    """ControlMath::limitTilt: rotate body_z towards world z until its tilt is at most max_tilt."""
    dot = float(np.clip(body_z[2], -1.0, 1.0))
    angle = math.acos(dot)
    if angle <= max_tilt:
        return body_z
    rejection = body_z - dot * np.array([0.0, 0.0, 1.0])
    norm = np.linalg.norm(rejection)
    if norm < 1e-9:
        return np.array([0.0, 0.0, 1.0])
    return math.cos(max_tilt) * np.array([0.0, 0.0, 1.0]) + math.sin(max_tilt) * rejection / norm


def attitude_from_thrust(body_z: np.ndarray, yaw: float) -> np.ndarray:
    """ControlMath::bodyzToAttitude (in ENU/FLU): body z along the thrust, body x in the plane of the
    desired heading. Returns the rotation matrix body to world."""
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    body_x = np.cross(y_c, body_z)
    norm = np.linalg.norm(body_x)
    body_x = body_x / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
    return np.column_stack([body_x, np.cross(body_z, body_x), body_z])


def _quat_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """matrix::Quatf(src, dst): the shortest rotation taking unit vector a to b."""
    cross, dot = np.cross(a, b), float(np.dot(a, b))
    if dot < -1.0 + 1e-9:  # opposite: half a turn about any perpendicular axis
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return np.concatenate([[0.0], axis / np.linalg.norm(axis)])
    q = np.concatenate([[1.0 + dot], cross])
    return q / np.linalg.norm(q)


def _conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


class Px4Cascade:
    """PX4's position, attitude and rate controllers and its allocator (controller contract, contract.py)."""

    preview_steps = 1  # the next sample of the reference gives the yaw rate to feed forward

    def __init__(self, config: ocp.OcpConfig, name: str, period_s: float, params: dict | None = None):
        self.name = name
        self.airframe = config.airframe
        self.dt = self.preview_dt = period_s
        g = {**DEFAULTS, **{k: v for k, v in (params or {}).items() if k in DEFAULTS}}
        self.gains = g
        self.pos_p = np.array([g["MPC_XY_P"], g["MPC_XY_P"], g["MPC_Z_P"]])
        self.vel_p = np.array([g["MPC_XY_VEL_P_ACC"], g["MPC_XY_VEL_P_ACC"], g["MPC_Z_VEL_P_ACC"]])
        self.vel_i = np.array([g["MPC_XY_VEL_I_ACC"], g["MPC_XY_VEL_I_ACC"], g["MPC_Z_VEL_I_ACC"]])
        self.vel_d = np.array([g["MPC_XY_VEL_D_ACC"], g["MPC_XY_VEL_D_ACC"], g["MPC_Z_VEL_D_ACC"]])
        self.vel_up_max = g["MPC_Z_VEL_MAX_UP"]
        yaw_w = min(max(g["MC_YAW_WEIGHT"], 0.0), 1.0)
        self.yaw_w = yaw_w
        # AttitudeControl::setProportionalGain: the yaw gain is divided by the weight that scales it back.
        self.att_p = np.array([g["MC_ROLL_P"], g["MC_PITCH_P"], g["MC_YAW_P"] / yaw_w if yaw_w > 1e-4 else 0.0])
        self.rate_max = np.radians([g["MC_ROLLRATE_MAX"], g["MC_PITCHRATE_MAX"], g["MC_YAWRATE_MAX"]])
        k = np.array([g["MC_ROLLRATE_K"], g["MC_PITCHRATE_K"], g["MC_YAWRATE_K"]])
        self.rate_p = k * [g["MC_ROLLRATE_P"], g["MC_PITCHRATE_P"], g["MC_YAWRATE_P"]]
        self.rate_i = k * [g["MC_ROLLRATE_I"], g["MC_PITCHRATE_I"], g["MC_YAWRATE_I"]]
        self.rate_d = k * [g["MC_ROLLRATE_D"], g["MC_PITCHRATE_D"], g["MC_YAWRATE_D"]]
        self.rate_int_lim = np.array([g["MC_RR_INT_LIM"], g["MC_PR_INT_LIM"], g["MC_YR_INT_LIM"]])
        self.mix = normalised_allocation(self.airframe)
        self.reset()

    def reset(self) -> None:
        self.vel_int = np.zeros(3)
        self.rate_int = np.zeros(3)
        self.vel_dot = np.zeros(3)
        self.rate_dot = np.zeros(3)
        self.prev_v: np.ndarray | None = None
        self.prev_w: np.ndarray | None = None
        self.saturation = (np.zeros(3, dtype=bool), np.zeros(3, dtype=bool))

    # -- mc_pos_control ---------------------------------------------------------------------------

    def _thrust_setpoint(self, x: np.ndarray, reference: ReferenceHorizon) -> np.ndarray:
        """PositionControl::update: the thrust vector (normalised, ENU) for the reference's first sample."""
        g, dt = self.gains, self.dt
        p, v = x[0:3], x[3:6]
        vel_sp = self.pos_p * (reference.position[0] - p) + reference.velocity[0]
        xy = np.linalg.norm(vel_sp[:2])
        if xy > g["MPC_XY_VEL_MAX"]:
            vel_sp[:2] *= g["MPC_XY_VEL_MAX"] / xy
        vel_sp[2] = np.clip(vel_sp[2], -g["MPC_Z_VEL_MAX_DN"], self.vel_up_max)

        if self.prev_v is not None:
            a = _lowpass_alpha(VEL_DERIVATIVE_HZ, dt)
            self.vel_dot += a * ((v - self.prev_v) / dt - self.vel_dot)
        self.prev_v = v.copy()
        vel_err = vel_sp - v
        acc_sp = self.vel_p * vel_err + self.vel_int - self.vel_d * self.vel_dot + reference.acceleration[0]

        # _accelerationControl: gravity assumed for the attitude, thrust scaled by the hover thrust.
        hover, thr_min, thr_max = g["MPC_THR_HOVER"], g["MPC_THR_MIN"], g["MPC_THR_MAX"]
        body_z = np.array([acc_sp[0], acc_sp[1], GRAVITY])
        body_z = _limit_tilt(body_z / np.linalg.norm(body_z), math.radians(g["MPC_TILTMAX_AIR"]))
        collective = (acc_sp[2] * hover / GRAVITY + hover) / body_z[2]
        thr_sp = body_z * max(collective, thr_min)

        # Vertical anti-windup: no integration further into a saturated collective.
        if (thr_sp[2] <= thr_min and vel_err[2] <= 0.0) or (thr_sp[2] >= thr_max and vel_err[2] >= 0.0):
            vel_err[2] = 0.0
        # Vertical priority with a horizontal margin.
        xy_norm = float(np.linalg.norm(thr_sp[:2]))
        allocated_xy = min(xy_norm, g["MPC_THR_XY_MARG"])
        thr_sp[2] = min(thr_sp[2], math.sqrt(thr_max ** 2 - allocated_xy ** 2))
        xy_max = math.sqrt(max(thr_max ** 2 - thr_sp[2] ** 2, 0.0))
        if xy_norm > xy_max:
            thr_sp[:2] *= xy_max / xy_norm
        # Horizontal tracking anti-windup.
        acc_produced = thr_sp[:2] * (GRAVITY / hover)
        limited = acc_produced if acc_sp[:2] @ acc_sp[:2] > acc_produced @ acc_produced else acc_sp[:2]
        vel_err[:2] -= (2.0 / self.vel_p[0]) * (acc_sp[:2] - limited)
        self.vel_int += vel_err * self.vel_i * dt
        self.vel_int[2] = math.copysign(min(abs(self.vel_int[2]), GRAVITY), self.vel_int[2])
        return thr_sp

    # -- mc_att_control ---------------------------------------------------------------------------

    def _rate_setpoint(self, q: np.ndarray, q_sp: np.ndarray, yawspeed: float) -> np.ndarray:
        """AttitudeControl::update: body rates towards q_sp, roll/pitch first."""
        e_z, e_z_d = quat_to_rot(q)[:, 2], quat_to_rot(q_sp)[:, 2]
        qd_red = _quat_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
            qd_red = q_sp  # the reduced attitude is ill-defined at 180 degrees of tilt error
        else:
            qd_red = quat_mul(qd_red, q)
        q_mix = quat_mul(_conj(qd_red), q_sp)
        q_mix = q_mix if q_mix[0] >= 0 else -q_mix
        w, z = float(np.clip(q_mix[0], -1, 1)), float(np.clip(q_mix[3], -1, 1))
        qd = quat_mul(qd_red, np.array([math.cos(self.yaw_w * math.acos(w)), 0.0, 0.0,
                                        math.sin(self.yaw_w * math.asin(z))]))
        qe = quat_mul(_conj(q), qd)
        qe = qe if qe[0] >= 0 else -qe
        rate_sp = 2.0 * qe[1:4] * self.att_p
        rate_sp += quat_to_rot(q).T[:, 2] * yawspeed  # the world-z yaw rate in body axes
        return np.clip(rate_sp, -self.rate_max, self.rate_max)

    # -- mc_rate_control --------------------------------------------------------------------------

    def _torque(self, w: np.ndarray, rate_sp: np.ndarray) -> np.ndarray:
        """RateControl::update: normalised torques."""
        dt = self.dt
        if self.prev_w is not None:
            a = _lowpass_alpha(RATE_DERIVATIVE_HZ, dt)
            self.rate_dot += a * ((w - self.prev_w) / dt - self.rate_dot)
        self.prev_w = w.copy()
        err = rate_sp - w
        torque = self.rate_p * err + self.rate_int - self.rate_d * self.rate_dot
        # updateIntegral: not further into a saturated axis; less for large errors (flip bounce-back).
        positive, negative = self.saturation
        e = np.where(positive, np.minimum(err, 0.0), np.where(negative, np.maximum(err, 0.0), err))
        i_factor = np.maximum(0.0, 1.0 - (e / math.radians(400.0)) ** 2)
        self.rate_int = np.clip(self.rate_int + i_factor * self.rate_i * e * dt, -self.rate_int_lim, self.rate_int_lim)
        return torque

    def update(self, t: float, x: np.ndarray, reference: ReferenceHorizon) -> Decision:
        thr_sp = self._thrust_setpoint(x, reference)
        collective = float(np.linalg.norm(thr_sp))
        q_sp = quat_from_rot(attitude_from_thrust(thr_sp / collective, float(reference.yaw[0])))
        yawspeed = math.remainder(float(reference.yaw[1] - reference.yaw[0]), 2 * math.pi) / reference.dt
        rate_sp = self._rate_setpoint(x[6:10], q_sp, yawspeed)
        # Torques are in FLU; PX4's FRD flips pitch and yaw, which its symmetric gains do not see.
        allocation = allocate(self.mix, self._torque(x[10:13], rate_sp), collective)
        self.saturation = (allocation.saturated_positive, allocation.saturated_negative)
        return Decision(allocation.motors * self.airframe.rotor_thrust_max_n, None, self.name, np.zeros(3), None)

    def applied(self, x, rotor_thrusts_n) -> None:
        pass
