"""Turn an OCP description into a compiled solver library, cached on disk by what it came from.

The solver is CasADi's sqpmethod run as a real-time iteration (one SQP step per control tick with a
Gauss-Newton Hessian, qrqp for the QP), wrapped in a function `nmpc_step` and generated to C with
all its dependencies, then compiled with the system C compiler into a shared library.

Cache layout: <cache>/<key>/{nmpc.c, nmpc.so, manifest.json}. The key is a hash of the OCP
description, the solver options, the CasADi version, the compiler flags and the source of the modules
that shape the generated code, so any change to those builds a new library. A build happens in a
temporary directory that is renamed into place only when complete, and the manifest records the
library's sha256: a half-written, stale or corrupt entry is rebuilt, never loaded.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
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
CC = os.environ.get("CC", "gcc")
CFLAGS = ("-O2", "-fPIC", "-shared")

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


def cache_key(config: ocp.OcpConfig) -> str:
    sources = "".join(inspect.getsource(mod) for mod in (model, ocp, sys.modules[__name__]))
    blob = json.dumps(
        {"ocp": config.describe(), "solver": SOLVER_OPTIONS, "casadi": ca.__version__,
         "cc": CC, "cflags": CFLAGS, "sources": hashlib.sha256(sources.encode()).hexdigest()},
        sort_keys=True, default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def solver_function(config: ocp.OcpConfig) -> ca.Function:
    """nmpc_step(w0, p, lam_x0, lam_g0) -> (w, cost, g, lam_x, lam_g): one RTI step of the OCP."""
    problem = ocp.build(config)
    nlp = {"x": problem.w, "p": problem.p, "f": problem.f, "g": problem.g}
    opts = dict(SOLVER_OPTIONS, hess_lag=problem.gauss_newton_hessian())
    solver = ca.nlpsol("rti", "sqpmethod", nlp, opts)
    w0 = ca.MX.sym("w0", problem.nw)
    p = ca.MX.sym("p", problem.np)
    lam_x0 = ca.MX.sym("lam_x0", problem.nw)
    lam_g0 = ca.MX.sym("lam_g0", problem.g.numel())
    sol = solver(x0=w0, p=p, lam_x0=lam_x0, lam_g0=lam_g0, lbg=problem.lbg, ubg=problem.ubg)
    return ca.Function(
        FUNCTION_NAME, [w0, p, lam_x0, lam_g0],
        [sol["x"], sol["f"], sol["g"], sol["lam_x"], sol["lam_g"]],
        ["w0", "p", "lam_x0", "lam_g0"], ["w", "cost", "g", "lam_x", "lam_g"],
    )


@dataclass(frozen=True)
class Library:
    path: Path
    key: str
    build_seconds: float | None  # None when it came from the cache

    def load(self) -> ca.Function:
        return ca.external(FUNCTION_NAME, str(self.path))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _valid_entry(entry: Path) -> bool:
    manifest, lib = entry / "manifest.json", entry / "nmpc.so"
    try:
        meta = json.loads(manifest.read_text())
        return lib.is_file() and meta.get("sha256") == _sha256(lib)
    except (OSError, ValueError):
        return False


def build_library(config: ocp.OcpConfig, cache_dir: Path | None = None, log=print) -> Library:
    """Return the compiled solver for `config`, generating and compiling it on first use."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = cache_key(config)
    entry = cache_dir / key
    if _valid_entry(entry):
        return Library(entry / "nmpc.so", key, None)
    if entry.exists():
        log(f"nmpc: cache entry {entry} is incomplete or corrupt; rebuilding")
        shutil.rmtree(entry, ignore_errors=True)

    cache_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=cache_dir, prefix=f".build-{key}-") as tmp:
        tmp = Path(tmp)
        log(f"nmpc: generating C for the {config.variant} OCP (N={config.horizon}) ...")
        fn = solver_function(config)
        cg = ca.CodeGenerator("nmpc.c", {"with_header": False})
        cg.add(fn)
        cg.generate(str(tmp) + os.sep)
        c_file = tmp / "nmpc.c"
        log(f"nmpc: compiling {c_file.stat().st_size / 1e3:.0f} kB of C with {CC} "
            f"(first build only; cached in {cache_dir}) ...")
        cmd = [CC, *CFLAGS, str(c_file), "-o", str(tmp / "nmpc.so"), "-lm"]
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise CodegenError(f"compiling the NMPC failed ({' '.join(cmd)}):\n{result.stderr[-2000:]}")
        seconds = time.perf_counter() - start
        manifest = {"key": key, "function": FUNCTION_NAME, "casadi": ca.__version__,
                    "ocp": config.describe(), "solver": SOLVER_OPTIONS, "cflags": CFLAGS,
                    "build_seconds": round(seconds, 2), "sha256": _sha256(tmp / "nmpc.so")}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, default=str))
        try:
            os.replace(tmp, entry)  # atomic: a concurrent builder that won leaves its entry intact
        except OSError:
            if not _valid_entry(entry):
                raise
        # TemporaryDirectory cleanup tolerates the directory having been renamed away.
        os.makedirs(tmp, exist_ok=True)
    log(f"nmpc: built {entry / 'nmpc.so'} in {seconds:.1f} s")
    return Library(entry / "nmpc.so", key, seconds)
