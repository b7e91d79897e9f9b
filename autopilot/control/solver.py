"""The compiled NMPC, loaded and called once per control tick, with its warm start.

Pure computation: no bus, no clock of its own. The controller node (autopilot/control/nmpc.py) feeds
it the state estimate and the reference over the horizon and decides what to do when it fails.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from autopilot.control import codegen, ocp

NX, NU = ocp.NX, ocp.NU
GAP_TOLERANCE = 1e-2  # max |x_{k+1} - F(x_k,u_k)| after the step; larger means the QP step was bad


@dataclass(frozen=True)
class Solution:
    u: np.ndarray  # first input [F, tau_x, tau_y, tau_z]
    status: str  # "ok" or why the solution must not be used
    iterations: int
    cost: float
    solve_time_ms: float
    states: np.ndarray  # predicted x_0..x_N, shape (N+1, 13)


class NmpcSolver:
    def __init__(self, config: ocp.OcpConfig, library: codegen.Library,
                 state_weights=ocp.DEFAULT_STATE_WEIGHTS, input_weights=ocp.DEFAULT_INPUT_WEIGHTS):
        self.config = config
        self.horizon = n = config.horizon
        self._fn = library.load()
        self._layout = ocp.parameter_layout(n)
        self._p = np.zeros(self._layout["size"].stop)
        self._p[self._layout["q_diag"]] = state_weights
        self._p[self._layout["r_diag"]] = input_weights
        hover = np.array([config.airframe.hover_thrust_n, 0.0, 0.0, 0.0])
        self._p[self._layout["u_ref"]] = hover
        self._hover = hover
        self._nw = (NX + NU) * n + NX
        self._ng = NX + (NX + 4) * n
        self._w: np.ndarray | None = None
        # Primal warm start only: qrqp warm-started with the previous tick's multipliers takes wrong
        # active sets once the thrust limits engage and then stalls for hundreds of ms (measured);
        # from zero multipliers it solves every tick in a few active-set iterations.
        self._lam_x = np.zeros(self._nw)
        self._lam_g = np.zeros(self._ng)
        # Index arrays to pull states and inputs out of w = [x0, u0, x1, u1, ..., xN].
        stride = NX + NU
        self._x_idx = np.array([[k * stride + i for i in range(NX)] for k in range(n + 1)])
        self._u_idx = np.array([[k * stride + NX + i for i in range(NU)] for k in range(n)])

    def reset(self) -> None:
        self._w = None

    def _cold_start(self, x_hat: np.ndarray) -> np.ndarray:
        w = np.zeros(self._nw)
        w[self._x_idx] = x_hat
        w[self._u_idx] = self._hover
        return w

    def solve(self, x_hat, x_ref) -> Solution:
        """x_hat: state estimate (13); x_ref: reference states over the horizon, shape (N+1, 13)."""
        x_hat = np.asarray(x_hat, dtype=float)
        self._p[self._layout["x_hat"]] = x_hat
        self._p[self._layout["x_ref"]] = np.asarray(x_ref, dtype=float).reshape(-1)
        w0 = self._w if self._w is not None else self._cold_start(x_hat)
        start = time.perf_counter()
        w, cost, g, _, _ = self._fn(w0, self._p, self._lam_x, self._lam_g)
        elapsed_ms = (time.perf_counter() - start) * 1e3
        w = np.asarray(w).ravel()
        cost = float(cost)
        gap = np.abs(np.asarray(g).ravel()[NX:NX + NX]).max()  # first shooting gap
        if not (np.all(np.isfinite(w)) and np.isfinite(cost)):
            status = "non_finite"
        elif gap > GAP_TOLERANCE:
            status = "diverged"
        else:
            status = "ok"
        # A bad iterate is no warm start: begin again from hover next tick.
        self._w = w if status == "ok" else None
        return Solution(w[self._u_idx[0]], status, 1, cost, elapsed_ms, w[self._x_idx])
