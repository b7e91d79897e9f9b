"""The realistic world's physics (sitl/vehicle/aero.py, wind.py, battery.py): cross-checked against
RotorPy's Multirotor where RotorPy models the effect, against hand-computed values where it does not."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.signal

from autopilot.airframe import QUADX_1KG, REALISTIC
from sitl.vehicle import dynamics
from sitl.vehicle.aero import MotorSpread, ground_effect_gain
from sitl.vehicle.battery import Battery
from sitl.vehicle.dynamics import IDEAL_EFFECTS, REALISTIC_EFFECTS, Dynamics
from sitl.vehicle.wind import Wind, psd_u, psd_vw, scales

# RotorPy has no rotational drag (eq. 6) nor gyroscopic torque (eq. 5): zero for the cross-check.
AF = replace(QUADX_1KG, drag_rotational=(0.0, 0.0, 0.0), rotor_inertia_kg_m2=0.0)
# What RotorPy models: rotor drag, translational lift, flapping, its parasitic drag, motor lag.
ROTORPY_EFFECTS = replace(REALISTIC_EFFECTS, ground_effect=False, ground=False, rotor_limits=False)
PARAMS = replace(REALISTIC, flapping=2e-6)  # non-zero so that the flapping moment is checked too


def rotorpy_vehicle(airframe=AF, params=PARAMS):
    from rotorpy.vehicles.multirotor import Multirotor
    quad = {
        "mass": airframe.mass_kg, "Ixx": airframe.inertia_kg_m2[0], "Iyy": airframe.inertia_kg_m2[1],
        "Izz": airframe.inertia_kg_m2[2], "Ixy": 0.0, "Ixz": 0.0, "Iyz": 0.0,
        "num_rotors": 4, "rotor_pos": {f"r{i + 1}": np.array([x, y, 0.0]) for i, (x, y) in enumerate(airframe.rotor_xy)},
        "rotor_directions": airframe.rotor_spin, "rI": np.zeros(3),
        "c_Dx": airframe.drag_translational[0], "c_Dy": airframe.drag_translational[1],
        "c_Dz": airframe.drag_translational[2],
        "k_eta": airframe.k_thrust, "k_m": airframe.k_moment * airframe.k_thrust,
        "k_d": params.rotor_drag_xy, "k_z": params.rotor_drag_z, "k_h": params.translational_lift,
        "k_flap": params.flapping, "tau_m": airframe.motor_time_constant_s,
        "rotor_speed_min": airframe.rotor_speed_min_rad_s, "rotor_speed_max": airframe.rotor_speed_max_rad_s,
        "motor_noise_std": 0.0,
    }
    return Multirotor(quad, aero=True, enable_ground=False)


def random_state(rng):
    x = np.zeros(dynamics.STATE_SIZE)
    x[dynamics.POS] = rng.uniform(-5, 5, 3) + [0, 0, 10]
    x[dynamics.VEL] = rng.uniform(-6, 6, 3)
    q = rng.standard_normal(4)
    x[dynamics.QUAT] = q / np.linalg.norm(q)
    x[dynamics.OMEGA] = rng.uniform(-4, 4, 3)
    x[dynamics.ROTOR_SPEED] = rng.uniform(300, 1000, 4)
    return x


def test_truth_derivative_equals_rotorpy_multirotor():
    from rotorpy.vehicles.multirotor import Multirotor
    vehicle = rotorpy_vehicle()
    ours = Dynamics(AF, ROTORPY_EFFECTS, params=PARAMS)
    rng = np.random.default_rng(7)
    for _ in range(200):
        x = random_state(rng)
        wind = rng.uniform(-4, 4, 3)
        cmd = rng.uniform(0.2, 1.0, 4)
        mine = ours.derivative(x, cmd, wind=wind)
        state = {"x": x[0:3], "v": x[3:6], "q": np.r_[x[7:10], x[6]], "w": x[10:13], "wind": wind,
                 "rotor_speeds": x[13:17]}
        theirs = vehicle._s_dot_fn(0.0, Multirotor._pack_state(state), cmd * AF.rotor_speed_max_rad_s)
        theirs_ours_order = np.r_[theirs[0:6], theirs[9], theirs[6:9], theirs[10:13], theirs[16:20]]
        np.testing.assert_allclose(mine, theirs_ours_order, rtol=0, atol=1e-9)


def test_rotor_aero_terms_matter_in_the_cross_check():
    """The cross-check would fail if the rotor aerodynamics were off: they are not negligible."""
    rng = np.random.default_rng(3)
    x, cmd = random_state(rng), np.full(4, 0.7)
    on = Dynamics(AF, ROTORPY_EFFECTS, params=PARAMS).derivative(x, cmd)
    off = Dynamics(AF, replace(ROTORPY_EFFECTS, rotor_aero=False), params=PARAMS).derivative(x, cmd)
    assert np.abs(on - off)[3:6].max() > 0.1


def test_ideal_world_is_the_dynamics_of_before():
    """IDEAL_EFFECTS is Effects(): the derivative that the OCP's model cross-checks (test_model.py)."""
    assert IDEAL_EFFECTS == dynamics.Effects() and not IDEAL_EFFECTS.realistic
    ideal = dynamics.parameters(QUADX_1KG, IDEAL_EFFECTS, 0.0025)
    assert ideal[dynamics.PARAMETERS.index("aero")] == 0.0  # the ideal derivative, not aero.py's


def test_rotor_drag_at_hover_in_forward_flight_by_hand():
    """Level, rotors at hover speed, 3 m/s east, no rates: the rotor drag is -4 w k_d v = 0.999 N west."""
    af = QUADX_1KG
    w = af.hover_rotor_speed_rad_s
    x = dynamics.initial_state(af, (0, 0, 20))
    x[dynamics.VEL] = (3.0, 0.0, 0.0)
    x[dynamics.ROTOR_SPEED] = w
    eff = replace(REALISTIC_EFFECTS, drag=False, ground_effect=False)
    params = replace(REALISTIC, translational_lift=0.0)
    d = Dynamics(af, eff, params=params).derivative(x, np.full(4, w / af.rotor_speed_max_rad_s))
    assert d[3] == pytest.approx(-4 * w * REALISTIC.rotor_drag_xy * 3.0 / af.mass_kg, rel=1e-12)
    assert d[3] * af.mass_kg == pytest.approx(-0.9993, abs=1e-3)


def test_translational_lift_by_hand():
    af = QUADX_1KG
    w = af.hover_rotor_speed_rad_s
    x = dynamics.initial_state(af, (0, 0, 20))
    x[dynamics.VEL] = (0.0, 4.0, 0.0)
    x[dynamics.ROTOR_SPEED] = w
    params = replace(REALISTIC, rotor_drag_xy=0.0, rotor_drag_z=0.0)
    d = Dynamics(af, replace(REALISTIC_EFFECTS, drag=False, ground_effect=False), params=params).derivative(
        x, np.full(4, w / af.rotor_speed_max_rad_s))
    assert d[5] == pytest.approx(4 * REALISTIC.translational_lift * 16.0 / af.mass_kg, rel=1e-9)


def test_ground_effect_by_hand():
    """Cheeseman-Bennett at rest on the ground: rotors 0.1 m up, R = 0.1 m: 1 / (1 - 1/16) = 16/15."""
    assert ground_effect_gain(0.1, 0.1) == pytest.approx(16 / 15, rel=1e-12)
    assert ground_effect_gain(0.0, 0.1) == ground_effect_gain(0.05, 0.1) == pytest.approx(4 / 3)
    assert ground_effect_gain(1.0, 0.1) == pytest.approx(1.0, abs=1e-3)
    af = QUADX_1KG
    w = af.hover_rotor_speed_rad_s
    x = dynamics.initial_state(af, (0, 0, 0.3))
    x[dynamics.ROTOR_SPEED] = w
    eff = replace(IDEAL_EFFECTS, ground_effect=True, drag=False)
    d = Dynamics(af, eff).derivative(x, np.full(4, w / af.rotor_speed_max_rad_s))
    assert d[5] == pytest.approx(9.81 * (ground_effect_gain(0.4, 0.1) - 1.0), rel=1e-9)


def test_motor_spread_by_hand_and_seeded():
    af = QUADX_1KG
    spread = MotorSpread((1.02, 0.97, 1.0, 1.0), (1.1, 0.9, 1.0, 1.0))
    dyn = Dynamics(af, IDEAL_EFFECTS, spread=spread)
    x = dynamics.initial_state(af, (0, 0, 5))
    x[dynamics.ROTOR_SPEED] = 500.0
    d = dyn.derivative(x, np.full(4, 0.6))
    assert d[13] == pytest.approx(100.0 / (af.motor_time_constant_s * 1.1))
    assert d[14] == pytest.approx(100.0 / (af.motor_time_constant_s * 0.9))
    thrust = af.k_thrust * 500.0 ** 2 * (1.02 + 0.97 + 2.0)
    assert d[5] == pytest.approx(thrust / af.mass_kg - 9.81, rel=1e-9)
    a = MotorSpread.draw(np.random.default_rng(5))
    assert a == MotorSpread.draw(np.random.default_rng(5)) != MotorSpread.draw(np.random.default_rng(6))
    assert all(abs(s - 1) <= 3 * REALISTIC.thrust_spread for s in a.thrust_scale)


def test_battery_sags_and_caps_rotor_speed_by_hand():
    af = QUADX_1KG
    bat = Battery(af)
    w = [700.0] * 4
    p_shaft = af.k_moment * af.k_thrust * 4 * 700.0 ** 3
    cap = bat.step(w, 1.0)
    v = bat.voltage_v
    assert v == pytest.approx(16.8 - REALISTIC.battery_resistance_ohm * p_shaft / 0.75 / v, rel=1e-12)
    assert cap == pytest.approx(1000.0 * v / 16.8)
    charge_drawn = p_shaft / 0.75 / v  # A over one second
    assert bat.state_of_charge == pytest.approx(1 - charge_drawn / (5 * 3600))
    for _ in range(600):  # ten minutes at hover: a lower cap
        bat.step(w, 1.0)
    assert bat.rotor_speed_cap < cap - 50
    # the cap binds the truth's rotor speeds
    dyn = Dynamics(af, replace(IDEAL_EFFECTS, motor_lag=False))
    dyn.rotor_speed_cap = 800.0
    x = dyn.step(dynamics.initial_state(af, (0, 0, 10)), [1.0] * 4)
    assert x[dynamics.ROTOR_SPEED].tolist() == [800.0] * 4


def test_dryden_spectrum_matches_mil_f_8785c():
    """A long seeded sample's Welch spectrum, averaged over octave bands, within 10% of the form."""
    dt, V, h = 0.01, 8.0, 6.0
    wind = Wind((0, 0, 0), "moderate", np.random.default_rng(11), dt)
    x = np.array([wind.step(h, V) for _ in range(int(3 * 3600 / dt))])
    lu, lw, su, sw = scales(h, wind.w20)
    np.testing.assert_allclose(x.std(axis=0), [su, su, sw], rtol=0.1)
    for axis, form, length, sigma in ((0, psd_u, lu, su), (1, psd_vw, lu, su), (2, psd_vw, lw, sw)):
        f, p = scipy.signal.welch(x[:, axis], fs=1 / dt, nperseg=2 ** 14)
        omega, p_omega = 2 * np.pi * f, p / (2 * np.pi)  # one-sided per rad/s
        for lo in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2):
            band = (f >= lo) & (f < 2 * lo)
            ratio = p_omega[band].mean() / form(omega[band], sigma, length, V).mean()
            assert ratio == pytest.approx(1.0, abs=0.1), (axis, lo, ratio)


def test_turbulence_is_seeded_and_none_is_calm():
    a = [Wind((1, 0, 0), "light", np.random.default_rng(1)).step(2.0, 1.0) for _ in range(3)]
    b = [Wind((1, 0, 0), "light", np.random.default_rng(1)).step(2.0, 1.0) for _ in range(3)]
    assert a == b
    calm = Wind((2, 1, 0), "none")
    assert calm.step(2.0, 3.0) == (2.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="turbulence"):
        Wind((0, 0, 0), "gale")
