"""Controller output U = [F, tau] to motor commands, and the rotor power it costs (paper eqs. 2 and 8).

Eq. 2 maps rotor thrusts to U; its exact inverse gives each rotor's thrust, then w_i = sqrt(F_i / kT)
clipped to the rotor range, and the normalised motor command is w_i / w_max (the simulator's motors
track w_cmd = u * w_max). Power uses the same rotor speeds:
    power_eq8     = kT * sum w_i^3        (the paper's eq. 8, in its units N·rad/s)
    shaft_power_w = kM * kT * sum w_i^3   (reaction torque times speed: watts at the shafts)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.airframe import Airframe


@dataclass(frozen=True)
class Mix:
    rotor_speed_rad_s: np.ndarray  # (4,) PX4 quad-X order
    motor_commands: np.ndarray  # (4,) in [0, 1]
    saturated: bool  # a rotor hit its speed limit


class Mixer:
    def __init__(self, airframe: Airframe):
        self.airframe = airframe
        self._inverse = np.linalg.inv(airframe.mixer)

    def rotor_speeds(self, u) -> tuple[np.ndarray, bool]:
        """Exact inversion of eq. 2, clipped to the rotor range."""
        a = self.airframe
        thrusts = self._inverse @ np.asarray(u, dtype=float)
        speeds = np.sqrt(np.maximum(thrusts, 0.0) / a.k_thrust)
        clipped = np.clip(speeds, a.rotor_speed_min_rad_s, a.rotor_speed_max_rad_s)
        saturated = bool(np.any(clipped != speeds)) or bool(np.any(thrusts < 0.0))
        return clipped, saturated

    def mix(self, u) -> Mix:
        speeds, saturated = self.rotor_speeds(u)
        return Mix(speeds, speeds / self.airframe.rotor_speed_max_rad_s, saturated)

    def inputs_from_speeds(self, rotor_speed_rad_s) -> np.ndarray:
        """Eq. 2 forward: the U that these rotor speeds produce."""
        w = np.asarray(rotor_speed_rad_s, dtype=float)
        return self.airframe.mixer @ (self.airframe.k_thrust * w * w)

    def power(self, rotor_speed_rad_s) -> tuple[float, float]:
        """(power_eq8 in N·rad/s, shaft power in W)."""
        a = self.airframe
        cubes = float(np.sum(np.asarray(rotor_speed_rad_s, dtype=float) ** 3))
        return a.k_thrust * cubes, a.k_moment * a.k_thrust * cubes
