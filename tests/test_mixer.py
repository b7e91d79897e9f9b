"""Mixer (autopilot/mixer.py): rotor thrusts to speeds and commands, saturation per rotor, idle, and the
rotor power of eq. 8."""

from dataclasses import replace

import numpy as np
import pytest

from autopilot.airframe import Airframe
from autopilot.mixer import Mixer

AF = Airframe()
MIXER = Mixer(AF)
W_MAX = AF.rotor_speed_max_rad_s
F_MAX = AF.rotor_thrust_max_n  # 5e-6 * 1000^2 = 5 N per rotor


def random_thrusts_inside_limits(seed, n=300, margin=1e-6):
    rng = np.random.default_rng(seed)
    return rng.uniform(AF.rotor_thrust_min_n + margin, F_MAX - margin, size=(n, 4))


def test_round_trip_inside_limits():
    for f in random_thrusts_inside_limits(1):
        mix = MIXER.mix(f)
        assert not mix.saturated.any()
        np.testing.assert_allclose(mix.rotor_speed_rad_s, np.sqrt(f / AF.k_thrust), rtol=1e-9)
        np.testing.assert_allclose(mix.rotor_thrust_n, f, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(mix.motor_commands, mix.rotor_speed_rad_s / W_MAX, rtol=1e-15)
        assert np.all((mix.motor_commands >= 0) & (mix.motor_commands <= 1))


def test_round_trip_from_speeds():
    rng = np.random.default_rng(2)
    for w in rng.uniform(0.0, W_MAX, size=(100, 4)):
        mix = MIXER.mix(AF.rotor_thrust_n(w))
        assert not mix.saturated.any()
        np.testing.assert_allclose(mix.rotor_speed_rad_s, w, rtol=1e-9, atol=1e-9)


def test_mixer_rows_follow_the_airframe_conventions():
    """U = [F, tau_x, tau_y, tau_z]: one rotor at a time, PX4 quad-X order and spins."""
    l, km, f = AF.rotor_offset_m, AF.k_moment, 1.0
    expected = {
        0: [f, -l * f, -l * f, -km * f],  # front-right, CCW
        1: [f, l * f, l * f, -km * f],  # rear-left, CCW
        2: [f, l * f, -l * f, km * f],  # front-left, CW
        3: [f, -l * f, l * f, km * f],  # rear-right, CW
    }
    for i, u in expected.items():
        thrusts = np.zeros(4)
        thrusts[i] = f
        np.testing.assert_allclose(AF.mixer @ thrusts, u, atol=1e-15)


def test_collective_beyond_limits_saturates_and_clips():
    mix = MIXER.mix(np.full(4, F_MAX * 1.3))
    assert mix.saturated.all()
    np.testing.assert_array_equal(mix.rotor_speed_rad_s, W_MAX)
    np.testing.assert_array_equal(mix.motor_commands, 1.0)
    np.testing.assert_allclose(mix.rotor_thrust_n, F_MAX, rtol=1e-15)


def test_one_rotor_beyond_limit_clips_only_that_rotor():
    mix = MIXER.mix(np.array([2.0, 2.0, 2.0, F_MAX * 1.5]))
    np.testing.assert_array_equal(mix.saturated, [False, False, False, True])
    assert mix.rotor_speed_rad_s[3] == W_MAX
    np.testing.assert_allclose(mix.rotor_speed_rad_s[:3], np.sqrt(2.0 / AF.k_thrust), rtol=1e-9)


def test_negative_thrust_request_clipped_to_zero_and_flagged():
    # Big roll torque at low collective asks rotors 1 and 4 for -0.5 N.
    mix = MIXER.mix(np.array([-0.5, 1.5, 1.5, -0.5]))
    np.testing.assert_array_equal(mix.saturated, [True, False, False, True])
    np.testing.assert_array_equal(mix.rotor_speed_rad_s[[0, 3]], 0.0)
    np.testing.assert_allclose(mix.rotor_speed_rad_s[[1, 2]], np.sqrt(1.5 / AF.k_thrust), rtol=1e-9)
    mix = MIXER.mix(np.full(4, -0.25))  # a negative collective: every rotor at zero, flagged
    assert mix.saturated.all()
    np.testing.assert_array_equal(mix.rotor_speed_rad_s, 0.0)


def test_zero_thrust_is_not_saturation():
    mix = MIXER.mix(np.zeros(4))
    assert not mix.saturated.any()
    np.testing.assert_array_equal(mix.rotor_speed_rad_s, 0.0)


def test_minimum_rotor_speed_clips_and_flags():
    af = replace(AF, rotor_speed_min_rad_s=200.0)
    mixer = Mixer(af)
    mix = mixer.mix(af.rotor_thrust_n(np.full(4, 100.0)))
    assert mix.saturated.all()
    np.testing.assert_allclose(mix.rotor_speed_rad_s, 200.0)
    mix = mixer.mix(af.rotor_thrust_n(np.full(4, 500.0)))
    assert not mix.saturated.any()
    np.testing.assert_allclose(mix.rotor_speed_rad_s, 500.0, rtol=1e-9)


def test_idle_when_armed_stopped_when_not():
    idle = MIXER.idle(armed=True)
    np.testing.assert_allclose(idle.motor_commands, 0.1)
    np.testing.assert_allclose(idle.rotor_thrust_n, AF.k_thrust * (0.1 * W_MAX) ** 2)
    assert not idle.saturated.any()
    np.testing.assert_array_equal(MIXER.idle(armed=False).motor_commands, 0.0)


def test_hover_speeds_and_power_by_hand():
    # m g = 1 kg * 9.81 = 9.81 N, 2.4525 N per rotor, w_h = sqrt(2.4525 / 5e-6) = sqrt(490500)
    w_h = 700.3570517957252
    assert AF.hover_rotor_speed_rad_s == pytest.approx(w_h, rel=1e-12)
    mix = MIXER.mix(np.full(4, 9.81 / 4))
    speeds = mix.rotor_speed_rad_s
    assert not mix.saturated.any()
    np.testing.assert_allclose(speeds, w_h, rtol=1e-12)
    np.testing.assert_allclose(mix.motor_commands, w_h / 1000.0, rtol=1e-12)

    power_eq8, shaft_w = MIXER.power(speeds)
    # eq. 8: kT * sum w^3 = 5e-6 * 4 * 700.357^3 = 9.81 N * 700.357 rad/s = 6870.50 N·rad/s
    assert power_eq8 == pytest.approx(6870.502678116066, rel=1e-12)
    assert power_eq8 == pytest.approx(9.81 * w_h, rel=1e-12)
    # shaft: kM * kT * sum w^3 = 0.02 m * 6870.50 = 137.41 W
    assert shaft_w == pytest.approx(137.4100535623213, rel=1e-12)
    assert shaft_w == pytest.approx(AF.k_moment * power_eq8, rel=1e-15)


def test_power_general_formula():
    w = np.array([100.0, 200.0, 300.0, 400.0])
    cubes = 1e6 + 8e6 + 27e6 + 64e6  # = 1e8
    power_eq8, shaft_w = MIXER.power(w)
    assert power_eq8 == pytest.approx(5e-6 * cubes, rel=1e-15)  # 500 N·rad/s
    assert shaft_w == pytest.approx(0.02 * 5e-6 * cubes, rel=1e-15)  # 10 W


@pytest.mark.parametrize("airframe", [AF, replace(AF, rotor_speed_min_rad_s=200.0)], ids=["no floor", "floor"])
def test_per_rotor_floats_are_the_vectorised_formulas_to_the_bit(airframe):
    """mix() works per rotor in plain floats; its figures are the airframe's vectorised formulas with
    np.clip's arithmetic, bit for bit (flights are compared bit for bit), NaN, signed zeros and
    infinities included."""
    mixer = Mixer(airframe)
    rng = np.random.default_rng(7)
    special = [np.nan, -0.0, 0.0, np.inf, -np.inf, 1e-300, -1e-300, airframe.rotor_thrust_max_n]
    cases = [*rng.uniform(-1.0, 1.3 * airframe.rotor_thrust_max_n, size=(500, 4)),
             *rng.choice(special, size=(200, 4))]
    for thrusts in cases:
        speeds = airframe.rotor_speed_rad_s(thrusts)
        held = np.minimum(np.maximum(speeds, airframe.rotor_speed_min_rad_s), airframe.rotor_speed_max_rad_s)
        mix = mixer.mix(thrusts)
        for got, want in ((mix.rotor_speed_rad_s, held), (mix.motor_commands, held / airframe.rotor_speed_max_rad_s),
                          (mix.rotor_thrust_n, airframe.rotor_thrust_n(held))):
            assert got.dtype == np.float64 and got.tobytes() == want.tobytes(), (thrusts, got, want)
        np.testing.assert_array_equal(mix.saturated, (held != speeds) | (thrusts < 0.0))
        assert mix.saturated.dtype == bool
        cubes = float(np.sum(held ** 3))  # eq. 8, vectorised, from the speeds as an array and as floats
        want = np.array([airframe.k_thrust * cubes, airframe.k_moment * airframe.k_thrust * cubes]).tobytes()
        for speeds_in in (mix.rotor_speed_rad_s, tuple(mix.rotor_speed_rad_s.tolist())):
            assert np.array(mixer.power(speeds_in)).tobytes() == want, (thrusts, speeds_in)


def test_the_mixer_node_publishes_mix_and_idle_figures_to_the_bit():
    """The node publishes mix_floats()' tuples (and idle mixes kept from its start): the same floats
    as mix() and idle(), bit for bit, for active setpoints (NaN, signed zeros, limits) and inactive
    ones armed and disarmed, with eq. 8's power of those speeds integrated over each period."""
    from autopilot.bus import Bus
    from autopilot.mixer_node import MixerNode
    from autopilot.msgs import RotorSetpoint, VehicleStatus

    def bits(values):
        return np.asarray(values, dtype=float).tobytes()

    bus, period = Bus(), 0.01
    MixerNode(bus, MIXER, period)
    rng = np.random.default_rng(3)
    special = [np.nan, -0.0, 0.0, -0.5, F_MAX * 1.5]
    cases = [(True, tuple(f)) for f in rng.uniform(-1.0, 1.3 * F_MAX, size=(50, 4)).tolist()]
    cases += [(True, tuple(rng.choice(special, size=4).tolist())) for _ in range(20)]
    cases += [(False, (0.0,) * 4)] * 3
    energy = 0.0
    for k, ((active, thrusts), armed) in enumerate(zip(cases, [True, False] * len(cases))):
        t = k * period
        bus.publish("/vehicle/status", VehicleStatus(t, armed, active, "mission", "MISSION"))
        bus.publish("/control/setpoint", RotorSetpoint(t, active, thrusts, "nmpc"))
        mix = MIXER.mix(thrusts) if active else MIXER.idle(armed)
        command, flown, power = (bus.latest[topic] for topic in ("/actuator/command", "/control/input", "/power"))
        assert command.armed is armed and bits(command.motors) == bits(mix.motor_commands)
        assert bits(flown.rotor_speed_rad_s) == bits(mix.rotor_speed_rad_s)
        assert bits(flown.rotor_thrust_n) == bits(mix.rotor_thrust_n)
        assert flown.saturated == tuple(mix.saturated.tolist()) and all(type(s) is bool for s in flown.saturated)
        assert bits(flown.rotor_thrust_setpoint_n) == bits(thrusts if active else mix.rotor_thrust_n)
        u = AF.mixer @ np.array(flown.rotor_thrust_setpoint_n)
        assert bits((flown.thrust_n, *flown.torque_nm)) == bits(u)
        p_eq8, _ = MIXER.power(mix.rotor_speed_rad_s)
        energy += p_eq8 * period
        assert bits((power.power_eq8, power.energy_eq8)) == bits((p_eq8, energy))  # NaN from a NaN rotor on
