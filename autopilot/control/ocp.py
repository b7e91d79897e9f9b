"""The NMPC's optimal control problem (paper eq. 9), described once, apart from any solver.

Stage-wise, as acados and HPIPM see an OCP:
    min  sum_{k<N} |x_k - x_ref,k|^2_H + |U_k - u_ref|^2_R + w_E E_k  +  s_N |x_N - x_ref,N|^2_H
         with E_k = dt kT sum_i (t_i/kT)^1.5, the paper's eq. 8 energy of interval k (its "control
         effort minimisation"; w_E = 0, off, by default)
    s.t. x_{k+1} = F(x_k, U_k, d)  (RK4 over dt of the model, model.py),  x_0 = x_hat,
         U_k = M t_k with rotor thrusts t_min <= t_k <= t_max  (the paper's per-rotor limits; taking
         the rotor thrusts t as the decision variables makes them simple boxes),
         |v_k| <= v_max per axis and |q_x|, |q_y| <= sin(tilt_max/2)  for k >= 1 (path boxes), soft
         in the QP view: a violation s >= 0 costs 0.5 Z s^2 + z s (PATH_SLACK_*), an exact penalty, so
         the QP's solution is the hard one whenever that exists, and a state the vehicle already
         cannot bring inside the boxes by stage 1 (tilting past the limit with rate still on it) gives
         a QP with a solution instead of an infeasible one (HPIPM stopped on min_step there, tick
         after tick, and the LQR flew: measured on bench solver's constrained start).
Everything that changes in flight (the state estimate, the reference over the horizon, the weights,
and d, the estimated external force that makes the tracking offset-free: disturbance.py) is a
runtime input, so a new mission, retuned weight or new disturbance never regenerates code.

Two views of this one description:
- `build(config)`: the whole NLP in CasADi symbols (multiple shooting, w = [x_0, t_0, ..., x_N]) for
  CasADi's nlpsol solvers (sqpmethod, IPOPT) — used by the alternative solvers and the benchmark;
- `stage_function(config)`, `energy_function()` and `qp_description(...)`: F and its Jacobians for
  one interval, the energy term's local quadratic model, and the cost and boxes as numbers in HPIPM's
  stage-wise form: everything the HPIPM real-time iteration (rti_hpipm.c) takes; the C holds no
  formula or index of the OCP (tests check the two views solve to the same answer).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from autopilot.airframe import Airframe
from autopilot.control import model
from autopilot.param_store import FLOAT, ParamSpec

NX, NU = model.NX, model.NU
VELOCITY_INDICES = (3, 4, 5)
TILT_INDICES = (7, 8)  # q_x, q_y
PATH_INDICES = VELOCITY_INDICES + TILT_INDICES  # the states boxed from stage 1 on
QUATERNION_START = 6  # x[6:10], renormalised in each new linearisation point
# N: below this rotor thrust the energy term's t^1.5 curvature is capped (it is infinite at 0)
ENERGY_THRUST_FLOOR = 0.05
# The path boxes' slack penalty, per unit of violation (m/s or quaternion component): the L1 weight
# above the boxes' multipliers on the bench's constrained start (so an exact penalty), the L2 weight
# keeps the interior point well conditioned.
PATH_SLACK_L1 = 1e4
PATH_SLACK_L2 = 1e2

# Weights on the state error [p, v, q, w] and on U - u_ref = [F, tau] - [mg, 0]: position dominates,
# q_x/q_y are nearly free so the vehicle can tilt, yaw (q_z) is held firmly, torques are expensive so
# the attitude loop stays well damped.
DEFAULT_STATE_WEIGHTS = (300.0, 300.0, 400.0, 20.0, 20.0, 30.0, 0.0, 2.0, 2.0, 60.0, 2.0, 2.0, 2.0)
DEFAULT_INPUT_WEIGHTS = (1.0, 200.0, 200.0, 200.0)


@dataclass(frozen=True)
class OcpConfig:
    variant: str = "aero"  # model.VARIANTS
    horizon: int = 20  # N, as in the paper
    dt: float = 0.05  # s per shooting interval: a 1 s look-ahead
    rk4_substeps: int = 1
    terminal_weight_scale: float = 5.0
    velocity_max_m_s: float = 5.0
    tilt_max_deg: float = 35.0
    airframe: Airframe = field(default_factory=Airframe)
    # (k_d, k_z), N/(rad/s * m/s): the aero variant's rotor drag; 0 (the default) is the paper's model.
    # An identified model (model.load_model_file) sets it.
    rotor_drag: tuple[float, float] = (0.0, 0.0)

    def describe(self) -> dict:
        """Everything that defines the problem (the solver cache key is a hash of this)."""
        return dataclasses.asdict(self)


def thrust_step(config: OcpConfig, dt: float | None = None) -> ca.Function:
    """F(x, t, d) -> x_next with the rotor thrusts t as input (U = M t) and an external force d."""
    rotor_drag = config.rotor_drag if config.variant == "aero" and any(config.rotor_drag) else None
    step = model.rk4_step(config.airframe, config.variant, config.dt if dt is None else dt,
                          config.rk4_substeps, with_force=True, rotor_drag=rotor_drag)
    x, t, d = ca.SX.sym("x", NX), ca.SX.sym("t", NU), ca.SX.sym("d", 3)
    if rotor_drag is None:
        x_next = step(x, config.airframe.mixer @ t, d)
    else:  # w_i = sqrt(t_i / kT), floored where the square root's slope blows up
        speeds = ca.sqrt(ca.fmax(t, ENERGY_THRUST_FLOOR) / config.airframe.k_thrust)
        x_next = step(x, config.airframe.mixer @ t, d, ca.sum1(speeds))
    return ca.Function("F", [x, t, d], [x_next], ["x", "t", "d"], ["x_next"])


def stage_function(config: OcpConfig) -> ca.Function:
    """qp_stage(x, t, d) -> (x_next, dF/dx, dF/dt), dense, for the real-time iteration's linearisation."""
    x, t, d = ca.SX.sym("x", NX), ca.SX.sym("t", NU), ca.SX.sym("d", 3)
    x_next = thrust_step(config)(x, t, d)
    return ca.Function("qp_stage", [x, t, d],
                       [x_next, ca.densify(ca.jacobian(x_next, x)), ca.densify(ca.jacobian(x_next, t))],
                       ["x", "t", "d"], ["x_next", "A", "B"])


def path_bounds(config: OcpConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on the states PATH_INDICES = (v_x, v_y, v_z, q_x, q_y) from stage 1 on."""
    s = math.sin(math.radians(config.tilt_max_deg) / 2)
    v = config.velocity_max_m_s
    return np.array([-v, -v, -v, -s, -s]), np.array([v, v, v, s, s])


def rotor_thrust_bounds(config: OcpConfig) -> tuple[float, float]:
    return config.airframe.rotor_thrust_min_n, config.airframe.rotor_thrust_max_n


def box_bounds(config: OcpConfig, x_hat) -> tuple[np.ndarray, np.ndarray]:
    """lbw, ubw over w = [x_0, t_0, x_1, t_1, ..., x_N]."""
    n, stride = config.horizon, NX + NU
    lbw = np.full(stride * n + NX, -np.inf)
    ubw = np.full(stride * n + NX, np.inf)
    lbw[:NX] = ubw[:NX] = x_hat
    t_lo, t_hi = rotor_thrust_bounds(config)
    p_lo, p_hi = path_bounds(config)
    path = np.array(PATH_INDICES)
    for k in range(n + 1):
        if k < n:
            lbw[k * stride + NX:(k + 1) * stride] = t_lo
            ubw[k * stride + NX:(k + 1) * stride] = t_hi
        if k >= 1:
            lbw[k * stride + path] = p_lo
            ubw[k * stride + path] = p_hi
    return lbw, ubw


def parameter_layout(horizon: int) -> dict[str, slice]:
    """Where each runtime quantity sits in the NLP's parameter vector p."""
    sizes = [("x_ref", NX * (horizon + 1)), ("u_ref", NU), ("q_diag", NX), ("r_diag", NU), ("force", 3),
             ("energy_weight", 1)]
    layout, start = {}, 0
    for name, size in sizes:
        layout[name] = slice(start, start + size)
        start += size
    layout["size"] = slice(0, start)
    return layout


def energy_coefficient(config: OcpConfig, energy_weight: float) -> float:
    """a in w_E E_k = a sum_i t_i^1.5 (E_k as in the module docstring)."""
    return energy_weight * config.dt / math.sqrt(config.airframe.k_thrust)


def hover_input(config: OcpConfig) -> np.ndarray:
    """u_ref = [m g, 0, 0, 0]: the input the cost pulls toward."""
    return np.array([config.airframe.hover_thrust_n, 0.0, 0.0, 0.0])


def _energy_shape(t):
    """E_k / a per rotor: t^1.5 above ENERGY_THRUST_FLOOR, below it that point's second-order
    expansion, the model the real-time iteration uses, so the exact Hessian stays finite at zero
    thrust (t^1.5 has infinite curvature there: IPOPT stopped on a NaN Hessian in a descent)."""
    floor = ENERGY_THRUST_FLOOR
    below = ca.fmin(t - floor, 0)
    return ca.fmax(t, floor) ** 1.5 + 1.5 * math.sqrt(floor) * below + 0.375 / math.sqrt(floor) * below ** 2


def energy_function() -> ca.Function:
    """qp_energy(t, a) -> (value, h, l) per rotor: the energy term a t^1.5 at t, and its second-order
    model about tb = max(t, ENERGY_THRUST_FLOOR) as 0.5 h t^2 + l t + const, which the real-time
    iteration adds to its QP (slope g = 1.5 a sqrt(tb), curvature h = 0.75 a / sqrt(tb), l = g - h tb)."""
    t, a = ca.SX.sym("t", NU), ca.SX.sym("a")
    tb = ca.fmax(t, ENERGY_THRUST_FLOOR)
    g, h = 1.5 * a * ca.sqrt(tb), 0.75 * a / ca.sqrt(tb)
    return ca.Function("qp_energy", [t, a], [a * _energy_shape(t), h, g - h * tb],
                       ["t", "a"], ["value", "curvature", "linear"])


def tracking_cost(config: OcpConfig, state_weights) -> tuple[np.ndarray, np.ndarray]:
    """Q, Q_N with 0.5 e'Q e = |e|^2_H (stage) and 0.5 e'Q_N e = s_N |e|^2_H (terminal), e = x - x_ref."""
    q = np.asarray(state_weights, dtype=float)
    return np.diag(2.0 * q), np.diag(2.0 * config.terminal_weight_scale * q)


def thrust_cost(config: OcpConfig, input_weights) -> tuple[np.ndarray, np.ndarray, float]:
    """R, r, c with 0.5 t'R t + r't + c = (M t - u_ref)' diag(w) (M t - u_ref), w = input_weights, in the
    rotor thrusts t: R = 2 M' diag(w) M, r = -2 M' diag(w) u_ref, c = u_ref' diag(w) u_ref. Summed rotor
    by rotor in a fixed order (not BLAS, whose order and FMA use vary) so the numbers are reproducible
    to the last bit."""
    m, w, u_ref = config.airframe.mixer, np.asarray(input_weights, dtype=float), hover_input(config)
    rows = range(NU)
    quad = 2.0 * sum(np.outer(m[l] * w[l], m[l]) for l in rows)
    lin = -sum(2.0 * m[l] * w[l] * u_ref[l] for l in rows)
    const = sum(w[l] * u_ref[l] * u_ref[l] for l in rows)
    return quad, lin, float(const)


@dataclass(frozen=True)
class QpDescription:
    """The OCP's cost and boxes in HPIPM's stage-wise form, as numbers (rti_hpipm.c's inputs):
        stage    0.5 (x - x_ref)'Q (x - x_ref) + 0.5 t'R t + r't + c + a sum_i t_i^1.5
        terminal 0.5 (x - x_ref)'Q_N (x - x_ref)
        t_min <= t_k <= t_max;  path_min <= x_k[path_indices] <= path_max for k >= 1, soft: a
        violation s >= 0 of either side costs 0.5 slack_l2 s^2 + slack_l1 s (per boxed state)."""

    Q: np.ndarray
    Q_N: np.ndarray
    R: np.ndarray
    r: np.ndarray
    c: float
    energy_a: float
    t_min: np.ndarray
    t_max: np.ndarray
    path_indices: np.ndarray
    path_min: np.ndarray
    path_max: np.ndarray
    slack_l2: np.ndarray
    slack_l1: np.ndarray


def qp_description(config: OcpConfig, state_weights, input_weights, energy_weight: float = 0.0) -> QpDescription:
    Q, Q_N = tracking_cost(config, state_weights)
    R, r, c = thrust_cost(config, input_weights)
    t_lo, t_hi = rotor_thrust_bounds(config)
    p_lo, p_hi = path_bounds(config)
    return QpDescription(Q, Q_N, R, r, c, energy_coefficient(config, energy_weight), np.full(NU, t_lo),
                         np.full(NU, t_hi), np.array(PATH_INDICES), p_lo, p_hi,
                         np.full(len(PATH_INDICES), PATH_SLACK_L2), np.full(len(PATH_INDICES), PATH_SLACK_L1))


@dataclass(frozen=True)
class Ocp:
    """The NLP view: decision vector, parameters, cost, gap constraints (= 0)."""

    config: OcpConfig
    w: ca.MX
    p: ca.MX
    f: ca.MX
    g: ca.MX

    @property
    def nw(self) -> int:
        return self.w.numel()

    @property
    def np(self) -> int:
        return self.p.numel()

    @property
    def ng(self) -> int:
        return self.g.numel()

    def gauss_newton_hessian(self) -> ca.Function:
        """Lagrangian Hessian without constraint curvature: the cost is quadratic, so this is exact
        for the cost and drops only the dynamics' second derivatives (no spikes, always convex)."""
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", self.ng)
        hess = ca.hessian(lam_f * self.f, self.w)[0]
        return ca.Function("nlp_hess_l", [self.w, self.p, lam_f, lam_g], [hess],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])


def build(config: OcpConfig) -> Ocp:
    """Multiple shooting. An MX graph that *calls* the step F once per stage instead of inlining it,
    so generated C holds F and its Jacobian once, not N expanded copies."""
    n = config.horizon
    step = thrust_step(config)
    mixer = config.airframe.mixer
    layout = parameter_layout(n)
    p = ca.MX.sym("p", layout["size"].stop)
    x_ref = ca.reshape(p[layout["x_ref"]], NX, n + 1)
    u_ref, q_diag, r_diag = p[layout["u_ref"]], p[layout["q_diag"]], p[layout["r_diag"]]
    force = p[layout["force"]]
    energy_a = energy_coefficient(config, p[layout["energy_weight"]])
    xs = [ca.MX.sym(f"x{k}", NX) for k in range(n + 1)]
    ts = [ca.MX.sym(f"t{k}", NU) for k in range(n)]
    w = ca.vertcat(*[v for k in range(n) for v in (xs[k], ts[k])], xs[n])
    cost, gaps = 0, []
    for k in range(n):
        ex, eu = xs[k] - x_ref[:, k], mixer @ ts[k] - u_ref
        cost += ca.dot(q_diag * ex, ex) + ca.dot(r_diag * eu, eu)
        cost += energy_a * ca.sum1(_energy_shape(ts[k]))
        gaps.append(step(xs[k], ts[k], force) - xs[k + 1])
    ex = xs[n] - x_ref[:, n]
    cost += config.terminal_weight_scale * ca.dot(q_diag * ex, ex)
    return Ocp(config, w, p, cost, ca.vertcat(*gaps))


# The weights as parameters: each QP_W_* / QP_R_* sets these entries of the state (H) or input (R)
# diagonal; defaults are the weights above, so the parameter table and the solver cannot disagree.
_STATE_WEIGHT_PARAMS = (
    ("QP_W_XY", (0, 1), "horizontal position error"), ("QP_W_Z", (2,), "vertical position error"),
    ("QP_W_VXY", (3, 4), "horizontal velocity error"), ("QP_W_VZ", (5,), "vertical velocity error"),
    ("QP_W_Q0", (6,), "the quaternion's w error"), ("QP_W_TILT", (7, 8), "the quaternion's x, y error"),
    ("QP_W_YAW", (9,), "the quaternion's z error"), ("QP_W_RATE", (10, 11, 12), "body rate error"))
_INPUT_WEIGHT_PARAMS = (("QP_R_THRUST", (0,), "thrust error from hover"), ("QP_R_TORQUE", (1, 2, 3), "each torque"))
# The tilt limit is a number of the QP (path_bounds), not of the generated code: a new value needs no
# new solver, and the default is OcpConfig's, so a run without the parameter flies as before.
TILT_MAX_LIMIT_DEG = 60.0
PARAMS = (tuple(ParamSpec(name, DEFAULT_STATE_WEIGHTS[entries[0]], 0.0, 1e5, FLOAT, "", "nmpc", f"weight on {what}")
                for name, entries, what in _STATE_WEIGHT_PARAMS)
          + tuple(ParamSpec(name, DEFAULT_INPUT_WEIGHTS[entries[0]], 1e-6, 1e5, FLOAT, "", "nmpc", f"weight on {what}")
                  for name, entries, what in _INPUT_WEIGHT_PARAMS)
          + (ParamSpec("QP_TILT_MAX", OcpConfig.tilt_max_deg, 5.0, TILT_MAX_LIMIT_DEG, FLOAT, "deg", "nmpc",
                       "tilt limit of the NMPC (its |q_x|, |q_y| path bound); up to 60 for agile flight"),))


def with_params(config: OcpConfig, params) -> OcpConfig:
    """The config with the runtime numbers the parameters set (QP_TILT_MAX)."""
    return dataclasses.replace(config, tilt_max_deg=float(params["QP_TILT_MAX"]))


def nmpc_weights(params) -> dict[str, tuple[float, ...]]:
    """The diagonal weights from a parameter store (QP_W_* / QP_R_*), as the solvers' keyword arguments."""
    def diagonal(groups, size):
        w = [0.0] * size
        for name, entries, _ in groups:
            for i in entries:
                w[i] = float(params[name])
        return tuple(w)
    return {"state_weights": diagonal(_STATE_WEIGHT_PARAMS, NX), "input_weights": diagonal(_INPUT_WEIGHT_PARAMS, NU)}
