"""The acados row of `bench solver` solves our OCP: acados' SQP_RTI (sitl/tools/acados_rti.py) and the
shipped RTI reach the same solution, with the soft state boxes inactive and active, and both fly the
constrained start without a failed tick."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from autopilot.control import codegen, ocp, solver
from sitl.tools import acados_rti

CONFIG = ocp.OcpConfig(variant="aero")


@pytest.fixture(scope="module")
def acados():
    try:
        return acados_rti.AcadosRtiSolver(CONFIG)
    except acados_rti.AcadosUnavailable as exc:
        pytest.skip(f"the acados row cannot run here: {exc}")


@pytest.fixture(scope="module")
def ours():
    return solver.load_solver(CONFIG, codegen.build_library(CONFIG))


def hover():
    x = np.zeros(ocp.NX)
    x[2], x[6] = 2.0, 1.0
    return x


@pytest.mark.parametrize("case", ["step", "outside_velocity_box"])
def test_acados_and_ours_reach_the_same_solution(acados, ours, case):
    x = hover()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    if case == "step":
        ref[:, 0] = 0.5
    else:  # 6 m/s already, 5 m/s allowed: stage 1 cannot be inside, the slacks carry it
        x[3] = 6.0
        ref[:, 0] = np.linspace(0, 6.0, CONFIG.horizon + 1)
        ref[:, 3] = 6.0
    acados.reset()
    ours.reset()
    for _ in range(30):
        a, b = acados.solve(x, ref), ours.solve(x, ref)
        assert a.status == b.status == "ok", (a.status, b.status)
    np.testing.assert_allclose(a.states, b.states, atol=1e-3, rtol=0)
    np.testing.assert_allclose(a.thrusts, b.thrusts, atol=1e-3, rtol=0)
    assert a.cost == pytest.approx(b.cost, rel=1e-6)
    if case == "outside_velocity_box":
        assert b.qp == "riccati" and b.states[1, 3] > CONFIG.velocity_max_m_s + 0.5  # the box is violated, softly


def test_bench_solver_has_the_acados_row_and_no_failed_tick(acados):
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "bench", "solver", "--json", "--ticks", "210",
                          "--rounds", "2", "--solvers", "hpipm-rti,acados-rti", "--models", "aero"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)["results"]
    assert [(r["scenario"], r["solver"], r["rounds"]) for r in rows] == [
        ("helix", "hpipm-rti", 2), ("helix", "acados-rti", 2), ("constrained", "hpipm-rti", 2),
        ("constrained", "acados-rti", 2)]
    for r in rows:
        # the constrained start's state boxes were infeasible for ~26 ticks from 0.22 s on (min_step)
        assert r["failed_ticks"] == 0, r
        assert 0 < r["median_ms"] <= r["p99_ms"] <= r["max_ms"]
    ours_c, theirs_c = rows[2], rows[3]
    assert ours_c["rmse_m"] == pytest.approx(theirs_c["rmse_m"], abs=1e-4)  # one OCP, one closed loop
