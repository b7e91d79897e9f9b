"""The shipped RTI solver against IPOPT on the same OCP description (ocp.py): repeated real-time
iterations from one state converge to the NLP's optimum, with and without active constraints; the
numbers the C solver takes are ocp.py's; each solver instance is independent and checked against
its library."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from autopilot.control import codegen, ocp, solver

CONFIG = ocp.OcpConfig(variant="aero")


@pytest.fixture(scope="module")
def rti():
    return solver.load_solver(CONFIG, codegen.build_library(CONFIG))


@pytest.fixture(scope="module")
def rti_hpipm():
    """The same library with every QP sent to HPIPM (no Riccati sweep)."""
    return solver.HpipmRtiSolver(CONFIG, codegen.build_library(CONFIG), riccati_sweeps=0)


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
        assert a.qp == "riccati"  # the velocity box held in the active set
        assert np.abs(a.states[1:, 3]).max() <= CONFIG.velocity_max_m_s + 1e-6


@pytest.mark.parametrize("case", ["at_the_velocity_box", "past_the_velocity_box", "past_the_tilt_box"])
def test_state_boxes_on_the_riccati_path_reach_hpipms_solution(rti, rti_hpipm, case):
    """The active-set loop's path boxes (held at the bound or with the slack open) solve the same QP
    as HPIPM's interior point."""
    x = hover()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    if case == "past_the_tilt_box":
        ref[:, 1] = 3.0  # a 3 m step sideways: q_x a little past sin(tilt_max / 2)
    else:  # 5 m/s allowed, 6 m/s asked, 4.8 m/s now or 6 already (stage 1 cannot be inside then)
        x[3] = 4.8 if case == "at_the_velocity_box" else 6.0
        ref[:, 0] = np.linspace(0, 6.0, CONFIG.horizon + 1)
        ref[:, 3] = 6.0
    a, b = converge(rti, x, ref), converge(rti_hpipm, x, ref)
    assert (a.qp, b.qp) == ("riccati", "hpipm")
    np.testing.assert_allclose(a.states, b.states, atol=1e-4, rtol=0)
    np.testing.assert_allclose(a.thrusts, b.thrusts, atol=1e-4, rtol=0)
    assert a.cost == pytest.approx(b.cost, rel=1e-6)
    v_max, q_max = CONFIG.velocity_max_m_s, np.sin(np.radians(CONFIG.tilt_max_deg) / 2)
    if case == "at_the_velocity_box":
        assert a.states[1:, 3].max() == pytest.approx(v_max, abs=1e-6)
    elif case == "past_the_velocity_box":
        assert a.states[1, 3] > v_max + 0.5
    else:
        assert np.abs(a.states[1:, 7]).max() > q_max + 1e-3


def test_a_negative_sweep_limit_is_refused():
    with pytest.raises(RuntimeError, match="sweeps_max below 0"):
        solver.HpipmRtiSolver(CONFIG, codegen.build_library(CONFIG), riccati_sweeps=-1)


def test_bench_solver_runs_and_prints_json():
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "bench", "solver", "--json", "--ticks", "210",
                          "--solvers", "hpipm-rti", "--models", "aero"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    results = json.loads(out.stdout)["results"]
    assert [(r["scenario"], r["solver"], r["model"], r["default"]) for r in results] == [
        ("helix", "hpipm-rti", "aero", True), ("constrained", "hpipm-rti", "aero", True)]
    for r in results:
        assert 0 < r["median_ms"] <= r["p99_ms"] <= r["max_ms"]
        assert r["tick_median_ms"] > r["median_ms"] and r["python_overhead_ms"] > 0  # timed apart
        assert np.isfinite(r["rmse_m"])
    helix, constrained = results
    assert helix["failed_ticks"] == 0
    assert constrained["failed_ticks"] == 0  # soft state boxes: ~26 ticks ended in min_step before
    assert constrained["rmse_m"] < 0.2  # the 3 m start-up transient is not in the tracking figure
    # the state boxes active for the first 0.84 s settle in the Riccati loop: HPIPM takes the cold start
    # and a tick or two where the sets do not settle (all 84 of those ticks went to HPIPM before)
    assert helix["interior_point_ticks"] == 0 and 0 < constrained["interior_point_ticks"] <= 5


def step_problem():
    x = hover()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    ref[:, 0] = 0.5
    return x, ref


def test_two_solvers_keep_their_own_weights():
    library = codegen.build_library(CONFIG)
    x, ref = step_problem()
    a = solver.load_solver(CONFIG, library)
    alone = a.solve(x, ref)
    b = solver.load_solver(CONFIG, library, input_weights=(1.0, 20.0, 20.0, 20.0),
                           state_weights=np.array(ocp.DEFAULT_STATE_WEIGHTS) * 3)
    a.reset()
    again, other = a.solve(x, ref), b.solve(x, ref)
    np.testing.assert_allclose(again.thrusts, alone.thrusts, rtol=0, atol=1e-12)  # b's weights did not leak into a
    np.testing.assert_allclose(again.states, alone.states, rtol=0, atol=1e-12)
    assert np.abs(other.thrusts - alone.thrusts).max() > 1e-3


def test_library_built_for_another_horizon_is_refused():
    library = codegen.build_library(CONFIG)
    with pytest.raises(ValueError, match=f"horizon {CONFIG.horizon} in the library, 10 in the config"):
        solver.load_solver(replace(CONFIG, horizon=10), library)


def test_wrong_reference_size_is_refused(rti):
    x, ref = step_problem()
    with pytest.raises(ValueError, match="x_ref has shape"):
        rti.solve(x, ref[:-1])


def test_close_frees_the_solver():
    s = solver.load_solver(CONFIG, codegen.build_library(CONFIG))
    s.close()
    s.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        s.solve(*step_problem())


def test_create_failure_is_reported(monkeypatch):
    bad = dataclasses.replace(ocp.qp_description(CONFIG, ocp.DEFAULT_STATE_WEIGHTS, ocp.DEFAULT_INPUT_WEIGHTS),
                              path_indices=np.array([3, 4, 5, 7, ocp.NX]))
    monkeypatch.setattr(ocp, "qp_description", lambda *args: bad)
    with pytest.raises(RuntimeError, match="path box index outside the state"):
        solver.load_solver(CONFIG, codegen.build_library(CONFIG))


def test_qp_description_is_the_nlp_cost_and_boxes():
    """The numbers rti_hpipm.c gets describe the same OCP as ocp.build's formulas."""
    rng = np.random.default_rng(0)
    q, r = np.array(ocp.DEFAULT_STATE_WEIGHTS), np.array(ocp.DEFAULT_INPUT_WEIGHTS)
    qp = ocp.qp_description(CONFIG, q, r, energy_weight=0.3)
    m, u_ref = CONFIG.airframe.mixer, ocp.hover_input(CONFIG)
    for _ in range(5):
        t, e = rng.uniform(0, 8, ocp.NU), rng.normal(size=ocp.NX)
        eu = m @ t - u_ref
        assert 0.5 * t @ qp.R @ t + qp.r @ t + qp.c == pytest.approx(eu @ (r * eu), rel=1e-12)
        assert 0.5 * e @ qp.Q @ e == pytest.approx(e @ (q * e), rel=1e-12)
        assert 0.5 * e @ qp.Q_N @ e == pytest.approx(CONFIG.terminal_weight_scale * e @ (q * e), rel=1e-12)
    lbw, ubw = ocp.box_bounds(CONFIG, hover())
    stride = ocp.NX + ocp.NU
    np.testing.assert_array_equal(lbw[stride + qp.path_indices], qp.path_min)
    np.testing.assert_array_equal(ubw[stride + qp.path_indices], qp.path_max)
    np.testing.assert_array_equal(lbw[ocp.NX:stride], qp.t_min)
    np.testing.assert_array_equal(ubw[ocp.NX:stride], qp.t_max)
    assert qp.energy_a == ocp.energy_coefficient(CONFIG, 0.3)


def test_energy_model_is_the_energy_terms_expansion():
    """qp_energy's curvature and linear term are the second-order model of a t^1.5 about t (above
    the floor), by CasADi's own derivatives."""
    t, a = ca.SX.sym("t"), 0.7
    e = a * t ** 1.5
    derivatives = ca.Function("d", [t], [ca.jacobian(e, t), ca.hessian(e, t)[0]])
    thrusts = [0.01, 1.0, 3.0, 9.0]  # the first below the floor
    value, h, lin = (np.asarray(v).ravel() for v in ocp.energy_function()(thrusts, a))
    for i, ti in enumerate(thrusts):
        tb = max(ti, ocp.ENERGY_THRUST_FLOOR)
        assert value[i] == pytest.approx(a * tb ** 1.5 + (lin[i] + h[i] * tb) * (ti - tb) + 0.5 * h[i] * (ti - tb) ** 2,
                                         rel=1e-12)  # t^1.5 above the floor, its model below
        slope, curv = (float(v) for v in derivatives(tb))
        assert h[i] == pytest.approx(curv, rel=1e-12)
        assert lin[i] == pytest.approx(slope - h[i] * tb, rel=1e-12)


@pytest.mark.parametrize("energy_weight", [0.0, 0.1])
def test_ipopt_solves_a_descent_with_the_rotors_at_zero_thrust(energy_weight):
    # The energy term's t^1.5 has infinite curvature at t = 0: its exact Hessian was NaN there.
    x = hover(3.0)
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    ref[:, 2] = -2.0
    sol = solver.IpoptSolver(CONFIG, energy_weight=energy_weight).solve(x, ref)
    assert sol.status == "ok"
    assert np.all(sol.thrusts < 1e-3) and np.isfinite(sol.states).all()  # the rotors at their lower box


def test_energy_shape_is_t_to_the_1_5_above_the_floor_with_finite_curvature_below():
    t = ca.SX.sym("t")
    shape = ca.Function("s", [t], [ocp._energy_shape(t), ca.hessian(ocp._energy_shape(t), t)[0]])
    for value in (0.5, 2.45, 5.0):
        assert float(shape(value)[0]) == pytest.approx(value ** 1.5, rel=1e-12)
    assert np.isfinite(float(shape(0.0)[1]))
    assert abs(float(shape(0.0)[0])) < 0.13 * ocp.ENERGY_THRUST_FLOOR ** 1.5  # the model's -F^1.5/8 at 0


def test_rotor_bounds_active_on_the_riccati_path_reach_the_ipopt_optimum(rti, ipopt):
    x = hover()
    ref = np.tile(x, (CONFIG.horizon + 1, 1))
    ref[:, 2] = 3.0  # climb 1 m: the rotors at their upper box, no state box near
    a = converge(rti, x, ref)
    b = ipopt.solve(x, ref)
    assert a.qp == "riccati" and a.thrusts.max() == pytest.approx(CONFIG.airframe.rotor_thrust_max_n, abs=1e-6)
    np.testing.assert_allclose(a.states[:, :3], b.states[:, :3], atol=1e-3)
    np.testing.assert_allclose(a.thrusts, b.thrusts, atol=1e-2)


def test_the_divergence_guard_rejects_a_riccati_step_that_leaves_the_dynamics(rti, monkeypatch):
    # Spinning at 8 rad/s in yaw from the hover guess: the one Gauss-Newton step (Riccati, the rotors
    # at their boxes) leaves a defect |F(x_k, t_k) - x_{k+1}| of ~0.4; under a tolerance below that
    # the step is refused, as a divergent one would be.
    x = hover()
    x[12] = 8.0
    ref = np.tile(hover(), (CONFIG.horizon + 1, 1))
    rti.reset()
    sol = rti.solve(x, ref)
    assert sol.status == "ok" and sol.qp == "riccati"
    monkeypatch.setattr(solver, "GAP_TOLERANCE", 0.1)
    rti.reset()
    sol = rti.solve(x, ref)
    assert sol.status == "diverged" and sol.qp == "riccati"


@pytest.mark.parametrize("variant", ["aero", "plain", "aero with rotor drag"])
def test_disturbance_observer_predicts_with_thrust_step_bit_for_bit(variant):
    """The observer evaluates thrust_step as generated C: each tick's estimate is the one an ordinary
    call of the CasADi function gives, to the last bit (flights are compared bit for bit), for both
    model variants and the identified model's rotor drag (its square roots)."""
    from autopilot import controllers
    from autopilot.control.disturbance import DisturbanceObserver

    config = controllers.ocp_config("nmpc" if variant == "plain" else "nmpc-aero", None)
    if variant == "aero with rotor drag":
        config = replace(config, rotor_drag=(2e-4, 1e-4))
    observer, step = DisturbanceObserver(config, 0.01), ocp.thrust_step(config, dt=0.01)
    rng = np.random.default_rng(3)
    force = np.zeros(3)
    x = np.zeros(ocp.NX)
    x[6] = 1.0
    for _ in range(5):
        thrusts = 2.5 + rng.normal(0.0, 0.3, ocp.NU)
        observer.applied(x, thrusts)
        predicted = np.asarray(step(x, thrusts, force)).ravel()
        x = predicted + np.concatenate([np.zeros(3), rng.normal(0.0, 0.05, 3), np.zeros(ocp.NX - 6)])
        force = force + observer.gain * (observer.mass * (x[3:6] - predicted[3:6]) / observer.period)
        np.testing.assert_array_equal(observer.update(x), force)
    assert np.any(force != 0.0)


def test_disturbance_observer_limits_its_estimate_as_the_norm_says_bit_for_bit():
    """The observer leaves out the norm where every component is under half the limit: its estimates
    are still the vectorised step's with np.linalg.norm's limit, to the bit, for residual forces well
    inside, near (on one axis or all) and beyond the limit, and NaN."""
    from autopilot import controllers
    from autopilot.control.disturbance import DisturbanceObserver

    config = controllers.ocp_config("nmpc-aero", None)
    observer, step = DisturbanceObserver(config, 0.01), ocp.thrust_step(config, dt=0.01)
    rng = np.random.default_rng(11)
    per_velocity = observer.gain * observer.mass / observer.period  # N of estimate per m/s of residual
    x0, limited, inside = np.zeros(ocp.NX), 0, 0
    x0[6] = 1.0
    for k in range(400):
        x = x0
        observer.reset()  # each tick's estimate from zero: the residual alone says where it lands
        thrusts = 2.5 + rng.normal(0.0, 0.3, ocp.NU)
        observer.applied(x, thrusts)
        predicted = np.asarray(step(x, thrusts, np.zeros(3))).ravel()
        target = observer.limit * rng.uniform(0.0, 1.5) * (rng.random(3) < 0.8)
        residual = rng.choice([-1.0, 1.0], 3) * target / per_velocity
        if k % 41 == 20:
            residual[k % 3] = np.nan
        x = predicted + np.concatenate([np.zeros(3), residual, np.zeros(ocp.NX - 6)])
        force = observer.gain * (observer.mass * (x[3:6] - predicted[3:6]) / observer.period)
        norm = np.linalg.norm(force)
        if norm > observer.limit:
            force = force * (observer.limit / norm)
            limited += 1
        inside += bool(np.all(np.abs(force) < observer.limit / 2))
        got = observer.update(x)
        assert got.tobytes() == force.tobytes(), (k, got, force)
    assert limited >= 50 and inside >= 50, (limited, inside)  # both ways taken
