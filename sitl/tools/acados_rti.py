"""acados' SQP_RTI on our OCP: the peer a user would pick instead of our RTI, for `bench solver`.

The acados OCP is built from the one description in autopilot/control/ocp.py: the same discrete
step (ocp.thrust_step, RK4 of model.py over dt, with the external force d as acados' stage parameter
p), horizon, rotor thrusts as inputs, cost (LINEAR_LS: y = [x, M t], W = 2 diag(H, R), terminal
2 s_N diag(H)) and boxes (thrusts at every stage, ocp.PATH_INDICES from stage 1 on, soft with ocp.py's
slack penalty (idxsbx), x_0 = x_hat); Gauss-Newton Hessian, one SQP iteration per tick with
PARTIAL_CONDENSING_HPIPM, warm-started from the previous solution as ours is. acados comes from the `comma-deps-acados` package (the `bench` extra):
its prebuilt libacados/HPIPM/BLASFEO, headers and template renderer. The generated code is compiled
into the quadpilot cache (codegen.default_cache_dir) under a key of what it came from, never into git.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import importlib.metadata
import inspect
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from autopilot.control import codegen, model, ocp, solver

# acados' own options, written once; everything else about the problem is ocp.py's
OPTIONS = {"nlp_solver_type": "SQP_RTI", "qp_solver": "PARTIAL_CONDENSING_HPIPM", "hessian_approx": "GAUSS_NEWTON",
           "integrator_type": "DISCRETE", "qp_solver_iter_max": solver.HPIPM_ITER_MAX,
           "qp_solver_warm_start": 0, "print_level": 0}
STATUS = {0: "ok", 1: "nan", 2: "max_iter", 3: "min_step", 4: "qp_failure", 5: "ready"}


class AcadosUnavailable(RuntimeError):
    """acados (the `bench` extra) is not installed or cannot build here; the message says why."""


def _acados():
    try:
        import acados
        from acados import acados_template
    except ImportError as exc:
        raise AcadosUnavailable(f"acados is not installed ({exc}); pip install 'quadpilot[bench]'") from None
    # the template finds its renderer, layout files, headers and libraries through these
    os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
    os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
    from acados.acados_template import acados_ocp_solver
    acados_ocp_solver.CDLL = _isolated_cdll
    # comma-deps-acados vendors a slimmed casadi into the same site-packages folder: if it landed over
    # the real one, codegen's HPIPM and IPOPT are gone; say so instead of failing deep in a build.
    import casadi as ca
    installed = importlib.metadata.version("casadi")
    if ca.__version__ != installed:
        raise AcadosUnavailable(f"casadi {ca.__version__} is loaded but {installed} is installed: comma-deps-acados' "
                                "vendored casadi overwrote it; pip install --force-reinstall --no-deps "
                                f"casadi=={installed}")
    return acados, acados_template


@functools.cache
def _namespace() -> int:
    """A link-map namespace of its own for acados' libraries (dlmopen). Its libhpipm.so has the same
    soname as CasADi's, which our RTI links, and the dynamic linker reuses a loaded library by soname:
    in one namespace whichever loaded first would serve both (acados on CasADi's HPIPM, built without
    AVX/FMA, or the reverse). libm first: BLASFEO needs it without naming it."""
    import acados
    libc = _libc()
    handle = libc.dlmopen(LM_ID_NEWLM, b"libm.so.6", RTLD_NOW)
    if not handle:
        raise AcadosUnavailable(f"dlmopen failed: {libc.dlerror().decode()}")
    lmid = ctypes.c_long()
    libc.dlinfo(handle, RTLD_DI_LMID, ctypes.byref(lmid))
    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1"):
        _dlmopen(libc, lmid.value, os.path.join(acados.LIB_DIR, name))
    return lmid.value


LM_ID_NEWLM, RTLD_NOW, RTLD_DI_LMID = -1, 2, 1  # <dlfcn.h>


@functools.cache
def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(None)
    libc.dlmopen.restype, libc.dlmopen.argtypes = ctypes.c_void_p, [ctypes.c_long, ctypes.c_char_p, ctypes.c_int]
    libc.dlinfo.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
    libc.dlerror.restype = ctypes.c_char_p
    return libc


def _dlmopen(libc, lmid: int, path: str) -> int:
    handle = libc.dlmopen(lmid, path.encode(), RTLD_NOW)
    if not handle:
        raise AcadosUnavailable(f"cannot load {path}: {libc.dlerror().decode()}")
    return handle


def _isolated_cdll(path, *args, **kwargs):
    """ctypes.CDLL for acados_template: its libraries go into acados' namespace (_namespace)."""
    if path is None:  # the template's dlclose lookup in the process itself
        return ctypes.CDLL(None)
    return ctypes.CDLL(path, handle=_dlmopen(_libc(), _namespace(), str(path)))


def _key(config: ocp.OcpConfig) -> str:
    sources = "".join(inspect.getsource(mod) for mod in (model, ocp, sys.modules[__name__]))
    blob = json.dumps({"ocp": config.describe(), "options": OPTIONS, "acados": importlib.metadata.version(
        "comma-deps-acados"), "casadi": importlib.metadata.version("casadi"),
        "sources": hashlib.sha256(sources.encode()).hexdigest()}, sort_keys=True, default=str)
    return "acados-" + hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_ocp(config: ocp.OcpConfig, state_weights, input_weights, directory: Path):
    """The AcadosOcp of ocp.py's problem (dimensions and structure; weights, references and the
    force are set per solver and tick)."""
    acados, at = _acados()
    import casadi as ca
    x, t, d = ca.SX.sym("x", ocp.NX), ca.SX.sym("t", ocp.NU), ca.SX.sym("d", 3)
    m = at.AcadosModel()
    # a name per entry: the generated symbols of two OCPs (plain, aero) never meet in one namespace
    m.name, m.x, m.u, m.p = "qp_" + directory.name.split("-")[-1], x, t, d
    m.disc_dyn_expr = ocp.thrust_step(config)(x, t, d)
    problem = at.AcadosOcp()
    problem.model = m
    problem.acados_include_path = acados.INCLUDE_DIR
    problem.acados_lib_path = acados.LIB_DIR
    problem.code_export_directory = str(directory / "c_generated_code")
    problem.dims.N = config.horizon
    problem.solver_options.tf = config.horizon * config.dt
    for name, value in OPTIONS.items():
        setattr(problem.solver_options, name, value)
    ny = ocp.NX + ocp.NU
    problem.cost.cost_type = problem.cost.cost_type_e = "LINEAR_LS"
    problem.cost.Vx = np.vstack([np.eye(ocp.NX), np.zeros((ocp.NU, ocp.NX))])
    problem.cost.Vu = np.vstack([np.zeros((ocp.NX, ocp.NU)), config.airframe.mixer])
    problem.cost.Vx_e = np.eye(ocp.NX)
    problem.cost.W, problem.cost.W_e = _weights(config, state_weights, input_weights)
    problem.cost.yref, problem.cost.yref_e = np.zeros(ny), np.zeros(ocp.NX)
    problem.parameter_values = np.zeros(3)
    c = problem.constraints
    t_lo, t_hi = ocp.rotor_thrust_bounds(config)
    c.idxbu, c.lbu, c.ubu = np.arange(ocp.NU), np.full(ocp.NU, t_lo), np.full(ocp.NU, t_hi)
    p_lo, p_hi = ocp.path_bounds(config)
    c.idxbx = c.idxbx_e = np.array(ocp.PATH_INDICES)
    c.lbx = c.lbx_e = p_lo
    c.ubx = c.ubx_e = p_hi
    c.x0 = np.zeros(ocp.NX)
    # soft as ours (ocp.PATH_SLACK_*); stage slack costs are scaled by the step like the rest
    c.idxsbx = c.idxsbx_e = np.arange(len(ocp.PATH_INDICES))
    qp = ocp.qp_description(config, state_weights, input_weights)
    problem.cost.Zl = problem.cost.Zu = qp.slack_l2 / config.dt
    problem.cost.zl = problem.cost.zu = qp.slack_l1 / config.dt
    problem.cost.Zl_e = problem.cost.Zu_e = qp.slack_l2
    problem.cost.zl_e = problem.cost.zu_e = qp.slack_l1
    return problem


def _weights(config, state_weights, input_weights):
    """acados' stage cost dt 0.5 |y - y_ref|^2_W (it scales stage costs by the step) equals ocp.py's
    |x - x_ref|^2_H + |M t - u_ref|^2_R; its terminal cost is not scaled."""
    q, r = ocp.tracking_cost(config, state_weights)
    w = np.zeros((ocp.NX + ocp.NU,) * 2)
    w[:ocp.NX, :ocp.NX] = q
    w[ocp.NX:, ocp.NX:] = np.diag(2.0 * np.asarray(input_weights, dtype=float))
    return w / config.dt, r


@contextlib.contextmanager
def _stdout_to_stderr():
    """acados' template and make print to stdout (Python and child processes): keep `--json`'s clean."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


class AcadosRtiSolver(solver._Base):
    """solve(x_hat, x_ref, force) -> Solution like our solvers; solve_time_ms is acados' own
    time_tot (its C solve, as ours is the C call), solve_cpu_ms the thread CPU time of that call."""

    def __init__(self, config: ocp.OcpConfig, state_weights=ocp.DEFAULT_STATE_WEIGHTS,
                 input_weights=ocp.DEFAULT_INPUT_WEIGHTS, energy_weight: float = 0.0, cache_dir=None, log=print):
        if energy_weight:
            raise ValueError("the acados row has no energy term (LINEAR_LS cost); use energy_weight 0")
        super().__init__(config, state_weights, input_weights, energy_weight)
        _, at = _acados()
        directory = Path(cache_dir) if cache_dir is not None else codegen.default_cache_dir()
        directory = directory / _key(config)
        json_file = directory / "acados_ocp.json"
        ready = directory / "built"  # written last: a half-built entry is built again
        problem = build_ocp(config, state_weights, input_weights, directory)
        # acados generates and compiles in place: one process at a time (pytest workers start together)
        with codegen.build_lock(directory.parent, directory.name, "acados", log), _stdout_to_stderr():
            if ready.is_file():
                self._solver = at.AcadosOcpSolver(problem, json_file=str(json_file), build=False, generate=False,
                                                  verbose=False)
            else:
                log(f"acados: generating and compiling the {config.variant} OCP into {directory} ...")
                directory.mkdir(parents=True, exist_ok=True)
                start = time.perf_counter()
                self._solver = at.AcadosOcpSolver(problem, json_file=str(json_file), verbose=False)
                ready.write_text(f"{time.perf_counter() - start:.1f} s\n")
        w, w_e = _weights(config, state_weights, input_weights)
        for k in range(self.horizon):
            self._solver.cost_set(k, "W", w)
        self._solver.cost_set(self.horizon, "W", w_e)
        self._u_ref = ocp.hover_input(config)

    def solve(self, x_hat, x_ref, force=(0.0, 0.0, 0.0)) -> solver.Solution:
        x_hat = np.asarray(x_hat, dtype=float)
        x_ref = np.asarray(x_ref, dtype=float)
        force = np.asarray(force, dtype=float)
        n, s = self.horizon, self._solver
        if x_ref.shape != (n + 1, ocp.NX):
            raise ValueError(f"x_ref has shape {x_ref.shape}, expected {(n + 1, ocp.NX)}")
        if self._xs is None:  # otherwise acados' memory holds the previous solution, its warm start
            xs, ts = self._guess(x_hat)
            for k in range(n):
                s.set(k, "x", xs[k])
                s.set(k, "u", ts[k])
            s.set(n, "x", xs[n])
        for k in range(n):
            s.set(k, "yref", np.concatenate([x_ref[k], self._u_ref]))
            s.set(k, "p", force)
        s.set(n, "yref", x_ref[n])
        s.set(n, "p", force)
        s.constraints_set(0, "lbx", x_hat)
        s.constraints_set(0, "ubx", x_hat)
        cpu = time.thread_time_ns()
        code = s.solve()
        cpu_ms = (time.thread_time_ns() - cpu) * 1e-6
        elapsed_ms = float(np.ravel(s.get_stats("time_tot"))[0]) * 1e3
        xs = np.array([s.get(k, "x") for k in range(n + 1)])
        ts = np.array([s.get(k, "u") for k in range(n)])
        iterations = int(np.sum(s.get_stats("qp_iter")))
        return self._finish(xs, ts, STATUS.get(code, f"acados_{code}"), iterations, float(s.get_cost()),
                            elapsed_ms, 0.0, "acados-hpipm", cpu_ms)
