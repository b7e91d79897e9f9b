"""The shipped RTI solver against IPOPT on the same OCP description (ocp.py): repeated real-time
iterations from one state converge to the NLP's optimum, with and without active constraints."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from autopilot.control import codegen, ocp, solver

CONFIG = ocp.OcpConfig(variant="aero")


@pytest.fixture(scope="module")
def rti():
    return solver.load_solver(CONFIG, codegen.build_library(CONFIG))


@pytest.fixture(scope="module")
def ipopt():
    return solver.IpoptSolver(CONFIG, tol=1e-10)


def hover(z=2.0):
    x = np.zeros(ocp.NX)
    x[2], x[6] = z, 1.0
    return x


def converge(s, x, ref, force=np.zeros(3), ticks=30):
    s.reset()
    for _ in range(ticks):
        sol = s.solve(x, ref, force)
        assert sol.status == "ok", sol.status
    return sol


@pytest.mark.parametrize("case", ["step", "thrust_limits", "velocity_limit", "disturbance"])
def test_rti_converges_to_the_ipopt_optimum(rti, ipopt, case):
    x = hover()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    force = np.zeros(3)
    if case == "step":
        ref[:, 0] = 0.5
    elif case == "thrust_limits":
        ref[:, 2] = 6.0  # climb 4 m: the rotors saturate at the start (active set)
    elif case == "velocity_limit":
        x[3] = 4.8  # already fast; 6 m/s asked, 5 m/s allowed (a state box)
        ref[:, 0] = np.linspace(0, 6.0, CONFIG.horizon + 1)
        ref[:, 3] = 6.0
    else:
        force = np.array([0.5, 0.0, -1.0])
    a = converge(rti, x, ref, force)
    b = ipopt.solve(x, ref, force)
    assert b.status == "ok"
    mixer = CONFIG.airframe.mixer
    np.testing.assert_allclose(mixer @ a.thrusts, mixer @ b.thrusts, atol=2e-3 * np.abs(mixer @ b.thrusts).max() + 1e-4)
    np.testing.assert_allclose(a.states[:, :3], b.states[:, :3], atol=1e-3)
    assert a.cost == pytest.approx(b.cost, rel=1e-4)
    thrusts = a.thrusts
    assert thrusts.min() >= -1e-6 and thrusts.max() <= CONFIG.airframe.rotor_thrust_max_n + 1e-6
    if case == "thrust_limits":
        assert thrusts.max() == pytest.approx(CONFIG.airframe.rotor_thrust_max_n, abs=1e-6)
    if case == "velocity_limit":
        assert a.qp == "hpipm"  # state boxes are HPIPM's job
        assert np.abs(a.states[1:, 3]).max() <= CONFIG.velocity_max_m_s + 1e-6


def test_bench_solver_runs_and_prints_json():
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "bench", "solver", "--json", "--ticks", "30",
                          "--solvers", "hpipm-rti,ipopt", "--models", "aero"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    results = json.loads(out.stdout)["results"]
    assert [(r["solver"], r["model"], r["default"]) for r in results] == [
        ("hpipm-rti", "aero", True), ("ipopt", "aero", False)]
    for r in results:
        assert 0 < r["median_ms"] <= r["p99_ms"] <= r["max_ms"]
        assert np.isfinite(r["rmse_m"]) and r["failed_ticks"] == 0
