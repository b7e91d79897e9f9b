"""Error-state extended Kalman filter: IMU-propagated, corrected by position, velocity, height and heading.

Plain math, no bus and no MAVLink (the node, `estimation/node.py`, feeds it). Frames as everywhere in
the autopilot: world ENU (z up, gravity [0, 0, -g]), body FLU, quaternion [w, x, y, z] body to world.

Nominal state (kept as plain arrays): position p, velocity v, attitude q, accelerometer bias b_a
(m/s^2, body), gyro bias b_g (rad/s, body), barometer offset b_b (m: baro height minus true height).

Error state, N_ERR = 16 (the usual 15 of an INS plus the baro offset, which PX4's ekf2 also estimates):

    dx = [dp(3), dv(3), dth(3), db_a(3), db_g(3), db_b(1)]

with the attitude error in the world frame, R_true = Exp(dth) R_est ("global" error), so that yaw is
dth[2] whatever the tilt. Continuous error dynamics, with f = f_meas - b_a and w = w_meas - b_g:

    dp'  = dv
    dv'  = -[R f]x dth - R db_a + n_a            n_a: accelerometer white noise (density, m/s^2/sqrt(Hz))
    dth' = -R db_g + n_g                         n_g: gyro white noise (rad/s/sqrt(Hz))
    db_a' = n_ba,  db_g' = n_bg,  db_b' = n_bb   bias random walks

discretised to first order per IMU interval (F = I + A dt, Q = diag(q) dt). A measurement is fused
by `update`: innovation y, its covariance S = H P H^T + R, a per-axis test ratio y_i^2 / (gate^2 S_ii)
as PX4 ekf2 defines it (above 1: the measurement is rejected and nothing changes), the Joseph-form
covariance update, and the error injected into the nominal state (the reset Jacobian of the
attitude error is taken as identity, as is usual for small corrections).

Delayed measurements (GNSS arrives ~0.1 s after its time of validity): the filter keeps a short ring
buffer of past positions and velocities; the innovation is formed against the state at the
measurement's time and the correction applied now, and to the buffer, so that the next delayed
measurement does not count the same correction twice. This is cheaper than PX4's delayed fusion
horizon with an output predictor and, for latencies of a few tenths of a second, close to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot import magnetic_field
from autopilot.geometry import DEFAULT_HOME, quat_to_rot

N_ERR = 16
P, V, TH, BA, BG, BB = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), 15
STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "thx", "thy", "thz",
               "bax", "bay", "baz", "bgx", "bgy", "bgz", "bb")
HISTORY = 256  # IMU intervals kept for delayed measurements: 0.64 s at 400 Hz


@dataclass(frozen=True)
class EkfConfig:
    """Noise model and gates. The IMU densities are those of the simulator's MEMS IMU (sitl/vehicle/sensors.py,
    ADIS16448 class) times 2 to 5, a margin for what the model leaves out (coning and sculling within
    an interval, vibration, a worse part)."""

    gravity: float = 9.81
    accel_noise: float = 0.012  # m/s^2/sqrt(Hz)   (sim 0.004)
    gyro_noise: float = 0.001  # rad/s/sqrt(Hz)    (sim 0.00034)
    accel_bias_rw: float = 0.002  # m/s^3/sqrt(Hz) (sim 0.0005)
    gyro_bias_rw: float = 5e-5  # rad/s^2/sqrt(Hz) (sim 1e-5)
    baro_bias_rw: float = 0.03  # m/sqrt(s)
    # initial standard deviations
    init_pos_h: float = 1.0  # m, replaced by the first fix's accuracy
    init_pos_v: float = 0.05  # m: the estimator starts on the ground at home (PX4 sets its origin there)
    init_vel: float = 0.3  # m/s
    init_tilt: float = math.radians(2.0)
    init_yaw: float = math.radians(10.0)
    init_accel_bias: float = 0.05  # m/s^2
    init_gyro_bias: float = math.radians(1.0)  # rad/s
    init_baro_bias: float = 0.1  # m, about the first reading
    # measurement noise floors (the sensor's own accuracy is used when it reports one)
    gnss_pos_min: float = 0.01  # m
    gnss_vel_noise: float = 0.1  # m/s (HIL_GPS carries no speed accuracy)
    baro_noise: float = 0.15  # m
    mag_heading_noise: float = math.radians(2.5)  # rad, heading fusion
    mag_direction_noise: float = 0.012  # of the unit field vector, per axis, 3D fusion (sim 0.0084)
    mag_fusion: str = "3d"  # "3d": the field's direction (also levels, through the dip); "heading": yaw only
    vision_pos_min: float = 0.005  # m
    touchdown_velocity_noise: float = 1.0  # m/s/sqrt(s), vertical, landing near the ground
    rest_velocity_noise: float = 0.05  # m/s, the zero vertical velocity fused while the ground holds the vehicle
    # innovation gates in standard deviations (PX4 EKF2_*_GATE)
    gnss_pos_gate: float = 5.0
    gnss_vel_gate: float = 5.0
    baro_gate: float = 5.0
    mag_gate: float = 5.0
    vision_gate: float = 5.0
    rest_gate: float = 5.0


@dataclass
class Fusion:
    """The outcome of one measurement update (what the node logs)."""

    innovation: np.ndarray
    variance: np.ndarray  # diag of S
    test_ratio: float  # max over axes of y^2 / (gate^2 S_ii)
    accepted: bool


def _skew(a) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _quat_mul(a, b) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _quat_exp(rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    """Quaternion of the rotation vector r (rad)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-9:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def _normalised(q) -> tuple[float, float, float, float]:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = (c / n for c in q)
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class ErrorStateEkf:
    def __init__(self, config: EkfConfig = EkfConfig()):
        self.config = config
        c = config
        self.gravity = np.array([0.0, 0.0, -c.gravity])
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.R = np.eye(3)
        self.ba = np.zeros(3)
        self.bg = np.zeros(3)
        self.bb = 0.0
        self.P = np.zeros((N_ERR, N_ERR))
        self.t = 0.0
        self._F = np.eye(N_ERR)
        self._q_density = np.array([0.0] * 3 + [c.accel_noise ** 2] * 3 + [c.gyro_noise ** 2] * 3
                                   + [c.accel_bias_rw ** 2] * 3 + [c.gyro_bias_rw ** 2] * 3 + [c.baro_bias_rw ** 2])
        self._q_dt = -1.0
        self._Qd = np.zeros(N_ERR)
        self._diag = np.arange(N_ERR)
        self._hist_t = np.full(HISTORY, -np.inf)
        self._hist_p = np.zeros((HISTORY, 3))
        self._hist_v = np.zeros((HISTORY, 3))
        self._hist_i = 0
        self.set_magnetic_field(*magnetic_field.declination_inclination_deg(*DEFAULT_HOME))
        self._eye = np.eye(N_ERR)

    def set_magnetic_field(self, declination_deg: float, inclination_deg: float) -> None:
        """The Earth field's direction at home (the node looks it up by position before initialising)."""
        dec, inc = math.radians(declination_deg), math.radians(inclination_deg)
        # Earth field direction, ENU: north component along +y, down along -z.
        self.mag_ref = np.array([math.cos(inc) * math.sin(dec), math.cos(inc) * math.cos(dec), -math.sin(inc)])
        self.mag_ref_heading = math.atan2(self.mag_ref[1], self.mag_ref[0])

    # -- start ----------------------------------------------------------------------------------
    def initialise(self, t: float, accel_mean, mag_mean, position, pos_std, baro_height: float | None) -> None:
        """Level from the mean specific force, heading from the mean field, at rest at `position`."""
        c = self.config
        f = np.asarray(accel_mean, dtype=float)
        roll = math.atan2(f[1], f[2])
        pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
        q_tilt = _quat_mul((math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0),
                           (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0))
        m_w = quat_to_rot(q_tilt) @ np.asarray(mag_mean, dtype=float)  # field levelled, heading still unknown
        yaw = wrap_pi(self.mag_ref_heading - math.atan2(m_w[1], m_w[0]))
        self.q = _normalised(_quat_mul((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)), q_tilt))
        self.R = quat_to_rot(self.q)
        self.p = np.array(position, dtype=float)
        self.v = np.zeros(3)
        self.ba = np.zeros(3)
        self.bg = np.zeros(3)
        self.bb = 0.0 if baro_height is None else float(baro_height - self.p[2])
        h, vstd = pos_std
        sig = np.array([h, h, vstd] + [c.init_vel] * 3 + [c.init_tilt] * 2 + [c.init_yaw]
                       + [c.init_accel_bias] * 3 + [c.init_gyro_bias] * 3 + [c.init_baro_bias])
        self.P = np.diag(sig ** 2)
        self.t = t
        self._hist_t[:] = -np.inf
        self._record()

    # -- propagation ----------------------------------------------------------------------------
    def predict(self, accel, gyro, dt: float) -> None:
        """Propagate over dt with the specific force (m/s^2) and rate (rad/s) measured in body FLU."""
        f = accel - self.ba
        bg = self.bg
        R = self.R
        f_w = R @ f
        a = f_w + self.gravity
        self.p += self.v * dt + (0.5 * dt * dt) * a
        self.v += a * dt
        self.q = _normalised(_quat_mul(self.q, _quat_exp((gyro[0] - bg[0]) * dt, (gyro[1] - bg[1]) * dt,
                                                         (gyro[2] - bg[2]) * dt)))
        self.R = quat_to_rot(self.q)
        F = self._F
        if dt != self._q_dt:
            self._q_dt, self._Qd = dt, self._q_density * dt
            F[0, 3] = F[1, 4] = F[2, 5] = dt
        fx, fy, fz = (dt * f_w).tolist()
        F[3:6, 6:9] = ((0.0, fz, -fy), (-fz, 0.0, fx), (fy, -fx, 0.0))  # -[dt f_w]x
        F[3:6, 9:12] = F[6:9, 12:15] = -dt * R
        P = F @ self.P @ F.T
        P.flat[::N_ERR + 1] += self._Qd
        self.P = P
        self.t += dt
        self._record()

    def _record(self) -> None:
        i = self._hist_i = (self._hist_i + 1) % HISTORY
        self._hist_t[i] = self.t
        self._hist_p[i] = self.p
        self._hist_v[i] = self.v

    def past(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time t (the nearest recorded instant; now if t is in the future)."""
        if t >= self.t - 1e-9:
            return self.p, self.v
        i = int(np.argmin(np.abs(self._hist_t - t)))
        return self._hist_p[i], self._hist_v[i]

    # -- measurements ---------------------------------------------------------------------------
    def update(self, y, H: np.ndarray, r_var, gate: float) -> Fusion:
        """Fuse innovation y (m,) with Jacobian H (m, N_ERR) and measurement variances r_var (m,)."""
        y = np.atleast_1d(np.asarray(y, dtype=float))
        r_var = np.atleast_1d(np.asarray(r_var, dtype=float))
        PHt = self.P @ H.T
        S = H @ PHt + np.diag(r_var)
        s_diag = np.diag(S).copy()
        ratio = float(np.max(y * y / (gate * gate * s_diag)))
        if not (ratio <= 1.0):
            return Fusion(y, s_diag, ratio, False)
        K = PHt @ np.linalg.inv(S)
        dx = K @ y
        P = self.P - K @ PHt.T  # P - K S K^T
        self.P = 0.5 * (P + P.T)
        self._inject(dx)
        return Fusion(y, s_diag, ratio, True)

    def _inject(self, dx: np.ndarray) -> None:
        self.p += dx[P]
        self.v += dx[V]
        self._hist_p += dx[P]
        self._hist_v += dx[V]
        self.q = _normalised(_quat_mul(_quat_exp(*dx[TH]), self.q))
        self.R = quat_to_rot(self.q)
        self.ba += dx[BA]
        self.bg += dx[BG]
        self.bb += dx[BB]

    def fuse_position(self, t_meas: float, pos, std, gate: float, axes=(0, 1, 2)) -> Fusion:
        """A position fix (m, ENU) valid at t_meas, per-axis standard deviations std (3,); only `axes`."""
        p_then, _ = self.past(t_meas)
        axes = list(axes)
        return self.update((np.asarray(pos) - p_then)[axes], _H_POS[axes], np.square(std)[axes], gate)

    def fuse_velocity(self, t_meas: float, vel, std, gate: float) -> Fusion:
        _, v_then = self.past(t_meas)
        return self.update(np.asarray(vel) - v_then, _H_VEL, np.square(std), gate)

    def fuse_vertical_velocity(self, vz: float, std: float, gate: float) -> Fusion:
        """The vertical velocity alone (the ground holds the vehicle: zero)."""
        return self.update([vz - self.v[2]], _H_VEL[2:3], [std * std], gate)

    def fuse_baro(self, height: float, std: float, gate: float) -> Fusion:
        """Barometric height (m above home, as the baro sees it: truth + offset b_b)."""
        return self.update([height - (self.p[2] + self.bb)], _H_BARO, [std * std], gate)

    def fuse_mag_heading(self, field_body, std: float, gate: float) -> Fusion:
        """Heading of the measured field (body FLU, any unit) against the Earth field's declination.

        The measured field is levelled with the estimated attitude; with R_true = Exp(dth) R_est it reads
        Exp(-dth) m_ref, whose heading changes by -dth_z and, through the field's dip, by the tilt error
        (H row below): so the heading fusion also sees tilt, as it should."""
        m_w = self.R @ np.asarray(field_body, dtype=float)
        if math.hypot(m_w[0], m_w[1]) < 1e-6:
            return Fusion(np.array([0.0]), np.array([math.inf]), math.inf, False)
        y = wrap_pi(math.atan2(m_w[1], m_w[0]) - self.mag_ref_heading)
        mx, my, mz = self.mag_ref
        mh2 = mx * mx + my * my
        H = np.zeros((1, N_ERR))
        H[0, 6:9] = (mx * mz / mh2, my * mz / mh2, -1.0)
        return self.update([y], H, [std * std], gate)

    def fuse_mag_direction(self, field_body, std: float, gate: float) -> Fusion:
        """The measured field's direction (body FLU, any unit) against the Earth field's.

        With R_true = Exp(dth) R_est the field reads R_est^T Exp(-dth) u_ref ~ R_est^T (u_ref + [u_ref]x dth):
        its horizontal part gives heading, its dip gives tilt, which tells tilt from accelerometer bias
        even when the vehicle never turns (the heading-only fusion cannot)."""
        m = np.asarray(field_body, dtype=float)
        norm = math.sqrt(float(m @ m))
        if norm < 1e-6:
            return Fusion(np.zeros(3), np.full(3, math.inf), math.inf, False)
        Rt = self.R.T
        y = m / norm - Rt @ self.mag_ref
        H = np.zeros((3, N_ERR))
        H[:, 6:9] = Rt @ _skew(self.mag_ref)
        return self.update(y, H, np.full(3, std * std), gate)

    def reset_position(self, pos, std) -> None:
        """Jump to a position fix (after a long run of rejections): the position's covariance restarts."""
        dp = np.asarray(pos, dtype=float) - self.p
        self.p = np.asarray(pos, dtype=float).copy()
        self._hist_p += dp
        self._reset_block(P, np.square(std))

    def reset_velocity(self, vel, std) -> None:
        dv = np.asarray(vel, dtype=float) - self.v
        self.v = np.asarray(vel, dtype=float).copy()
        self._hist_v += dv
        self._reset_block(V, np.square(std))

    def reset_vertical_velocity(self, vz: float, std: float) -> None:
        self._hist_v[:, 2] += vz - self.v[2]
        self.v[2] = vz
        self._reset_block(slice(5, 6), [std * std])

    def _reset_block(self, block: slice, var) -> None:
        self.P[block, :] = 0.0
        self.P[:, block] = 0.0
        self.P[block, block] = np.diag(var)

    # -- queries --------------------------------------------------------------------------------
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))


def _selector(n_rows: int, entries) -> np.ndarray:
    H = np.zeros((n_rows, N_ERR))
    for r, c in entries:
        H[r, c] = 1.0
    return H


_H_POS = _selector(3, [(0, 0), (1, 1), (2, 2)])
_H_VEL = _selector(3, [(0, 3), (1, 4), (2, 5)])
_H_BARO = _selector(1, [(0, 2), (0, BB)])
