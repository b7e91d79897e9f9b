"""The NMPC solvers behind one interface: `solve(x_hat, x_ref, force) -> Solution`, warm-started tick to tick.

Pure computation: no bus, no clock of its own. The controller node (nmpc.py) feeds them the state
estimate and the reference over the horizon and decides what to do when a solution is not "ok".

- HpipmRtiSolver: the shipped default, the compiled rti_hpipm.c library called through ctypes.
- QrqpRtiSolver: the generated CasADi sqpmethod/qrqp iteration (codegen "qrqp-rti").
- IpoptSolver: CasADi + IPOPT to convergence, the paper's setup; not generated (IPOPT cannot be),
  for the benchmark and for checking the others.
"""

from __future__ import annotations

import ctypes
import math
import time

import casadi as ca
import numpy as np

from autopilot.control import codegen, ocp
from autopilot.msgs import frozen

NX, NU = ocp.NX, ocp.NU
GAP_TOLERANCE = 1.0  # max |x_{k+1} - F(x_k, t_k)| the new iterate may leave; larger: a bad step
# Riccati sweeps of the active-set loop before a QP goes to HPIPM: from bench solver's constrained
# start the active sets settle in 1-5 (the thrust and the velocity and tilt boxes)
RICCATI_SWEEPS = 6
HPIPM_ITER_MAX = 50  # a QP with active state boxes takes 20-30 interior-point iterations
HPIPM_TOL = 1e-6


@frozen
class Solution:
    thrusts: np.ndarray  # first rotor thrusts t_0 (N per rotor); U = M t_0 is the paper's [F, tau]
    status: str  # "ok", or why the solution must not be used
    iterations: int  # QP (interior point) iterations, or SQP iterations for IPOPT
    cost: float
    solve_time_ms: float
    states: np.ndarray  # predicted x_0..x_N, (N+1, 13)
    qp: str  # which QP method produced it: riccati, hpipm, qrqp, ipopt
    # the solve's CPU time in its thread (ms), where measured: unlike solve_time_ms (wall time) not
    # inflated when the process waits for a core; NaN where not measured
    solve_cpu_ms: float = float("nan")


class _Base:
    """Warm start bookkeeping shared by all solvers: the trajectory [x_0..x_N, t_0..t_{N-1}]."""

    def __init__(self, config: ocp.OcpConfig, state_weights, input_weights, energy_weight=0.0):
        self.config = config
        self.energy_weight = float(energy_weight)
        self.horizon = config.horizon
        self.mixer = config.airframe.mixer
        self.state_weights = np.asarray(state_weights, dtype=float)
        self.input_weights = np.asarray(input_weights, dtype=float)
        self.hover_thrusts = np.full(NU, config.airframe.hover_thrust_n / 4)
        self._xs: np.ndarray | None = None
        self._ts: np.ndarray | None = None

    def reset(self) -> None:
        self._xs = self._ts = None

    def _guess(self, x_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._xs is None:
            return np.tile(x_hat, (self.horizon + 1, 1)), np.tile(self.hover_thrusts, (self.horizon, 1))
        return self._xs, self._ts

    def _finish(self, xs, ts, status, iterations, cost, elapsed_ms, gap, qp, cpu_ms=float("nan"),
                finite: bool | None = None) -> Solution:
        """`finite`: whether xs and ts are all finite, when the caller has tested them as one array."""
        if status == "ok":
            if finite is None:
                finite = bool(np.isfinite(xs).all() and np.isfinite(ts).all())
            if not (finite and math.isfinite(cost)):
                status = "non_finite"
            elif not gap <= GAP_TOLERANCE:  # NaN too
                status = "diverged"
        if status == "ok":
            self._xs, self._ts = xs, ts
        else:
            self.reset()  # a bad iterate is no warm start: start again from hover next tick
        return Solution(ts[0].copy(), status, int(iterations), float(cost), elapsed_ms, xs, qp, cpu_ms)


def _colmajor(a) -> np.ndarray:
    """Contiguous doubles, matrices column-major: how rti_hpipm.c (and HPIPM) read them."""
    return np.ascontiguousarray(np.asarray(a, dtype=float).T)


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
    lib.rti_dims.argtypes = [ip] * 4
    lib.rti_dims.restype = ctypes.c_int
    lib.rti_create.argtypes = ([dp] * 4 + [ctypes.c_double] * 2 + [dp, dp, ip, dp, dp, dp, dp]
                               + [ctypes.c_int, ctypes.c_int, ctypes.c_double, ip, ctypes.c_char_p, ctypes.c_int])
    lib.rti_create.restype = ctypes.c_void_p
    lib.rti_solve.argtypes = [ctypes.c_void_p] + [dp] * 5
    lib.rti_solve.restype = ctypes.c_int
    lib.rti_free.argtypes = [ctypes.c_void_p]
    lib.rti_free.restype = None
    return lib


def check_dims(lib: ctypes.CDLL, config: ocp.OcpConfig, path) -> None:
    """Raise if the library was built for other sizes than `config` (its buffers would not fit)."""
    got = [ctypes.c_int() for _ in range(4)]
    lib.rti_dims(*(ctypes.byref(v) for v in got))
    want = codegen.rti_defines(config)
    names = {"nx": "QP_NX", "nu": "QP_NU", "horizon": "QP_N", "path boxes": "QP_NBX_PATH"}
    wrong = [f"{name} {v.value} in the library, {want[key]} in the config"
             for (name, key), v in zip(names.items(), got) if v.value != want[key]]
    if wrong:
        raise ValueError(f"solver library {path} does not match the OCP config: {'; '.join(wrong)}")


class HpipmRtiSolver(_Base):
    """One independent solver in the compiled library (rti_create); close() or garbage collection
    frees it. riccati_sweeps: the active-set loop's limit before a QP goes to HPIPM (0: every QP)."""

    HPIPM_STATUS = {0: "ok", 1: "max_iter", 2: "min_step", 3: "nan"}
    RTI_ENOMEM = 1  # rti_create's code for a failed allocation

    def __init__(self, config: ocp.OcpConfig, library: codegen.Library,
                 state_weights=ocp.DEFAULT_STATE_WEIGHTS, input_weights=ocp.DEFAULT_INPUT_WEIGHTS,
                 energy_weight: float = 0.0, riccati_sweeps: int = RICCATI_SWEEPS):
        super().__init__(config, state_weights, input_weights, energy_weight)
        self._handle = None
        self._lib = _declare(ctypes.CDLL(str(library.path)))
        check_dims(self._lib, config, library.path)
        qp = ocp.qp_description(config, self.state_weights, self.input_weights, self.energy_weight)
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        doubles = [_colmajor(qp.Q), _colmajor(qp.Q_N), _colmajor(qp.R), _colmajor(qp.r)]
        bounds = [_colmajor(qp.t_min), _colmajor(qp.t_max)]
        idx = np.ascontiguousarray(qp.path_indices, dtype=np.intc)
        path = [_colmajor(qp.path_min), _colmajor(qp.path_max), _colmajor(qp.slack_l2), _colmajor(qp.slack_l1)]
        err, msg = ctypes.c_int(), ctypes.create_string_buffer(256)
        handle = self._lib.rti_create(*(a.ctypes.data_as(dp) for a in doubles), qp.c, qp.energy_a,
                                      *(a.ctypes.data_as(dp) for a in bounds), idx.ctypes.data_as(ip),
                                      *(a.ctypes.data_as(dp) for a in path), riccati_sweeps, HPIPM_ITER_MAX, HPIPM_TOL,
                                      ctypes.byref(err), msg, len(msg))
        if not handle:
            reason = f"rti_create failed: {msg.value.decode()} (code {err.value})"
            raise MemoryError(reason) if err.value == self.RTI_ENOMEM else RuntimeError(reason)
        self._handle = handle
        # The C's in/out buffers, allocated once with their pointers: a tick copies into them in place.
        # _traj holds the warm start [x_0..x_N, t_0..t_{N-1}] between ticks (as long as _xs is set).
        self._x_hat, self._x_ref, self._force = np.zeros(NX), np.zeros((self.horizon + 1, NX)), np.zeros(3)
        self._traj = np.zeros((self.horizon + 1) * NX + self.horizon * NU)
        self._info = np.zeros(5)  # status, iterations, cost, 1 if HPIPM solved it, the new iterate's defect
        self._inputs = (("x_hat", self._x_hat), ("x_ref", self._x_ref), ("force", self._force))
        # rti_solve's arguments as ctypes objects, called through a function pointer without argtypes:
        # a call with argtypes converts each argument again (~2 us a tick)
        self._solve_args = (ctypes.c_void_p(handle),) + tuple(
            a.ctypes.data_as(dp) for a in (self._x_hat, self._x_ref, self._force, self._traj, self._info))
        self._rti_solve = self._lib["rti_solve"]  # a new function pointer: the declared one keeps its argtypes
        self._rti_solve.restype = ctypes.c_int
        split = (self.horizon + 1) * NX
        self._traj_xs, self._traj_ts = (self._traj[:split].reshape(self.horizon + 1, NX),
                                        self._traj[split:].reshape(self.horizon, NU))

    def close(self) -> None:
        if self._handle:
            self._lib.rti_free(self._handle)
            self._handle = None

    def __del__(self):
        # __init__ may have failed before the library was loaded
        if getattr(self, "_handle", None):
            self.close()

    def solve(self, x_hat, x_ref, force=(0.0, 0.0, 0.0)) -> Solution:
        if not self._handle:
            raise RuntimeError("solve() on a closed HpipmRtiSolver")
        # the C reads exactly these sizes
        for (name, buffer), a in zip(self._inputs, (x_hat, x_ref, force)):
            shape = a.shape if type(a) is np.ndarray else np.shape(a)
            if shape != buffer.shape:
                raise ValueError(f"{name} has shape {shape}, expected {buffer.shape}")
            buffer[...] = a
        if self._xs is None:  # otherwise _traj still holds the last solution, the warm start
            xs, ts = self._guess(self._x_hat)
            self._traj_xs[...] = xs
            self._traj_ts[...] = ts
        start, cpu = time.perf_counter(), time.thread_time_ns()
        code = self._rti_solve(*self._solve_args)
        elapsed_ms = (time.perf_counter() - start) * 1e3
        cpu_ms = (time.thread_time_ns() - cpu) * 1e-6
        finite = bool(np.logical_and.reduce(np.isfinite(self._traj)))  # .all() without its Python wrapper
        _, iterations, cost, hpipm, defect = self._info.tolist()  # the status is the return code
        status = self.HPIPM_STATUS.get(code) or f"hpipm_{code}"  # the name formatted only for an unknown code
        # The divergence guard: the QP solved the linearised problem, the defect says how far the new
        # iterate is from the nonlinear dynamics. The solution outlives this tick's buffers: copies.
        return self._finish(self._traj_xs.copy(), self._traj_ts.copy(), status, iterations, cost, elapsed_ms,
                            defect, "hpipm" if hpipm else "riccati", cpu_ms, finite)


class _NlpSolver(_Base):
    """Shared by the CasADi nlpsol-based solvers: parameter vector and bounds of ocp.build."""

    def __init__(self, config, state_weights, input_weights, energy_weight=0.0):
        super().__init__(config, state_weights, input_weights, energy_weight)
        self._layout = ocp.parameter_layout(self.horizon)
        self._p = np.zeros(self._layout["size"].stop)
        self._p[self._layout["q_diag"]] = self.state_weights
        self._p[self._layout["r_diag"]] = self.input_weights
        self._p[self._layout["u_ref"]] = ocp.hover_input(config)
        self._p[self._layout["energy_weight"]] = self.energy_weight
        stride = NX + NU
        n = self.horizon
        self._x_idx = np.array([[k * stride + i for i in range(NX)] for k in range(n + 1)])
        self._t_idx = np.array([[k * stride + NX + i for i in range(NU)] for k in range(n)])

    def _pack(self, x_hat, x_ref, force):
        self._p[self._layout["x_ref"]] = np.asarray(x_ref, dtype=float).ravel()
        self._p[self._layout["force"]] = force
        xs, ts = self._guess(np.asarray(x_hat, dtype=float))
        w0 = np.zeros(self._x_idx.size + self._t_idx.size)
        w0[self._x_idx] = xs
        w0[self._t_idx] = ts
        lbw, ubw = ocp.box_bounds(self.config, x_hat)
        return w0, lbw, ubw

    def _unpack(self, w):
        w = np.asarray(w).ravel()
        return w[self._x_idx], w[self._t_idx]


class QrqpRtiSolver(_NlpSolver):
    def __init__(self, config: ocp.OcpConfig, library: codegen.Library,
                 state_weights=ocp.DEFAULT_STATE_WEIGHTS, input_weights=ocp.DEFAULT_INPUT_WEIGHTS,
                 energy_weight: float = 0.0):
        super().__init__(config, state_weights, input_weights, energy_weight)
        self._fn = ca.external(codegen.FUNCTION_NAME, str(library.path))

    def solve(self, x_hat, x_ref, force=(0.0, 0.0, 0.0)) -> Solution:
        w0, lbw, ubw = self._pack(x_hat, x_ref, force)
        start = time.perf_counter()
        w, cost, g = self._fn(w0, self._p, lbw, ubw)
        elapsed_ms = (time.perf_counter() - start) * 1e3
        xs, ts = self._unpack(w)
        gap = float(np.abs(np.asarray(g)).max())
        return self._finish(xs, ts, "ok", 1, float(cost), elapsed_ms, gap, "qrqp")


class IpoptSolver(_NlpSolver):
    def __init__(self, config: ocp.OcpConfig, state_weights=ocp.DEFAULT_STATE_WEIGHTS,
                 input_weights=ocp.DEFAULT_INPUT_WEIGHTS, tol: float = 1e-6, energy_weight: float = 0.0):
        super().__init__(config, state_weights, input_weights, energy_weight)
        problem = ocp.build(config)
        nlp = {"x": problem.w, "p": problem.p, "f": problem.f, "g": problem.g}
        self._solver = ca.nlpsol("ipopt", "ipopt", nlp, {
            "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": tol,
            "ipopt.max_iter": 200, "error_on_fail": False})

    def solve(self, x_hat, x_ref, force=(0.0, 0.0, 0.0)) -> Solution:
        w0, lbw, ubw = self._pack(x_hat, x_ref, force)
        start = time.perf_counter()
        sol = self._solver(x0=w0, p=self._p, lbx=lbw, ubx=ubw, lbg=0, ubg=0)
        elapsed_ms = (time.perf_counter() - start) * 1e3
        stats = self._solver.stats()
        xs, ts = self._unpack(sol["x"])
        status = "ok" if stats["success"] else stats["return_status"]
        return self._finish(xs, ts, status, stats["iter_count"], float(sol["f"]), elapsed_ms, 0.0, "ipopt")


def load_solver(config: ocp.OcpConfig, library: codegen.Library, **weights):
    cls = {"hpipm-rti": HpipmRtiSolver, "qrqp-rti": QrqpRtiSolver}[library.solver]
    return cls(config, library, **weights)
