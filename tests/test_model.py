"""The autopilot's CasADi model (autopilot/control/model.py) against the simulator's independent
numpy truth dynamics (sitl/vehicle/dynamics.py): derivatives, one RK4 step, hover equilibrium, signs.

Cross-check pairings:
- "plain" (rigid body, eqs. 1 and 3) vs the simulator with drag, motor lag, rotor limits and ground
  off. The simulator has no switch for the gyroscopic torque (eq. 5), so the truth side runs an
  airframe with zero rotor inertia (the plain model does not use J_r at all); rigid_body_derivative
  with omega_sum=0 is checked as well.
- "aero" (eqs. 4, 5, 6 with the section 2.1 linearisation) vs the simulator with drag on and
  gyro_rotor_speeds="linearised".
The simulator is driven by normalised motor commands, derived from U through the exact inversion of
eq. 2: F_i = M^-1 U, w_i = sqrt(F_i / kT), cmd_i = w_i / w_max.
"""

from dataclasses import replace

import numpy as np
import pytest

from autopilot.airframe import GRAVITY, Airframe
from autopilot.control import model
from sitl.vehicle.dynamics import (
    OMEGA, QUAT, ROTOR_SPEED, STATE_SIZE, Dynamics, Effects, hover_motor_command,
    rigid_body_derivative,
)

AF = Airframe()
AF_NO_ROTOR_INERTIA = replace(AF, rotor_inertia_kg_m2=0.0)
N_SAMPLES = 250
TOL = dict(rtol=1e-9, atol=1e-9)
DT = 0.002

PLAIN_EFFECTS = Effects(motor_lag=False, rotor_limits=False, ground=False, drag=False)
AERO_EFFECTS = Effects(motor_lag=False, rotor_limits=False, ground=False, drag=True,
                       gyro_rotor_speeds="linearised")


# -- helpers ------------------------------------------------------------------------------------
def random_state(rng) -> np.ndarray:
    """13-state: position anywhere, unit quaternion, |v_i| <= 5 m/s, |omega_i| <= 3 rad/s."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return np.concatenate([rng.uniform(-50, 50, 3), rng.uniform(-5, 5, 3), q, rng.uniform(-3, 3, 3)])


def random_input(rng, airframe=AF) -> np.ndarray:
    """U = M @ [F_1..F_4] with every rotor thrust inside [F_min, F_max]."""
    f = rng.uniform(airframe.rotor_thrust_min_n, airframe.rotor_thrust_max_n, 4)
    return airframe.mixer @ f


def motor_command(airframe: Airframe, u) -> np.ndarray:
    """Exact inversion of eq. 2, then rotor speed -> normalised command."""
    thrusts = np.linalg.solve(airframe.mixer, np.asarray(u, dtype=float))
    assert np.all(thrusts >= -1e-12), "test input outside the rotor thrust range"
    return np.sqrt(np.maximum(thrusts, 0.0) / airframe.k_thrust) / airframe.rotor_speed_max_rad_s


def as17(x13, rotor_speeds=0.0) -> np.ndarray:
    x = np.zeros(STATE_SIZE)
    x[:13] = x13
    x[ROTOR_SPEED] = rotor_speeds
    return x


def hover_state(position=(1.0, -2.0, 10.0), yaw=0.0) -> np.ndarray:
    x = np.zeros(13)
    x[0:3] = position
    x[6], x[9] = np.cos(yaw / 2), np.sin(yaw / 2)
    return x


def casadi_eval(fn, x, u) -> np.ndarray:
    return np.asarray(fn(x, u)).ravel()


def samples(seed):
    rng = np.random.default_rng(seed)
    return [(random_state(rng), random_input(rng)) for _ in range(N_SAMPLES)]


@pytest.fixture(scope="module")
def f_plain():
    return model.continuous_dynamics(AF, "plain")


@pytest.fixture(scope="module")
def f_aero():
    return model.continuous_dynamics(AF, "aero")


# -- derivative cross-checks ----------------------------------------------------------------------
def test_plain_matches_simulator_derivative(f_plain):
    dyn = Dynamics(AF_NO_ROTOR_INERTIA, PLAIN_EFFECTS)
    for x, u in samples(1):
        truth = dyn.derivative(as17(x), motor_command(AF, u))
        np.testing.assert_allclose(casadi_eval(f_plain, x, u), truth[:13], **TOL)
        np.testing.assert_array_equal(truth[ROTOR_SPEED], 0.0)  # no lag: rotors follow at once


def test_plain_matches_rigid_body_derivative_without_gyro(f_plain):
    for x, u in samples(2):
        truth = rigid_body_derivative(AF, x, u, drag=False, omega_sum=0.0)
        np.testing.assert_allclose(casadi_eval(f_plain, x, u), truth, **TOL)


def test_plain_differs_from_simulator_by_exactly_the_linearised_gyro_term(f_plain):
    """With the real J_r the only plain-vs-truth difference is eq. 5 (so nothing else is missing)."""
    dyn = Dynamics(AF, replace(PLAIN_EFFECTS, gyro_rotor_speeds="linearised"))
    inertia = np.array(AF.inertia_kg_m2)
    lin_gain = 1.0 / (2 * AF.k_moment * AF.k_thrust * AF.hover_rotor_speed_rad_s)
    for x, u in samples(3)[:50]:
        truth = dyn.derivative(as17(x), motor_command(AF, u))[:13]
        w = x[10:13]
        gyro = AF.rotor_inertia_kg_m2 * np.array([w[1], -w[0], 0.0]) * (u[3] * lin_gain) / inertia
        expected = casadi_eval(f_plain, x, u)
        expected[10:13] += gyro
        np.testing.assert_allclose(truth, expected, **TOL)


def test_aero_matches_simulator_derivative(f_aero):
    dyn = Dynamics(AF, AERO_EFFECTS)
    for x, u in samples(4):
        # Rotor-speed states are overwritten by the command when motor lag is off: give junk.
        truth = dyn.derivative(as17(x, rotor_speeds=123.0), motor_command(AF, u))
        np.testing.assert_allclose(casadi_eval(f_aero, x, u), truth[:13], **TOL)


def test_aero_matches_rigid_body_derivative_linearised(f_aero):
    for x, u in samples(5):
        truth = rigid_body_derivative(AF, x, u, drag=True)  # omega_sum None: the 2.1 linearisation
        np.testing.assert_allclose(casadi_eval(f_aero, x, u), truth, **TOL)


def test_aero_effects_are_not_negligible(f_plain, f_aero):
    """Guard against the aero cross-check passing trivially (terms too small to see at 1e-9)."""
    rng = np.random.default_rng(6)
    diffs = [np.max(np.abs(casadi_eval(f_aero, x, u) - casadi_eval(f_plain, x, u)))
             for x, u in ((random_state(rng), random_input(rng)) for _ in range(20))]
    assert min(diffs) > 1e-4


def test_unknown_variant_rejected():
    with pytest.raises(ValueError):
        model.continuous_dynamics(AF, "exact")


# -- one RK4 step -------------------------------------------------------------------------------
def numpy_rk4(deriv, x, h):
    k1 = deriv(x)
    k2 = deriv(x + h / 2 * k1)
    k3 = deriv(x + h / 2 * k2)
    k4 = deriv(x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@pytest.mark.parametrize("variant, airframe, effects", [
    ("plain", AF_NO_ROTOR_INERTIA, PLAIN_EFFECTS),
    ("aero", AF, AERO_EFFECTS),
])
def test_rk4_step_matches_numpy_rk4_of_simulator(variant, airframe, effects):
    step = model.rk4_step(AF, variant, DT)
    dyn = Dynamics(airframe, effects, dt=DT)
    rng = np.random.default_rng(7)
    for _ in range(50):
        x, u = random_state(rng), random_input(rng)
        cmd = motor_command(AF, u)
        truth = numpy_rk4(lambda s: dyn.derivative(as17(s), cmd)[:13], x, DT)
        np.testing.assert_allclose(casadi_eval(step, x, u), truth, **TOL)
        # The simulator's own step renormalises q afterwards; over 2 ms RK4 keeps |q| = 1 far
        # better than 1e-9, so its step agrees too.
        np.testing.assert_allclose(dyn.step(as17(x), cmd)[:13], truth, **TOL)


def test_rk4_substeps_converge_to_single_step():
    x, u = hover_state(), np.array([AF.hover_thrust_n * 1.1, 0.05, -0.03, 0.01])
    one = casadi_eval(model.rk4_step(AF, "aero", DT), x, u)
    four = casadi_eval(model.rk4_step(AF, "aero", DT, substeps=4), x, u)
    np.testing.assert_allclose(one, four, rtol=0, atol=1e-10)


# -- equilibrium and signs -------------------------------------------------------------------------
@pytest.mark.parametrize("variant", model.VARIANTS)
@pytest.mark.parametrize("yaw", [0.0, 1.2, -2.5])
def test_hover_is_an_equilibrium_of_the_model(variant, yaw):
    f = model.continuous_dynamics(AF, variant)
    u = np.array([AF.mass_kg * GRAVITY, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(casadi_eval(f, hover_state(yaw=yaw), u), 0.0, atol=1e-12)


def test_hover_is_an_equilibrium_of_the_simulator_with_all_effects():
    dyn = Dynamics(AF)  # lag, limits, drag, actual gyro speeds
    x = as17(hover_state(yaw=0.4), rotor_speeds=AF.hover_rotor_speed_rad_s)
    d = dyn.derivative(x, np.full(4, hover_motor_command(AF)))
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    # ... and the hover command is what the exact mixer inversion gives for U = [m g, 0, 0, 0]
    np.testing.assert_allclose(motor_command(AF, [AF.hover_thrust_n, 0, 0, 0]),
                               hover_motor_command(AF), rtol=1e-12)


def test_more_thrust_on_rear_rotors_pitches_nose_down():
    """Rotors 2 (rear-left) and 4 (rear-right) at +d, 1 and 3 (front) at -d: tau_y > 0, nose down."""
    h, d = AF.hover_thrust_n / 4, 0.2
    u = AF.mixer @ np.array([h - d, h + d, h - d, h + d])
    np.testing.assert_allclose(u, [AF.hover_thrust_n, 0.0, 4 * AF.rotor_offset_m * d, 0.0], atol=1e-12)
    assert u[2] > 0

    x0 = hover_state()
    for variant in model.VARIANTS:
        xd = casadi_eval(model.continuous_dynamics(AF, variant), x0, u)
        assert xd[11] > 0 and abs(xd[10]) < 1e-12 and abs(xd[12]) < 1e-12  # pitch acceleration only

    # Fly 0.2 s on both the model and the simulator: the body x axis dips below the horizon, the
    # tilted thrust accelerates the vehicle forward (+x world, as yaw = 0 points body x east).
    step = model.rk4_step(AF, "aero", DT)
    dyn = Dynamics(AF, replace(AERO_EFFECTS, ground=True))
    xm, xs = x0.copy(), as17(x0)
    cmd = motor_command(AF, u)
    for _ in range(100):
        xm = casadi_eval(step, xm, u)
        xs = dyn.step(xs, cmd)
    for x in (xm, xs[:13]):
        qw, qx, qy, qz = x[6:10]
        body_x_world_z = 2 * (qx * qz - qw * qy)  # R[2, 0]
        assert body_x_world_z < -0.05
        assert x[OMEGA][1] > 0 and x[3] > 0
    np.testing.assert_allclose(xm, xs[:13], rtol=0, atol=1e-9)  # and they agree along the way
    assert np.isclose(np.linalg.norm(xs[QUAT]), 1.0)
