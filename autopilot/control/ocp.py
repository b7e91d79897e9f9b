"""The NMPC's optimal control problem (paper eq. 9), described apart from any solver.

Multiple shooting over N RK4 intervals of `dt`: decision vector w = [x_0, u_0, ..., x_{N-1}, u_{N-1},
x_N], gap constraints F(x_k, u_k) - x_{k+1} = 0, the initial state lifted as x_0 - x_hat = 0, and
per-rotor thrust limits as linear constraints on U through the inverse mixer. The problem is an MX
graph that *calls* the RK4 step F (an SX function) once per stage instead of inlining it: generated
C then holds F and its Jacobian once, not N expanded copies (a few hundred kB that gcc compiles in
seconds, against minutes for the expanded graph). Everything that changes
during a flight (state estimate, reference over the horizon, weights) is a runtime parameter, so a new
mission or a retuned weight never regenerates code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from autopilot.airframe import Airframe
from autopilot.control import model

# Weights on the state error [p, v, q, w] and the input error [F, tau]; tuned on the square and helix
# (see README "Controller"): position dominates, quaternion x/y are nearly free so the vehicle can tilt,
# yaw (q_z) is held firmly, torques are expensive so the attitude loop stays well damped.
DEFAULT_STATE_WEIGHTS = (300.0, 300.0, 400.0, 20.0, 20.0, 30.0, 0.0, 2.0, 2.0, 60.0, 2.0, 2.0, 2.0)
DEFAULT_INPUT_WEIGHTS = (1.0, 200.0, 200.0, 200.0)


@dataclass(frozen=True)
class OcpConfig:
    variant: str = "aero"  # model.VARIANTS
    horizon: int = 20  # N, as in the paper
    dt: float = 0.05  # s per shooting interval: a 1 s look-ahead
    rk4_substeps: int = 1
    terminal_weight_scale: float = 5.0
    airframe: Airframe = field(default_factory=Airframe)

    def describe(self) -> dict:
        """Everything the generated code depends on (the cache key is a hash of this)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Ocp:
    """The NLP in CasADi symbols, with the dimensions and bounds a solver needs."""

    config: OcpConfig
    w: ca.MX
    p: ca.MX
    f: ca.MX
    g: ca.MX
    lbg: np.ndarray
    ubg: np.ndarray

    @property
    def nw(self) -> int:
        return self.w.numel()

    @property
    def np(self) -> int:
        return self.p.numel()

    def gauss_newton_hessian(self) -> ca.Function:
        """Lagrangian Hessian without constraint curvature: the cost is quadratic, so this is exact
        for the cost and drops only the dynamics' second derivatives (no spikes, always convex)."""
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", self.g.numel())
        hess = ca.triu(ca.hessian(lam_f * self.f, self.w)[0])
        return ca.Function(
            "nlp_hess_l", [self.w, self.p, lam_f, lam_g], [hess],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        )


NX, NU = model.NX, model.NU


def parameter_layout(horizon: int) -> dict[str, slice]:
    """Where each runtime quantity sits in the parameter vector p."""
    sizes = [("x_hat", NX), ("x_ref", NX * (horizon + 1)), ("u_ref", NU), ("q_diag", NX), ("r_diag", NU)]
    layout, start = {}, 0
    for name, size in sizes:
        layout[name] = slice(start, start + size)
        start += size
    layout["size"] = slice(0, start)
    return layout


def build(config: OcpConfig) -> Ocp:
    n = config.horizon
    step = model.rk4_step(config.airframe, config.variant, config.dt, config.rk4_substeps)
    layout = parameter_layout(n)
    p = ca.MX.sym("p", layout["size"].stop)
    x_hat = p[layout["x_hat"]]
    x_ref = ca.reshape(p[layout["x_ref"]], NX, n + 1)
    u_ref, q_diag, r_diag = p[layout["u_ref"]], p[layout["q_diag"]], p[layout["r_diag"]]

    xs = [ca.MX.sym(f"x{k}", NX) for k in range(n + 1)]
    us = [ca.MX.sym(f"u{k}", NU) for k in range(n)]
    w = ca.vertcat(*[v for k in range(n) for v in (xs[k], us[k])], xs[n])

    mix_inv = np.linalg.inv(config.airframe.mixer)
    f_min, f_max = config.airframe.rotor_thrust_min_n, config.airframe.rotor_thrust_max_n
    cost = 0
    g, lbg, ubg = [xs[0] - x_hat], [np.zeros(NX)], [np.zeros(NX)]
    for k in range(n):
        ex, eu = xs[k] - x_ref[:, k], us[k] - u_ref
        cost += ca.dot(q_diag * ex, ex) + ca.dot(r_diag * eu, eu)
        g += [step(xs[k], us[k]) - xs[k + 1], mix_inv @ us[k]]
        lbg += [np.zeros(NX), np.full(4, f_min)]
        ubg += [np.zeros(NX), np.full(4, f_max)]
    ex = xs[n] - x_ref[:, n]
    cost += config.terminal_weight_scale * ca.dot(q_diag * ex, ex)
    return Ocp(config, w, p, cost, ca.vertcat(*g), np.concatenate(lbg), np.concatenate(ubg))
