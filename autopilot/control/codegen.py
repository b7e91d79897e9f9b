"""Turn an OCP description into a compiled solver library, cached on disk by what it came from.

Two generated solvers, both one real-time iteration (RTI) per control tick with a Gauss-Newton
Hessian, warm-started from the previous solution:
- "hpipm-rti" (default): CasADi generates C for one shooting interval and its Jacobians
  (ocp.stage_function) and for the energy term's QP model (ocp.energy_function); rti_hpipm.c
  linearises all N intervals with them and solves the structured QP (Riccati active set, HPIPM's
  interior point as fallback, shipped with CasADi), as acados does. Its sizes are compiled in
  (rti_defines), the cost and bounds are numbers from ocp.qp_description passed at rti_create;
- "qrqp-rti": CasADi's sqpmethod with its qrqp QP solver, the whole solver generated to C.
(IPOPT, the paper's solver, cannot be generated; the benchmark runs it in-process.)

Cache layout: <cache>/<key>/{*.c, nmpc.so, manifest.json}. The key is a hash of the OCP
description, the solver kind and options, the CasADi version, the compiler flags, the CPU they
compile for (native_target) and the source of the modules that shape the generated code, so any
change to those builds a new library. A build happens in a temporary directory that is renamed into
place only when complete, and the manifest records the library's sha256: a half-written, stale or
corrupt entry is rebuilt, never loaded. Builders of one key take turns (build_lock): pytest workers or
campaign workers starting together build it once, the others load what the first built.
`build_cached` is that build step for any generated C (the EKF's, autopilot/estimation/ekf.py, and
the simulator's truth dynamics, sitl/vehicle/dynamics.py, too).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.metadata
import inspect
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from autopilot.control import model, ocp

FUNCTION_NAME = "nmpc_step"
LIB_NAME = "nmpc.so"
SOLVERS = ("hpipm-rti", "qrqp-rti")
DEFAULT_SOLVER = "hpipm-rti"
CC = os.environ.get("CC", "gcc")
# -march=native: the generated C and the Riccati sweeps vectorised for this CPU (a third off the
# solve's median and p99 on bench solver, measured); -ffp-contract=off: no fused multiply-adds, so
# the library computes bit for bit what a generic -O2 build does (flight figures stay the same on
# every machine). The cache key holds what -march=native resolves to (native_target).
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fPIC", "-shared")
RTI_SOURCE = Path(__file__).with_name("rti_hpipm.c")
CASADI_DIR = Path(ca.__file__).parent

# One SQP iteration per tick (RTI): the warm start from the previous tick is already close, and a
# fixed cost per tick matters more at 100 Hz than full convergence.
SOLVER_OPTIONS = {
    "max_iter": 1,
    "max_iter_ls": 0,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "error_on_fail": False,
    "qpsol": "qrqp",
    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                      "error_on_fail": False},
}


class CodegenError(RuntimeError):
    pass


def default_cache_dir() -> Path:
    env = os.environ.get("QUADPILOT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "quadpilot"


@functools.cache
def native_target() -> str:
    """What -march=native means to CC on this machine: the CPU model and instruction sets it resolves
    to (gcc's -m flags, clang's -target-cpu/-target-feature), so a cache shared by machines with
    different CPUs never hands one a library built for another."""
    cmd = [CC, "-march=native", "-###", "-x", "c", "-c", os.devnull, "-o", os.devnull]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30).stderr
    except (OSError, subprocess.SubprocessError) as exc:
        raise CodegenError(f"cannot run the C compiler {CC!r}: {exc}") from exc
    flags = []
    for line in out.splitlines():
        tokens = shlex.split(line) if "-march=" in line or "-target-cpu" in line else []
        for i, tok in enumerate(tokens):
            if tok.startswith("-m") and tok != "-main-file-name":
                flags.append(tok)
            elif tok in ("-target-cpu", "-target-feature") and i + 1 < len(tokens):
                flags.append(f"{tok}={tokens[i + 1]}")
    if not flags:
        raise CodegenError(f"{CC!r} did not say what -march=native means here ({' '.join(cmd)})")
    return " ".join(flags)


def content_key(description: dict, modules, extra_source: str = "") -> str:
    """A cache key: a hash of `description`, the CasADi version, the compiler, its flags and the CPU
    they compile for, and the source of `modules` (the code that shapes the generated C) plus
    `extra_source`."""
    sources = "".join(inspect.getsource(mod) for mod in modules) + extra_source
    blob = json.dumps({**description, "casadi": ca.__version__, "cc": CC, "cflags": CFLAGS, "target": native_target(),
                       "sources": hashlib.sha256(sources.encode()).hexdigest()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cache_key(config: ocp.OcpConfig, solver: str = DEFAULT_SOLVER) -> str:
    return content_key({"ocp": config.describe(), "solver": solver, "options": SOLVER_OPTIONS},
                       (model, ocp, sys.modules[__name__]), RTI_SOURCE.read_text())


def sqp_function(config: ocp.OcpConfig) -> ca.Function:
    """nmpc_step(w0, p, lbw, ubw) -> (w, cost, g): one sqpmethod/qrqp iteration of the OCP.

    Multipliers start at zero every tick: warm-started with the previous tick's, qrqp takes wrong
    active sets once the thrust limits engage and stalls for hundreds of ms (measured)."""
    problem = ocp.build(config)
    nlp = {"x": problem.w, "p": problem.p, "f": problem.f, "g": problem.g}
    opts = dict(SOLVER_OPTIONS, hess_lag=problem.gauss_newton_hessian())
    solver = ca.nlpsol("rti", "sqpmethod", nlp, opts)
    w0, p = ca.MX.sym("w0", problem.nw), ca.MX.sym("p", problem.np)
    lbw, ubw = ca.MX.sym("lbw", problem.nw), ca.MX.sym("ubw", problem.nw)
    sol = solver(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=0, ubg=0)
    return ca.Function(FUNCTION_NAME, [w0, p, lbw, ubw], [sol["x"], sol["f"], sol["g"]],
                       ["w0", "p", "lbw", "ubw"], ["w", "cost", "g"])


def rti_defines(config: ocp.OcpConfig) -> dict[str, int]:
    """The sizes and state layout rti_hpipm.c is compiled with (its arrays are fixed-size); it reports
    the sizes back through rti_dims() so a library is never driven with another config's sizes."""
    return {"QP_NX": ocp.NX, "QP_NU": ocp.NU, "QP_N": config.horizon, "QP_NBX_PATH": len(ocp.PATH_INDICES),
            "QP_QUAT": ocp.QUATERNION_START}


@dataclass(frozen=True)
class Library:
    path: Path
    key: str
    solver: str
    build_seconds: float | None  # None when it came from the cache


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _valid_entry(entry: Path, lib_name: str = LIB_NAME) -> bool:
    manifest, lib = entry / "manifest.json", entry / lib_name
    try:
        meta = json.loads(manifest.read_text())
        return lib.is_file() and meta.get("sha256") == _sha256(lib)
    except (OSError, ValueError):
        return False


def _generate(config: ocp.OcpConfig, solver: str, tmp: Path) -> list[str]:
    """Write the C sources for `solver` into tmp; return the compiler arguments that build them."""
    if solver == "hpipm-rti":
        cg = ca.CodeGenerator("qp_stage.c", {"with_header": False, "casadi_int": "long long int"})
        cg.add(ocp.stage_function(config))
        cg.add(ocp.energy_function())
        cg.generate(str(tmp) + os.sep)
        shutil.copy(RTI_SOURCE, tmp / RTI_SOURCE.name)
        dims = [f"-D{name}={value}" for name, value in rti_defines(config).items()]
        return [*dims, f"-I{CASADI_DIR / 'include'}", str(tmp / RTI_SOURCE.name), str(tmp / "qp_stage.c"),
                f"-L{CASADI_DIR}", "-lhpipm", "-lblasfeo", f"-Wl,-rpath,{CASADI_DIR}"]
    cg = ca.CodeGenerator("nmpc.c", {"with_header": False})
    cg.add(sqp_function(config))
    cg.generate(str(tmp) + os.sep)
    return [str(tmp / "nmpc.c")]


def _check_casadi() -> None:
    """comma-deps-acados (the bench extra) ships a slimmed casadi (no HPIPM, no IPOPT) into casadi's own
    folder: installed after the real one, it replaces it. Say so, and how to undo it, before a build
    fails on what is missing."""
    installed = importlib.metadata.version("casadi")
    if ca.__version__ != installed:
        raise CodegenError(f"the casadi in {Path(ca.__file__).parent} is {ca.__version__}, not the installed "
                           f"{installed}: comma-deps-acados (the bench extra) wrote its copy over it; restore it "
                           f"with `pip install --force-reinstall --no-deps casadi=={installed}`")


def progress(text: str) -> None:
    """A build's progress lines go to stderr: stdout is a command's result (`--json` ones included)."""
    print(text, file=sys.stderr, flush=True)


def build_library(config: ocp.OcpConfig, solver: str = DEFAULT_SOLVER, cache_dir: Path | None = None,
                  log=progress) -> Library:
    """Return the compiled solver for `config`, generating and compiling it on first use."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose from {SOLVERS}")
    key = cache_key(config, solver)
    path, seconds = build_cached(key, "nmpc", f"the {config.variant} OCP (N={config.horizon}, {solver})",
                                 lambda tmp: _generate(config, solver, tmp),
                                 {"solver": solver, "ocp": config.describe(), "options": SOLVER_OPTIONS},
                                 cache_dir, log)
    return Library(path, key, solver, seconds)


@contextlib.contextmanager
def build_lock(cache_dir: Path, key: str, tag: str, log=progress):
    """Held while this process builds cache entry `key`; another builder of it waits here (an flock on
    <cache>/.<key>.lock, dropped by the kernel if the holder dies), then finds the entry built."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    with open(cache_dir / f".{key}.lock", "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"{tag}: another process is building {cache_dir / key}; waiting for it ...")
            fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def build_cached(key: str, tag: str, what: str, generate, manifest: dict, cache_dir: Path | None = None,
                 log=progress, lib_name: str = LIB_NAME) -> tuple[Path, float | None]:
    """The library <cache>/<key>/<lib_name>, built on first use: generate(tmp) writes the C sources into
    tmp and returns the compiler arguments that build them. Returns its path and the build's seconds
    (None when it came from the cache). `tag` prefixes the progress lines, `what` names the code."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    entry = cache_dir / key
    if _valid_entry(entry, lib_name):
        return entry / lib_name, None
    with build_lock(cache_dir, key, tag, log):
        if _valid_entry(entry, lib_name):  # built by the process this one waited for
            return entry / lib_name, None
        if entry.exists():
            log(f"{tag}: cache entry {entry} is incomplete or corrupt; rebuilding")
            shutil.rmtree(entry, ignore_errors=True)

        _check_casadi()
        start = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=cache_dir, prefix=f".build-{key}-") as tmp:
            tmp = Path(tmp)
            log(f"{tag}: generating C for {what} ...")
            sources = generate(tmp)
            size = sum(f.stat().st_size for f in tmp.glob("*.c"))
            log(f"{tag}: compiling {size / 1e3:.0f} kB of C with {CC} (first build only; cached in {cache_dir}) ...")
            cmd = [CC, *CFLAGS, *sources, "-o", str(tmp / lib_name), "-lm"]
            result = subprocess.run(cmd, capture_output=True, text=True)
            if result.returncode != 0:
                raise CodegenError(f"compiling {what} failed ({' '.join(cmd)}):\n{result.stderr[-2000:]}")
            seconds = time.perf_counter() - start
            manifest = {"key": key, **manifest, "casadi": ca.__version__, "cflags": CFLAGS, "target": native_target(),
                        "build_seconds": round(seconds, 2), "sha256": _sha256(tmp / lib_name)}
            (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, default=str))
            os.replace(tmp, entry)  # atomic: whatever stops this process, never a half-written entry
            # TemporaryDirectory cleanup tolerates the directory having been renamed away.
            os.makedirs(tmp, exist_ok=True)
        log(f"{tag}: built {entry / lib_name} in {seconds:.1f} s")
        return entry / lib_name, seconds
