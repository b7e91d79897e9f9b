"""Error-state extended Kalman filter: IMU-propagated, corrected by position, velocity, height and heading.

Math, no bus and no MAVLink (the node, `estimation/node.py`, feeds it). Frames as everywhere in
the autopilot: world ENU (z up, gravity [0, 0, -g]), body FLU, quaternion [w, x, y, z] body to world.

Nominal state (one vector x, N_NOMINAL = 17): position p, velocity v, attitude q, accelerometer bias b_a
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
as PX4 ekf2 defines it (above 1, or NaN: the measurement is rejected and nothing changes), the
covariance update P - K S K^T (symmetrised), and the error injected into the nominal state (the reset
Jacobian of the attitude error is taken as identity, as is usual for small corrections).

These formulas are written once, below, as CasADi expressions, generated to C and compiled into the
solver cache (codegen.build_cached), and called through ctypes on arrays bound once: the filter's
state and covariance live in those arrays. tests/test_ekf_compiled.py checks them against the same
formulas in numpy.

Delayed measurements (GNSS arrives ~0.1 s after its time of validity): the filter keeps a short ring
buffer of past positions and velocities; the innovation is formed against the state at the
measurement's time and the correction applied now, and to the buffer, so that the next delayed
measurement does not count the same correction twice. This is cheaper than PX4's delayed fusion
horizon with an output predictor and, for latencies of a few tenths of a second, close to it.
"""

from __future__ import annotations

import ctypes
import functools
import math
import sys
from dataclasses import dataclass

import casadi as ca
import numpy as np

from autopilot import compiled, magnetic_field
from autopilot.control import codegen, model
from autopilot.geometry import DEFAULT_HOME, quat_mul_floats, quat_to_rot

N_ERR = 16
P, V, TH, BA, BG, BB = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), 15
STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "thx", "thy", "thz",
               "bax", "bay", "baz", "bgx", "bgy", "bgz", "bb")
HISTORY = 256  # IMU intervals kept for delayed measurements: 0.64 s at 400 Hz
# The nominal state as one vector x (what the generated functions take): p, v, q, b_a, b_g, b_b.
N_NOMINAL = 17
XP, XV, XQ, XBA, XBG, XBB = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16), 16
MAX_ROWS = 3  # measurement sizes with a generated update: 1 to 3 rows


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


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# -- the filter's formulas ------------------------------------------------------------------------
# Written once, in CasADi symbols, and generated to C (compiled into the solver cache by
# codegen.build_cached): a predict costs ~2.5 us of CPU from Python, against ~20 us as numpy on 16x16 arrays.

def _skew(a):
    return ca.vertcat(ca.horzcat(0, -a[2], a[1]), ca.horzcat(a[2], 0, -a[0]), ca.horzcat(-a[1], a[0], 0))


def _quat_mul(a, b):
    return ca.vertcat(*quat_mul_floats(ca.vertsplit(a), ca.vertsplit(b)))


def _quat_exp(r):
    """Quaternion of the rotation vector r (rad)."""
    angle = ca.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    small = angle < 1e-9
    return ca.vertcat(ca.if_else(small, 1.0, ca.cos(0.5 * angle)),
                      r * ca.if_else(small, 0.5, ca.sin(0.5 * angle) / angle))


def _normalised(q):
    """Unit norm, w >= 0."""
    n = ca.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q * ca.if_else(q[0] / n >= 0, 1.0 / n, -1.0 / n)


def _symmetric(M):
    """The symmetric matrix of M's upper triangle (only that half is computed, the rest mirrors it)."""
    return ca.densify(ca.triu(M) + ca.triu(M, False).T)


def _max_nan(values):
    """The largest value, NaN if any is NaN (as numpy's max; C's fmax would drop the NaN and accept)."""
    m = values[0]
    for k in range(1, values.numel()):
        v = values[k]
        m = ca.if_else(m >= v, m, ca.if_else(v > m, v, m + v))
    return m


def predict_function() -> ca.Function:
    """ekf_predict(x, P, imu, params) -> (x, P): the nominal state and the error covariance over one
    IMU interval. imu = [specific force (3, m/s^2), rate (3, rad/s), dt (s)], body FLU;
    params = [noise densities squared (N_ERR), gravity (m/s^2)]. F = I + A dt with A of the error
    dynamics above, taken at the interval's start; P' = F P F^T + diag(q) dt."""
    x, Pin = ca.SX.sym("x", N_NOMINAL), ca.SX.sym("P", N_ERR, N_ERR)
    imu, params = ca.SX.sym("imu", 7), ca.SX.sym("params", N_ERR + 1)
    p, v, q, ba, bg = x[XP], x[XV], x[XQ], x[XBA], x[XBG]
    accel, gyro, dt = imu[0:3], imu[3:6], imu[6]
    R = model.quat_rotation(q)
    f_w = R @ (accel - ba)
    a = f_w + ca.vertcat(0, 0, -params[N_ERR])
    q_next = _normalised(_quat_mul(q, _quat_exp((gyro - bg) * dt)))
    x_next = ca.vertcat(p + v * dt + (0.5 * dt * dt) * a, v + a * dt, q_next, x[XBA.start:])
    F = ca.SX.eye(N_ERR)
    F[P, V] = dt * ca.SX.eye(3)
    F[V, TH] = -_skew(dt * f_w)
    F[V, BA] = -dt * R
    F[TH, BG] = -dt * R
    P_next = F @ _symmetric(Pin) @ F.T + ca.diag(params[:N_ERR] * dt)
    return ca.Function("ekf_predict", [x, Pin, imu, params], [x_next, _symmetric(P_next)],
                       ["x", "P", "imu", "params"], ["x_next", "P_next"])


def update_function(rows: int) -> ca.Function:
    """ekf_update<rows>(x, P, y, Ht, r, gate) -> (x, P, dx, s, ratio): fuse innovation y (rows,) with
    Jacobian H (given transposed, N_ERR x rows: a row-major H as it lies in memory) and measurement
    variances r. S = H P H^T + R, s its diagonal, ratio the largest y_i^2 / (gate^2 s_i); K = P H^T S^-1,
    dx = K y, P' = P - K (P H^T)^T (= P - K S K^T) symmetrised, dx injected into the nominal state.
    The caller keeps x' and P' only when ratio <= 1."""
    x, Pin = ca.SX.sym("x", N_NOMINAL), ca.SX.sym("P", N_ERR, N_ERR)
    y, Ht, r, gate = ca.SX.sym("y", rows), ca.SX.sym("Ht", N_ERR, rows), ca.SX.sym("r", rows), ca.SX.sym("gate")
    Ps = _symmetric(Pin)
    PHt = Ps @ Ht
    S = Ht.T @ PHt + ca.diag(r)
    s = ca.diag(S)
    ratio = _max_nan(y * y / (gate * gate * s))
    K = PHt @ ca.inv(S)
    dx = K @ y
    P_next = Ps - K @ PHt.T
    x_next = ca.vertcat(x[XP] + dx[P], x[XV] + dx[V], _normalised(_quat_mul(_quat_exp(dx[TH]), x[XQ])),
                        x[XBA] + dx[BA], x[XBG] + dx[BG], x[XBB] + dx[BB])
    return ca.Function(f"ekf_update{rows}", [x, Pin, y, Ht, r, gate],
                       [x_next, _symmetric(0.5 * (P_next + P_next.T)), dx, s, ratio],
                       ["x", "P", "y", "Ht", "r", "gate"], ["x_next", "P_next", "dx", "s", "ratio"])


def mag_direction_function() -> ca.Function:
    """ekf_mag_direction(x, field, ref) -> (y, Ht): the 3D magnetometer fusion's innovation and Jacobian
    (transposed, as update_function takes it). With R_true = Exp(dth) R_est the field reads
    R_est^T Exp(-dth) u_ref ~ R_est^T (u_ref + [u_ref]x dth): y = m / |m| - R^T u_ref, H = R^T [u_ref]x
    on dth."""
    x, m, ref = ca.SX.sym("x", N_NOMINAL), ca.SX.sym("field", 3), ca.SX.sym("ref", 3)
    Rt = model.quat_rotation(x[XQ]).T
    y = m / ca.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]) - Rt @ ref
    Ht = ca.SX.zeros(N_ERR, 3)
    Ht[TH, :] = (Rt @ _skew(ref)).T
    return ca.Function("ekf_mag_direction", [x, m, ref], [y, ca.densify(Ht)], ["x", "field", "ref"], ["y", "Ht"])


def _generate(tmp) -> list[str]:
    cg = ca.CodeGenerator("ekf.c", {"with_header": False, "casadi_int": "long long int"})
    cg.add(predict_function())
    cg.add(mag_direction_function())
    for rows in range(1, MAX_ROWS + 1):
        cg.add(update_function(rows))
    cg.generate(str(tmp) + "/")
    return [str(tmp / "ekf.c")]


@functools.cache
def library(cache_dir=None, log=codegen.progress) -> ctypes.CDLL:
    """The compiled filter functions, built into the solver cache on first use (keyed by this module's
    and codegen's source, the CasADi version and the compiler flags)."""
    key = codegen.content_key({"ekf": N_NOMINAL}, (sys.modules[__name__], model, codegen))
    path, _ = codegen.build_cached(key, "ekf", "the EKF's predict and update", _generate,
                                   {"functions": ["ekf_predict", "ekf_mag_direction"]
                                    + [f"ekf_update{m}" for m in range(1, MAX_ROWS + 1)]},
                                   cache_dir, log, lib_name="ekf.so")
    return ctypes.PyDLL(str(path))  # keeps the GIL: a call of a few us costs less than releasing it


class _Update:
    """Buffers and the bound ekf_update<rows> for measurements of `rows` rows."""

    def __init__(self, lib, rows: int, x: np.ndarray, P: np.ndarray):
        self.y, self.H, self.r, self.gate = np.zeros(rows), np.zeros((rows, N_ERR)), np.zeros(rows), np.zeros(1)
        self.x, self.P, self.dx = np.zeros(N_NOMINAL), np.zeros((N_ERR, N_ERR)), np.zeros(N_ERR)
        self.s, self.ratio = np.zeros(rows), np.zeros(1)
        self.call = compiled.Bound(lib, f"ekf_update{rows}", [x, P, self.y, self.H, self.r, self.gate],
                           [self.x, self.P, self.dx, self.s, self.ratio])
        self.x_m, self.P_m = memoryview(self.x), memoryview(self.P.reshape(-1))  # what an accepted update copies
        self.r_m, self.gate_m, self.ratio_m = memoryview(self.r), memoryview(self.gate), memoryview(self.ratio)
        self.dpv = self.dx[0:6]  # the position and velocity correction


class ErrorStateEkf:
    def __init__(self, config: EkfConfig = EkfConfig()):
        self.config = config
        c = config
        self._x = np.zeros(N_NOMINAL)
        self._x[XQ.start] = 1.0
        self._P = np.zeros((N_ERR, N_ERR))
        self.t = 0.0
        lib = library()
        self._imu = np.zeros(7)
        params = np.array([0.0] * 3 + [c.accel_noise ** 2] * 3 + [c.gyro_noise ** 2] * 3 + [c.accel_bias_rw ** 2] * 3
                          + [c.gyro_bias_rw ** 2] * 3 + [c.baro_bias_rw ** 2] + [c.gravity])
        self._x_next, self._P_next = np.zeros(N_NOMINAL), np.zeros((N_ERR, N_ERR))
        self._predict = compiled.Bound(lib, "ekf_predict", [self._x, self._P, self._imu, params], [self._x_next, self._P_next])
        self._updates = {rows: _Update(lib, rows, self._x, self._P) for rows in range(1, MAX_ROWS + 1)}
        self._field, self._mag_ref = np.zeros(3), np.zeros(3)
        self._field_m = memoryview(self._field)
        mag = self._updates[3]  # the 3D magnetometer model writes its y and H straight into the update's
        self._mag_direction = compiled.Bound(lib, "ekf_mag_direction", [self._x, self._field, self._mag_ref], [mag.y, mag.H])
        self._hist_t = np.full(HISTORY, -np.inf)
        self._hist_pv = np.zeros((HISTORY, 6))  # position and velocity (x[0:6])
        self._hist_i = 0
        # Flat memoryviews of the same arrays, for what every IMU sample copies: a view's item and
        # slice assignments cost a fifth of numpy's on arrays this small (the same doubles).
        self._imu_m, self._x_m, self._x_next_m = memoryview(self._imu), memoryview(self._x), memoryview(self._x_next)
        self._P_m, self._P_next_m = memoryview(self._P.reshape(-1)), memoryview(self._P_next.reshape(-1))
        self._pv_m, self._hist_t_m = memoryview(self._x)[0:6], memoryview(self._hist_t)
        self._hist_pv_m = memoryview(self._hist_pv.reshape(-1))
        self.set_magnetic_field(*magnetic_field.declination_inclination_deg(*DEFAULT_HOME))

    # The state lives in the arrays the compiled functions are bound to: no setters, so they are changed
    # in place, never replaced.
    p = property(lambda self: self._x[XP], doc="position (m, ENU)")
    v = property(lambda self: self._x[XV], doc="velocity (m/s, ENU)")
    ba = property(lambda self: self._x[XBA], doc="accelerometer bias (m/s^2, body)")
    bg = property(lambda self: self._x[XBG], doc="gyro bias (rad/s, body)")
    P = property(lambda self: self._P, doc="error covariance (N_ERR x N_ERR), symmetric")

    @property
    def q(self) -> tuple[float, float, float, float]:
        """Attitude, body to world [w, x, y, z]."""
        return tuple(self._x[XQ].tolist())

    def nominal(self) -> list[float]:
        """The nominal state as floats, in x's order (XP, XV, XQ, XBA, XBG, XBB): one conversion for
        a node that publishes several of its parts."""
        return self._x.tolist()

    @property
    def R(self) -> np.ndarray:
        return quat_to_rot(self._x[XQ])

    @property
    def bb(self) -> float:
        """Barometer offset (m)."""
        return float(self._x[XBB])

    @bb.setter
    def bb(self, value: float) -> None:
        self._x[XBB] = value

    def set_magnetic_field(self, declination_deg: float, inclination_deg: float) -> None:
        """The Earth field's direction at home (the node looks it up by position before initialising)."""
        dec, inc = math.radians(declination_deg), math.radians(inclination_deg)
        # Earth field direction, ENU: north component along +y, down along -z.
        self.mag_ref = np.array([math.cos(inc) * math.sin(dec), math.cos(inc) * math.cos(dec), -math.sin(inc)])
        self.mag_ref_heading = math.atan2(self.mag_ref[1], self.mag_ref[0])
        self._mag_ref[:] = self.mag_ref

    # -- start ----------------------------------------------------------------------------------
    def initialise(self, t: float, accel_mean, mag_mean, position, pos_std, baro_height: float | None) -> None:
        """Level from the mean specific force, heading from the mean field, at rest at `position`."""
        c = self.config
        f = np.asarray(accel_mean, dtype=float)
        roll = math.atan2(f[1], f[2])
        pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
        q_tilt = quat_mul_floats((math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0),
                                 (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0))
        m_w = quat_to_rot(q_tilt) @ np.asarray(mag_mean, dtype=float)  # field levelled, heading still unknown
        yaw = wrap_pi(self.mag_ref_heading - math.atan2(m_w[1], m_w[0]))
        self._x[:] = 0.0
        self._x[XP] = position
        q = quat_mul_floats((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)), q_tilt)
        self._x[XQ] = np.array(_normalised(ca.DM(q))).ravel()
        self.bb = 0.0 if baro_height is None else float(baro_height - self.p[2])
        h, vstd = pos_std
        sig = np.array([h, h, vstd] + [c.init_vel] * 3 + [c.init_tilt] * 2 + [c.init_yaw]
                       + [c.init_accel_bias] * 3 + [c.init_gyro_bias] * 3 + [c.init_baro_bias])
        self._P[:] = np.diag(sig ** 2)
        self.t = t
        self._hist_t[:] = -np.inf
        self._record()

    # -- propagation ----------------------------------------------------------------------------
    def predict(self, accel, gyro, dt: float) -> None:
        """Propagate over dt with the specific force (m/s^2) and rate (rad/s) measured in body FLU."""
        imu = self._imu_m
        imu[0], imu[1], imu[2] = accel
        imu[3], imu[4], imu[5] = gyro
        imu[6] = dt
        self._predict()
        self._x_m[:] = self._x_next_m
        self._P_m[:] = self._P_next_m
        self.t += dt
        self._record()

    def _record(self) -> None:
        i = self._hist_i = (self._hist_i + 1) % HISTORY
        self._hist_t_m[i] = self.t
        self._hist_pv_m[6 * i:6 * i + 6] = self._pv_m

    def past(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time t (the nearest recorded instant; now if t is in the future)."""
        if t >= self.t - 1e-9:
            return self.p, self.v
        i = int(np.argmin(np.abs(self._hist_t - t)))
        return self._hist_pv[i, 0:3], self._hist_pv[i, 3:6]

    # -- measurements ---------------------------------------------------------------------------
    def update(self, y, H: np.ndarray, r_var, gate: float) -> Fusion:
        """Fuse innovation y (m,) with Jacobian H (m, N_ERR) and measurement variances r_var (m,)."""
        u = self._updates.get(len(H))
        if u is None:
            raise ValueError(f"a measurement of {len(H)} rows: the filter fuses 1 to {MAX_ROWS}")
        u.y[:] = y
        u.H[:] = H
        return self._fuse(u, r_var, gate)

    def _fuse(self, u: _Update, r_var, gate: float) -> Fusion:
        """The update with u's y and H."""
        if type(r_var) is float:  # one variance for every row
            r = u.r_m
            for k in range(len(r)):
                r[k] = r_var
        else:
            u.r[:] = r_var
        u.gate_m[0] = gate
        u.call()
        ratio = u.ratio_m[0]
        accepted = ratio <= 1.0  # NaN: rejected
        if accepted:
            self._x_m[:] = u.x_m
            self._P_m[:] = u.P_m
            np.add(self._hist_pv, u.dpv, out=self._hist_pv)  # the delayed fixes to come see the correction too
        return Fusion(u.y.copy(), u.s.copy(), ratio, accepted)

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
        return self.update((vz - self._x[5],), _H_VEL[2:3], (std * std,), gate)

    def fuse_baro(self, height: float, std: float, gate: float) -> Fusion:
        """Barometric height (m above home, as the baro sees it: truth + offset b_b)."""
        return self.update((height - (self._x[2] + self._x[XBB]),), _H_BARO, (std * std,), gate)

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
        return self.update((y,), H, (std * std,), gate)

    def fuse_mag_direction(self, field_body, std: float, gate: float) -> Fusion:
        """The measured field's direction (body FLU, any unit) against the Earth field's (mag_direction_function):
        its horizontal part gives heading, its dip gives tilt, which tells tilt from accelerometer bias
        even when the vehicle never turns (the heading-only fusion cannot)."""
        x, y, z = field_body
        m = self._field_m
        m[0], m[1], m[2] = x, y, z
        if x * x + y * y + z * z < 1e-12:
            return Fusion(np.zeros(3), np.full(3, math.inf), math.inf, False)
        self._mag_direction()
        return self._fuse(self._updates[3], std * std, gate)

    def reset_position(self, pos, std) -> None:
        """Jump to a position fix (after a long run of rejections): the position's covariance restarts."""
        self._hist_pv[:, 0:3] += np.asarray(pos, dtype=float) - self.p
        self._x[XP] = pos
        self._reset_block(P, np.square(std))

    def reset_velocity(self, vel, std) -> None:
        self._hist_pv[:, 3:6] += np.asarray(vel, dtype=float) - self.v
        self._x[XV] = vel
        self._reset_block(V, np.square(std))

    def reset_vertical_velocity(self, vz: float, std: float) -> None:
        self._hist_pv[:, 5] += vz - self._x[5]
        self._x[5] = vz
        self._reset_block(slice(5, 6), [std * std])

    def _reset_block(self, block: slice, var) -> None:
        self._P[block, :] = 0.0
        self._P[:, block] = 0.0
        self._P[block, block] = np.diag(var)

    # -- queries --------------------------------------------------------------------------------
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self._P.diagonal(), 0.0))


def _selector(n_rows: int, entries) -> np.ndarray:
    H = np.zeros((n_rows, N_ERR))
    for r, c in entries:
        H[r, c] = 1.0
    return H


_H_POS = _selector(3, [(0, 0), (1, 1), (2, 2)])
_H_VEL = _selector(3, [(0, 3), (1, 4), (2, 5)])
_H_BARO = _selector(1, [(0, 2), (0, BB)])
