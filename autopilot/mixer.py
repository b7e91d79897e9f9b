"""Rotor thrusts to motor commands, and the rotor power they cost (paper eqs. 2 and 8).

Controllers ask for per-rotor thrusts (N). Each becomes a rotor speed w_i = sqrt(F_i / kT), clipped to
the rotor range (a rotor held at a limit is reported as saturated), and the normalised motor command
is w_i / w_max (the simulator's motors track w_cmd = u * w_max). Power uses the same rotor speeds:
    power_eq8     = kT * sum w_i^3        (the paper's eq. 8, in its units N·rad/s)
    shaft_power_w = kM * kT * sum w_i^3   (reaction torque times speed: watts at the shafts)
Armed with no controller flying (on the ground) the motors idle, as PX4's do; disarmed they stop.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.airframe import Airframe
from autopilot.msgs import frozen

IDLE_MOTOR_COMMAND = 0.1  # armed on the ground: props spin slowly, as PX4's idle


@frozen
class Mix:
    rotor_speed_rad_s: np.ndarray  # (4,) PX4 quad-X order, within the rotor range
    motor_commands: np.ndarray  # (4,) in [0, 1]
    saturated: np.ndarray  # (4,) bool: the rotor was asked for more (or less) than it can give
    rotor_thrust_n: np.ndarray  # (4,) what the rotors give at those speeds


class Mixer:
    def __init__(self, airframe: Airframe):
        self.airframe = airframe

    def mix(self, rotor_thrusts_n) -> Mix:
        """The rotor limits applied to the asked thrusts: mix_floats()'s figures as arrays."""
        floats = np.asarray(rotor_thrusts_n, dtype=float).tolist()
        return Mix(*(np.array(values) for values in self.mix_floats(floats)))

    def mix_floats(self, rotor_thrusts_n: tuple[float, ...]) -> tuple[tuple, tuple, tuple, tuple]:
        """mix() of four Python floats (a setpoint's), its figures as tuples of Python floats (and
        bools) in Mix's field order: what the mixer node publishes, without arrays made only to be
        turned back into tuples.

        Per rotor in plain floats (four values: numpy's per-call cost was most of a tick's mixing),
        the airframe's rotor_speed_rad_s and rotor_thrust_n and np.clip's arithmetic, the same
        figures to the bit (tests/test_mixer.py holds them to the vectorised formulas): a NaN thrust
        stays NaN and is flagged, a negative one gives zero speed and is flagged."""
        a = self.airframe
        k_thrust, low, high = a.k_thrust, a.rotor_speed_min_rad_s, a.rotor_speed_max_rad_s
        speeds, commands, saturated, thrusts = [], [], [], []
        for f in rotor_thrusts_n:
            w = math.sqrt((f if f > 0.0 or f != f else 0.0) / k_thrust)  # np.maximum(f, 0.0) keeps NaN
            held = low if w < low else (high if w > high else w)  # NaN compares False: stays NaN
            speeds.append(held)
            commands.append(held / high)
            saturated.append(held != w or f < 0.0)
            thrusts.append(k_thrust * (held * held))
        return tuple(speeds), tuple(commands), tuple(saturated), tuple(thrusts)

    def idle(self, armed: bool) -> Mix:
        """No controller flying: idle when armed, stopped when not."""
        a = self.airframe
        command = IDLE_MOTOR_COMMAND if armed else 0.0
        return self._mix(np.full(4, command * a.rotor_speed_max_rad_s), np.zeros(4, dtype=bool))

    def _mix(self, speeds: np.ndarray, saturated: np.ndarray) -> Mix:
        a = self.airframe
        return Mix(speeds, speeds / a.rotor_speed_max_rad_s, saturated, a.rotor_thrust_n(speeds))

    def power(self, rotor_speed_rad_s) -> tuple[float, float]:
        """(power_eq8 in N·rad/s, shaft power in W)."""
        a = self.airframe
        # np.sum's reduction (the same order of additions), without its Python wrapper (100 Hz); numpy's
        # power (not Python's: they differ in the last bit), taking the speeds as they come
        cubes = float(np.add.reduce(np.power(rotor_speed_rad_s, 3.0)))
        return a.k_thrust * cubes, a.k_moment * a.k_thrust * cubes
