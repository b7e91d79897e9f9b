"""Code generation and its on-disk cache (autopilot/control/codegen.py), and solves through the
loaded solver. The "plain" OCP is built once per module (~7 s) into a private tmp cache; the
corrupt-entry test rebuilds once more, and the generic-build test builds an -O2 library (the only
other builds of it in this file; two processes build a one-line library together)."""

import ctypes
import json
import shutil
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from autopilot.airframe import Airframe
from autopilot.control import codegen, ocp, solver

CONFIG = ocp.OcpConfig(variant="plain")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("nmpc-cache")


@pytest.fixture(scope="module")
def library(cache_dir):
    logs = []
    lib = codegen.build_library(CONFIG, cache_dir=cache_dir, log=logs.append)
    assert lib.build_seconds is not None and lib.build_seconds > 0
    assert any("generating C" in line for line in logs)
    return lib


def hover_state():
    x = np.zeros(ocp.NX)
    x[2] = 5.0
    x[6] = 1.0
    return x


def test_entry_layout(library, cache_dir):
    entry = cache_dir / library.key
    assert library.path == entry / "nmpc.so"
    assert library.key == codegen.cache_key(CONFIG)
    assert sorted(p.name for p in entry.iterdir()) == ["manifest.json", "nmpc.so", "qp_stage.c", "rti_hpipm.c"]
    manifest = json.loads((entry / "manifest.json").read_text())
    assert manifest["key"] == library.key and manifest["solver"] == codegen.DEFAULT_SOLVER
    assert manifest["sha256"] == codegen._sha256(library.path)
    assert codegen._valid_entry(entry)
    assert not list(cache_dir.glob(".build-*"))  # the temporary build directory is gone


def test_library_loads_and_solves_hover(library):
    nmpc = solver.load_solver(CONFIG, library)
    x = hover_state()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    hover_u = [CONFIG.airframe.hover_thrust_n, 0.0, 0.0, 0.0]
    for _ in range(2):  # cold start, then warm start from the first solution
        sol = nmpc.solve(x, ref)
        assert sol.status == "ok"
        np.testing.assert_allclose(CONFIG.airframe.mixer @ sol.thrusts, hover_u, atol=1e-6)
        assert sol.states.shape == (CONFIG.horizon + 1, ocp.NX)
        np.testing.assert_allclose(sol.states, ref, atol=1e-6)
        assert np.isfinite(sol.cost) and sol.cost < 1e-6


def test_solve_off_reference_is_finite_and_climbs(library):
    nmpc = solver.load_solver(CONFIG, library)
    x = hover_state()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    ref[:, 2] += 1.0  # one metre above: the first input asks for more than hover thrust
    sol = nmpc.solve(x, ref)
    assert sol.status == "ok"
    thrusts = sol.thrusts
    assert np.all(np.isfinite(thrusts))
    assert thrusts.sum() > CONFIG.airframe.hover_thrust_n
    # within the per-rotor thrust limits (boxes on the rotor thrusts, U = M t)
    assert np.all(thrusts >= CONFIG.airframe.rotor_thrust_min_n - 1e-6)
    assert np.all(thrusts <= CONFIG.airframe.rotor_thrust_max_n + 1e-6)


def test_second_build_is_a_cache_hit(library, cache_dir):
    logs = []
    again = codegen.build_library(CONFIG, cache_dir=cache_dir, log=logs.append)
    assert again.build_seconds is None
    assert again.path == library.path and again.key == library.key
    assert logs == []  # nothing generated, nothing compiled


# A builder in its own process: generating takes a second, long enough for the other to arrive meanwhile.
BUILDER = """
import sys, time
from pathlib import Path
from autopilot.control import codegen
def generate(tmp):
    with open(sys.argv[2], "a") as f:
        f.write("generated\\n")
    time.sleep(1.0)
    (tmp / "tiny.c").write_text("int tiny(void) { return 7; }")
    return [str(tmp / "tiny.c")]
path, seconds = codegen.build_cached("tiny", "tiny", "a tiny library", generate, {}, Path(sys.argv[1]))
print(path, seconds is not None)
"""


def test_builders_starting_together_build_once_and_share_the_entry(tmp_path):
    cache, generated = tmp_path / "cache", tmp_path / "generated.txt"
    cmd = [sys.executable, "-c", BUILDER, str(cache), str(generated)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=120) + (p.returncode,) for p in procs]
    assert [code for _, _, code in results] == [0, 0], results
    assert generated.read_text() == "generated\n"  # one build, not one per process
    outputs = sorted(out.split() for out, _, _ in results)
    assert outputs == [[str(cache / "tiny" / "nmpc.so"), "False"], [str(cache / "tiny" / "nmpc.so"), "True"]]
    assert any("another process is building" in err for _, err, _ in results)
    assert codegen._valid_entry(cache / "tiny") and not list(cache.glob(".build-*"))


def test_corrupt_entries_are_invalid_and_rebuilt(library, cache_dir, tmp_path):
    other = tmp_path / "cache"
    entry = other / library.key
    shutil.copytree(cache_dir / library.key, entry)
    assert codegen._valid_entry(entry)  # an intact copy is valid

    lib_file, manifest = entry / "nmpc.so", entry / "manifest.json"
    good_lib, good_manifest = lib_file.read_bytes(), manifest.read_text()

    # a few bytes of the library overwritten
    with open(lib_file, "r+b") as f:
        f.seek(len(good_lib) // 2)
        f.write(b"\xde\xad\xbe\xef")
    assert not codegen._valid_entry(entry)
    lib_file.write_bytes(good_lib)
    assert codegen._valid_entry(entry)

    # truncated library (half-written)
    lib_file.write_bytes(good_lib[: len(good_lib) // 3])
    assert not codegen._valid_entry(entry)
    lib_file.write_bytes(good_lib)

    # manifest: unparsable, wrong hash, missing
    manifest.write_text(good_manifest[:-10])
    assert not codegen._valid_entry(entry)
    meta = json.loads(good_manifest)
    manifest.write_text(json.dumps(dict(meta, sha256="0" * 64)))
    assert not codegen._valid_entry(entry)
    manifest.unlink()
    assert not codegen._valid_entry(entry)
    manifest.write_text(good_manifest)

    # library missing
    lib_file.unlink()
    assert not codegen._valid_entry(entry)
    assert not codegen._valid_entry(other / "no-such-key")

    # The one extra build of this file: a corrupt entry is replaced, never loaded.
    lib_file.write_bytes(good_lib[:100])
    logs = []
    rebuilt = codegen.build_library(CONFIG, cache_dir=other, log=logs.append)
    assert any("corrupt" in line for line in logs)
    assert rebuilt.build_seconds is not None and rebuilt.path == lib_file
    assert codegen._valid_entry(entry)
    assert json.loads(manifest.read_text())["sha256"] == codegen._sha256(lib_file)
    # the original cache was not touched
    assert codegen._valid_entry(cache_dir / library.key)


def test_cache_key_stable_and_sensitive_to_the_config():
    key = codegen.cache_key(CONFIG)
    assert len(key) == 16 and int(key, 16) >= 0
    assert codegen.cache_key(CONFIG) == key
    assert codegen.cache_key(ocp.OcpConfig(variant="plain")) == key  # equal config, new object

    changed = [
        replace(CONFIG, horizon=CONFIG.horizon + 1),
        replace(CONFIG, variant="aero"),
        replace(CONFIG, dt=CONFIG.dt * 2),
        replace(CONFIG, rk4_substeps=2),
        replace(CONFIG, terminal_weight_scale=1.0),
        replace(CONFIG, airframe=Airframe(mass_kg=1.2)),
    ]
    keys = [codegen.cache_key(c) for c in changed]
    assert key not in keys
    assert len(set(keys)) == len(keys)


def test_cache_key_covers_the_cpu_compiled_for(monkeypatch):
    key = codegen.cache_key(CONFIG)
    assert codegen.native_target() and "native" not in codegen.native_target()  # resolved, not the word
    monkeypatch.setattr(codegen, "native_target", lambda: "-march=x86-64 -mno-avx2")
    assert codegen.cache_key(CONFIG) != key


def test_the_native_build_computes_what_a_generic_build_does(library, tmp_path, monkeypatch):
    """-march=native without fused multiply-adds: the constrained start (thrust and state boxes, the
    Riccati loop and HPIPM) flies bit for bit as with a generic -O2 library, so flight figures do not
    depend on the CPU."""
    from sitl.tools import bench

    monkeypatch.setattr(codegen, "CFLAGS", ("-O2", "-fPIC", "-shared"))
    generic = codegen.build_library(CONFIG, cache_dir=tmp_path, log=lambda *_: None)
    assert generic.key != library.key
    runs = [bench.fly("hpipm-rti", CONFIG.variant, 120, "constrained", make=solver.load_solver(CONFIG, lib))
            for lib in (library, generic)]
    assert set(runs[0]["qp"]) == {"riccati", "hpipm"}
    np.testing.assert_array_equal(runs[0]["error_m"], runs[1]["error_m"])


def test_cache_key_covers_the_c_solver(tmp_path, monkeypatch):
    key = codegen.cache_key(CONFIG)
    edited = tmp_path / codegen.RTI_SOURCE.name
    edited.write_text(codegen.RTI_SOURCE.read_text() + "\n/* edited */\n")
    monkeypatch.setattr(codegen, "RTI_SOURCE", edited)
    assert codegen.cache_key(CONFIG) != key


def test_library_reports_the_sizes_it_was_built_with(library):
    lib = solver._declare(ctypes.CDLL(str(library.path)))
    sizes = [ctypes.c_int() for _ in range(4)]
    lib.rti_dims(*(ctypes.byref(v) for v in sizes))
    assert [v.value for v in sizes] == [ocp.NX, ocp.NU, CONFIG.horizon, len(ocp.PATH_INDICES)]


# Fails the n-th allocation (malloc/calloc, from anywhere) of one rti_create, for every n until it
# succeeds: each failure must come back as NULL with ENOMEM and its reason, never a crash.
ALLOC_FAILURE_HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
void *__libc_malloc(size_t); void *__libc_calloc(size_t, size_t);
static int countdown = -1;
static int fail_now(void) { return countdown >= 0 && countdown-- == 0; }
void *malloc(size_t n) { return fail_now() ? NULL : __libc_malloc(n); }
void *calloc(size_t n, size_t m) { return fail_now() ? NULL : __libc_calloc(n, m); }
int rti_dims(int *nx, int *nu, int *n, int *nbx);
void *rti_create(const double *, const double *, const double *, const double *, double, double,
                 const double *, const double *, const int *, const double *, const double *, const double *,
                 const double *, int, int, double, int *, char *, int);
void rti_free(void *);
int main(void) {
    int nx, nu, n, nbx;
    rti_dims(&nx, &nu, &n, &nbx);
    double *z = __libc_calloc(nx * nx, sizeof(double));
    int *idx = __libc_calloc(nbx, sizeof(int));
    for (int k = 0; k < 100; k++) {
        int err;
        char msg[128];
        countdown = k;
        void *h = rti_create(z, z, z, z, 0.0, 0.0, z, z, idx, z, z, z, z, 6, 10, 1e-6, &err, msg, sizeof msg);
        countdown = -1;
        if (h) { rti_free(h); printf("created\n"); return 0; }
        printf("%d %s\n", err, msg);
    }
    return 1;
}
"""


def test_every_allocation_failure_is_reported(library, tmp_path):
    src = tmp_path / "harness.c"
    src.write_text(ALLOC_FAILURE_HARNESS)
    exe = tmp_path / "harness"
    subprocess.run([codegen.CC, str(src), str(library.path), f"-Wl,-rpath,{library.path.parent}", "-o", str(exe)],
                   check=True)
    lines = subprocess.run([str(exe)], capture_output=True, text=True, check=True, timeout=60).stdout.splitlines()
    assert lines[-1] == "created"
    failures = lines[:-1]
    assert len(failures) >= 5  # solver state, HPIPM's dimensions, QP and workspace, qp_stage's work arrays
    assert all(line.startswith("1 out of memory for ") for line in failures)
