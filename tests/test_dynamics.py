"""Truth dynamics (sitl/vehicle/dynamics.py): equilibria, signs, ground contact, integration order."""

import math
from dataclasses import replace

import numpy as np
import pytest

from autopilot.airframe import GRAVITY, Airframe
from autopilot.geometry import quat_from_yaw, quat_to_rot, yaw_of
from sitl.vehicle.dynamics import (
    OMEGA, POS, QUAT, ROTOR_SPEED, STATE_SIZE, VEL, Dynamics, Effects, hover_motor_command,
    initial_state, linearised_omega_sum, rigid_body_derivative,
)

AF = Airframe()
HOVER = hover_motor_command(AF)
OFF = Effects(motor_lag=False, rotor_limits=False, ground=False, drag=False)


def run(dyn, x, cmd, seconds, **kw):
    for _ in range(int(round(seconds / dyn.dt))):
        x = dyn.step(x, np.asarray(cmd, dtype=float), **kw)
    return x


def airborne_at_hover(z=10.0, yaw=0.0):
    x = initial_state(AF, (1.0, -2.0, z), yaw)
    x[ROTOR_SPEED] = AF.hover_rotor_speed_rad_s
    return x


def test_initial_state_layout():
    x = initial_state(AF, (1.0, 2.0, 3.0), yaw=0.7)
    assert x.shape == (STATE_SIZE,) and x.dtype == np.float64
    np.testing.assert_array_equal(x[POS], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(x[VEL], 0.0)
    np.testing.assert_allclose(x[QUAT], quat_from_yaw(0.7))
    np.testing.assert_array_equal(x[OMEGA], 0.0)
    np.testing.assert_array_equal(x[ROTOR_SPEED], 0.0)


def test_step_does_not_mutate_input():
    dyn = Dynamics(AF)
    x = airborne_at_hover()
    x0 = x.copy()
    dyn.step(x, np.full(4, 0.9))
    np.testing.assert_array_equal(x, x0)


def test_advance_in_place_is_step_bit_for_bit():
    """advance() (the simulator's: the state stepped where it is) against step(), through a climb,
    a fall and a touchdown, with wind, an external force and the rotor speed cap lowered."""
    a, b = Dynamics(AF), Dynamics(AF)
    x = initial_state(AF, yaw=0.3)
    a.state[:] = x
    a.wind[:], a.f_ext[:] = (1.0, -0.5, 0.2), (0.3, 0.0, -0.1)
    a.rotor_speed_cap = b.rotor_speed_cap = 0.9 * AF.rotor_speed_max_rad_s
    for k in range(1200):
        cmd = np.full(4, 0.9 if k < 400 else 0.0) + 0.01 * np.arange(4)
        a.command[:] = cmd
        x = b.step(x, cmd, wind=(1.0, -0.5, 0.2), f_ext=(0.3, 0.0, -0.1))
        force = b.mean_specific_force.copy()
        a.advance()
        assert a.state.tobytes() == x.tobytes() and a.mean_specific_force.tobytes() == force.tobytes()
    assert x[2] == 0.0  # it came down


def test_hover_equilibrium_after_spin_up_with_drag():
    dyn = Dynamics(AF)  # all effects on
    # spin up on the ground first (rotors from rest), then hover in the air
    x = initial_state(AF)
    x = run(dyn, x, np.full(4, HOVER), 1.0)
    assert x[2] == 0.0  # thrust approaches weight from below: still on the ground
    np.testing.assert_allclose(x[ROTOR_SPEED], AF.hover_rotor_speed_rad_s, rtol=1e-9)
    # lift it in the air with rotors at hover speed; it must stay put
    x[2] = 5.0
    x = run(dyn, x, np.full(4, HOVER), 5.0)
    np.testing.assert_allclose(x[POS], [0.0, 0.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(x[VEL], 0.0, atol=1e-6)
    np.testing.assert_allclose(x[OMEGA], 0.0, atol=1e-9)
    np.testing.assert_allclose(dyn.specific_force_body(x), [0.0, 0.0, GRAVITY], atol=1e-6)


def test_below_hover_descends_above_hover_climbs():
    dyn = Dynamics(AF)
    lo = run(dyn, airborne_at_hover(), np.full(4, HOVER * 0.95), 1.0)
    hi = run(dyn, airborne_at_hover(), np.full(4, HOVER * 1.05), 1.0)
    assert lo[5] < -0.5 and hi[5] > 0.5


def test_free_fall_then_rests_exactly_on_ground_with_motors_off():
    dyn = Dynamics(AF)
    x = initial_state(AF, (3.0, 4.0, 2.0), yaw=1.0)
    x[VEL] = [1.0, -0.5, 0.0]
    x = run(dyn, x, np.zeros(4), 2.0)  # falls 2 m in ~0.64 s, then on the ground
    assert x[2] == 0.0
    for _ in range(int(10.0 / dyn.dt)):
        x = dyn.step(x, np.zeros(4))
        assert x[2] == 0.0
        assert np.all(x[VEL] == 0.0) and np.all(x[OMEGA] == 0.0)
    q = x[QUAT]
    assert abs(q[1]) < 1e-15 and abs(q[2]) < 1e-15  # level, yaw kept
    np.testing.assert_allclose(dyn.specific_force_body(x), [0.0, 0.0, GRAVITY], atol=1e-12)
    # resting on the ground from the start: exactly at rest, bit for bit
    x0 = initial_state(AF, (0.0, 0.0, 0.0), yaw=0.3)
    x = run(dyn, x0, np.zeros(4), 1.0)
    np.testing.assert_array_equal(x[:13], x0[:13])


def test_lift_off_with_full_throttle():
    dyn = Dynamics(AF)
    x = run(dyn, initial_state(AF), np.ones(4), 1.0)
    assert x[2] > 1.0 and x[5] > 1.0
    # thrust 4 kT wmax^2 = 20 N vs weight 9.81 N: about 10 m/s^2 net once spun up
    assert x[2] < 0.5 * (4 * AF.rotor_thrust_max_n / AF.mass_kg - GRAVITY) * 1.0**2


def test_free_fall_without_drag_and_thrust():
    dyn = Dynamics(AF, Effects(ground=False, drag=False))
    x = initial_state(AF, (0.0, 0.0, 100.0))
    t = 1.5
    x = run(dyn, x, np.zeros(4), t)
    np.testing.assert_allclose(x[5], -GRAVITY * t, rtol=1e-12)
    np.testing.assert_allclose(x[2], 100.0 - 0.5 * GRAVITY * t**2, rtol=1e-12)
    np.testing.assert_allclose(dyn.specific_force_body(x), 0.0, atol=1e-12)  # free fall reads 0


def test_yaw_torque_sense():
    """CW rotors (spin +1, PX4 motors 3 and 4) faster -> tau_z > 0 -> CCW yaw, positive in ENU/FLU."""
    assert np.all(AF.rotor_spin[[2, 3]] == 1.0)
    dyn = Dynamics(AF, Effects(ground=False))
    d = 0.02
    cmd = np.array([HOVER - d, HOVER - d, HOVER + d, HOVER + d])
    x = run(dyn, airborne_at_hover(), cmd, 0.5)
    assert x[12] > 0.1  # yaw rate about +z
    assert yaw_of(x[QUAT]) > 0.01
    assert abs(x[10]) < 1e-9 and abs(x[11]) < 1e-9  # pure yaw: no roll or pitch rate
    # and the mixer's tau_z for that thrust pattern is positive
    w = cmd * AF.rotor_speed_max_rad_s
    assert (AF.mixer @ (AF.k_thrust * w**2))[3] > 0


def test_pitch_torque_sign_rear_thrust_pitches_nose_down():
    dyn = Dynamics(AF, Effects(ground=False))
    d = 0.02
    cmd = np.array([HOVER - d, HOVER + d, HOVER - d, HOVER + d])  # rear: motors 2 and 4
    assert np.all(AF.rotor_xy[[1, 3], 0] < 0)
    x = run(dyn, airborne_at_hover(), cmd, 0.3)
    assert x[11] > 0.1  # pitch rate about +y (FLU)
    body_x_world = quat_to_rot(x[QUAT])[:, 0]
    assert body_x_world[2] < -0.01  # nose down
    # thrust tilts forward: the vehicle accelerates toward +x (east)
    x = run(dyn, x, np.full(4, HOVER), 0.5)
    assert x[3] > 0.05


def test_roll_torque_sign_left_thrust_rolls_right():
    """More thrust on the left rotors (y > 0: motors 2, 3) -> tau_x > 0 -> left up, right side down."""
    dyn = Dynamics(AF, Effects(ground=False))
    d = 0.02
    cmd = np.array([HOVER - d, HOVER + d, HOVER + d, HOVER - d])
    x = run(dyn, airborne_at_hover(), cmd, 0.3)
    assert x[10] > 0.1
    body_y_world = quat_to_rot(x[QUAT])[:, 1]
    assert body_y_world[2] > 0.01  # left side up


def test_quaternion_stays_unit_while_tumbling():
    dyn = Dynamics(AF, Effects(ground=False))
    x = airborne_at_hover(100.0)
    x[OMEGA] = [3.0, -2.0, 1.0]
    cmd = np.array([0.9, 0.5, 0.3, 0.7])
    for _ in range(3000):
        x = dyn.step(x, cmd)
        assert abs(np.linalg.norm(x[QUAT]) - 1.0) < 1e-14
    assert np.all(np.isfinite(x))


def _smooth_run(dt, T=1.0):
    dyn = Dynamics(AF, OFF, dt=dt)
    x = airborne_at_hover(50.0, yaw=0.4)
    x[VEL] = [1.0, -0.5, 0.3]
    x[OMEGA] = [0.8, -0.6, 0.5]
    cmd = np.array([0.72, 0.69, 0.73, 0.68])
    return run(dyn, x, cmd, T)


def test_rk4_fourth_order_convergence():
    ref = _smooth_run(0.0005)

    def err(x):
        return max(np.max(np.abs(x[:6] - ref[:6])), np.max(np.abs(x[QUAT] - ref[QUAT])),
                   np.max(np.abs(x[OMEGA] - ref[OMEGA])))

    e1, e2 = err(_smooth_run(0.02)), err(_smooth_run(0.01))
    assert e1 > 1e-9  # the manoeuvre is not trivially exact
    ratio = e1 / e2
    assert 11.0 < ratio < 22.0, ratio


def test_motor_lag_first_order_and_limits():
    dyn = Dynamics(AF, Effects(ground=False))
    x = airborne_at_hover(100.0)
    x[ROTOR_SPEED] = 0.0
    tau = AF.motor_time_constant_s
    x = run(dyn, x, np.full(4, 0.5), tau)
    np.testing.assert_allclose(x[ROTOR_SPEED], 500.0 * (1 - math.exp(-1)), rtol=1e-6)
    # commands beyond [0, 1] are clipped to the rotor range
    x = run(dyn, x, np.full(4, 1.7), 1.0)
    assert np.all(x[ROTOR_SPEED] <= AF.rotor_speed_max_rad_s)
    np.testing.assert_allclose(x[ROTOR_SPEED], AF.rotor_speed_max_rad_s, rtol=1e-9)
    x = run(dyn, x, np.full(4, -0.5), 1.0)
    assert np.all(x[ROTOR_SPEED] >= AF.rotor_speed_min_rad_s)
    # without lag the rotors follow the command at once
    nolag = Dynamics(AF, Effects(motor_lag=False, ground=False))
    x = nolag.step(airborne_at_hover(), np.array([0.1, 0.2, 0.3, 0.4]))
    np.testing.assert_allclose(x[ROTOR_SPEED], [100.0, 200.0, 300.0, 400.0])


@pytest.mark.parametrize("yaw", [0.0, 0.9])
def test_translational_drag_opposes_motion_including_negative_velocities(yaw):
    x = np.zeros(13)
    x[6:10] = quat_from_yaw(yaw)
    U = np.array([AF.hover_thrust_n, 0.0, 0.0, 0.0])
    for v in ([-3.0, -2.0, -1.0], [2.0, -4.0, 1.5], [0.0, 0.0, -5.0], [5.0, 0.0, 0.0]):
        x[VEL] = v
        dv = rigid_body_derivative(AF, x, U, drag=True)[VEL] - rigid_body_derivative(AF, x, U, drag=False)[VEL]
        v = np.asarray(v)
        assert np.dot(dv, v) < 0
        if yaw == 0.0:  # body axes = world axes: every component opposes its velocity
            assert np.all(np.sign(dv[v != 0]) == -np.sign(v[v != 0]))
            np.testing.assert_allclose(dv, -np.asarray(AF.drag_translational) * v * np.abs(v) / AF.mass_kg)
    # drag depends on the air-relative velocity: still air, wind from the west pushes east
    x[VEL] = 0.0
    dv = rigid_body_derivative(AF, x, U, drag=True, wind=(4.0, 0.0, 0.0))[VEL]
    assert dv[0] > 0 and np.dot(dv, [4.0, 0.0, 0.0]) > 0
    if yaw == 0.0:
        assert abs(dv[1]) < 1e-12
    # moving with the wind: no drag
    x[VEL] = [4.0, 0.0, 0.0]
    np.testing.assert_allclose(rigid_body_derivative(AF, x, U, wind=(4.0, 0.0, 0.0))[VEL], 0.0, atol=1e-12)


def test_rotational_drag_opposes_rates():
    x = np.zeros(13)
    x[6] = 1.0
    U = np.array([AF.hover_thrust_n, 0.0, 0.0, 0.0])
    for w in ([-2.0, 1.0, -3.0], [1.0, 1.0, 1.0]):
        x[OMEGA] = w
        dw = (rigid_body_derivative(AF, x, U, drag=True, omega_sum=0.0)[OMEGA]
              - rigid_body_derivative(AF, x, U, drag=False, omega_sum=0.0)[OMEGA])
        np.testing.assert_allclose(
            dw, -np.asarray(AF.drag_rotational) * np.abs(w) * np.asarray(w) / np.asarray(AF.inertia_kg_m2))


def test_rigid_body_derivative_against_independent_formulas():
    rng = np.random.default_rng(7)
    J = np.diag(AF.inertia_kg_m2)
    for _ in range(20):
        x = rng.normal(size=13)
        x[6:10] /= np.linalg.norm(x[6:10])
        U = rng.normal(size=4) * [5, 0.2, 0.2, 0.05] + [10, 0, 0, 0]
        wind, fext, om = rng.normal(size=3), rng.normal(size=3), rng.normal() * 100
        d = rigid_body_derivative(AF, x, U, drag=True, wind=wind, f_ext=fext, omega_sum=om)
        R = quat_to_rot(x[6:10])
        vb = R.T @ (x[3:6] - wind)
        Fd = -R @ (np.asarray(AF.drag_translational) * vb * np.abs(vb))
        acc = (R @ [0, 0, U[0]] + Fd + fext) / AF.mass_kg + [0, 0, -GRAVITY]
        w = x[10:13]
        h_rotors = -AF.rotor_inertia_kg_m2 * om * np.array([0, 0, 1.0])  # CW (spin +1) spins along -z
        tau = U[1:] - np.cross(w, J @ w) - np.asarray(AF.drag_rotational) * w * np.abs(w) - np.cross(w, h_rotors)
        qd = 0.5 * np.array([
            -x[7] * w[0] - x[8] * w[1] - x[9] * w[2],
            x[6] * w[0] + x[8] * w[2] - x[9] * w[1],
            x[6] * w[1] - x[7] * w[2] + x[9] * w[0],
            x[6] * w[2] + x[7] * w[1] - x[8] * w[0],
        ])
        np.testing.assert_allclose(d[0:3], x[3:6])
        np.testing.assert_allclose(d[3:6], acc, atol=1e-12)
        np.testing.assert_allclose(d[6:10], qd, atol=1e-12)
        np.testing.assert_allclose(d[10:13], np.linalg.solve(J, tau), atol=1e-10)


def test_gyroscopic_torque_sign_and_linearisation():
    x = np.zeros(13)
    x[6] = 1.0
    x[OMEGA] = [1.0, 0.0, 0.0]
    U = np.array([AF.hover_thrust_n, 0.0, 0.0, 0.0])
    om = 50.0  # CW rotors faster
    d = rigid_body_derivative(AF, x, U, drag=False, omega_sum=om)
    # tau_gyro = J_r [w_y, -w_x, 0] Omega
    np.testing.assert_allclose(d[11], -AF.rotor_inertia_kg_m2 * om / AF.inertia_kg_m2[1])
    # linearised Omega from tau_z: close to the exact sum for small differential speeds
    wh = AF.hover_rotor_speed_rad_s
    dw = 5.0
    w = wh + dw * AF.rotor_spin
    tau_z = (AF.mixer @ (AF.k_thrust * w**2))[3]
    exact = float(AF.rotor_spin @ w)
    assert linearised_omega_sum(AF, tau_z) == pytest.approx(exact, rel=1e-9)  # exact: sum spin = 0
    d_default = rigid_body_derivative(AF, x, np.array([U[0], 0, 0, tau_z]), drag=False)
    d_exact = rigid_body_derivative(AF, x, np.array([U[0], 0, 0, tau_z]), drag=False, omega_sum=exact)
    np.testing.assert_allclose(d_default, d_exact, atol=1e-12)
    # in the simulator both modes agree for a yaw manoeuvre without lag
    cmd = np.array([HOVER - 0.01, HOVER - 0.01, HOVER + 0.01, HOVER + 0.01])
    x17 = airborne_at_hover()
    x17[OMEGA] = [0.5, 0.2, 0.0]
    a = run(Dynamics(AF, Effects(motor_lag=False, ground=False)), x17, cmd, 0.2)
    b = run(Dynamics(AF, Effects(motor_lag=False, ground=False, gyro_rotor_speeds="linearised")), x17, cmd, 0.2)
    no_gyro = run(Dynamics(replace(AF, rotor_inertia_kg_m2=0.0), Effects(motor_lag=False, ground=False)),
                  x17, cmd, 0.2)
    gap = np.max(np.abs(a[OMEGA] - b[OMEGA]))
    assert gap < 1e-6
    assert np.max(np.abs(a[OMEGA] - no_gyro[OMEGA])) > 1000 * gap  # the gyro term is not negligible


def test_bad_effects_rejected():
    with pytest.raises(ValueError):
        Effects(gyro_rotor_speeds="exact")


def test_external_force_hook():
    dyn = Dynamics(AF, Effects(ground=False, drag=False))
    x = run(dyn, airborne_at_hover(), np.full(4, HOVER), 1.0, f_ext=(2.0, 0.0, 0.0))
    np.testing.assert_allclose(x[3], 2.0 / AF.mass_kg * 1.0, rtol=1e-9)
    np.testing.assert_allclose(
        dyn.specific_force_body(x, f_ext=(2.0, 0.0, 0.0)), [2.0 / AF.mass_kg, 0.0, GRAVITY], atol=1e-9)
