"""The vehicle's physical parameters: one documented set, used by the simulator as its truth and by
the autopilot as its model (the simulator may scale them to create model error).

Sources:
- Mass, inertia, rotor offset, kT, kM, rotor speed range, motor time constant: PX4 SIH quadrotor-X
  defaults (src/modules/simulation/simulator_sih, params SIH_MASS, SIH_IXX.., SIH_L_ROLL, SIH_KDV..),
  rounded to the figures in issue #2.
- Translational (parasitic) drag: RotorPy's AscTec Hummingbird parameters c_Dx, c_Dy, c_Dz
  (Folk et al., "RotorPy", 2023), quadratic in body-frame airspeed.
- Rotational drag: Bouabdallah, "Design and control of quadrotors with application to autonomous
  flying", EPFL thesis 2007, aerodynamic friction coefficients of OS4 (k_fa*), used quadratically.
- Rotor + motor-bell inertia J_r: Luukkonen, "Modelling and control of quadcopter", Aalto 2011.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

GRAVITY = 9.81  # m/s^2, the paper's value


@dataclass(frozen=True)
class Airframe:
    mass_kg: float = 1.0
    inertia_kg_m2: tuple[float, float, float] = (0.025, 0.025, 0.030)  # principal axes, body FLU
    rotor_offset_m: float = 0.17  # |x| and |y| of every rotor from the centre of mass
    k_thrust: float = 5e-6  # N/(rad/s)^2: F_i = kT w_i^2
    k_moment: float = 0.02  # m: yaw reaction torque = kM F_i
    rotor_speed_max_rad_s: float = 1000.0
    rotor_speed_min_rad_s: float = 0.0
    motor_time_constant_s: float = 0.04
    drag_translational: tuple[float, float, float] = (0.5e-2, 0.5e-2, 1e-2)  # N/(m/s)^2, body axes
    drag_rotational: tuple[float, float, float] = (5.567e-4, 5.567e-4, 6.354e-4)  # N·m/(rad/s)^2
    rotor_inertia_kg_m2: float = 3.357e-5

    def scaled(self, mass_scale: float = 1.0) -> "Airframe":
        """A copy with the mass scaled (the simulator's way to create model error)."""
        return replace(self, mass_kg=self.mass_kg * mass_scale)

    # PX4 quad-X motor order: 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW),
    # 4 rear-right (CW). Positions in body FLU (x forward, y left).
    @property
    def rotor_xy(self) -> np.ndarray:
        l = self.rotor_offset_m
        return np.array([[l, -l], [-l, l], [l, l], [-l, -l]])

    @property
    def rotor_spin(self) -> np.ndarray:
        """+1 for a rotor turning clockwise seen from above, -1 counter-clockwise.

        This is the sign of the paper's eq. 5 sum (-w1 + w2 - w3 + w4 in its rotor numbering), and
        also the sign of each rotor's reaction yaw torque in FLU: tau_z = kM * sum(spin_i * F_i).
        """
        return np.array([-1.0, -1.0, 1.0, 1.0])

    @property
    def mixer(self) -> np.ndarray:
        """Paper eq. 2: U = [F, tau_x, tau_y, tau_z] = M @ [F_1..F_4] (rotor thrusts in N)."""
        xy = self.rotor_xy
        return np.vstack([
            np.ones(4),
            xy[:, 1],  # tau_x = sum y_i F_i
            -xy[:, 0],  # tau_y = -sum x_i F_i
            self.k_moment * self.rotor_spin,
        ])

    def rotor_thrust_n(self, rotor_speed_rad_s):
        """F_i = kT w_i^2, per rotor."""
        return self.k_thrust * np.square(np.asarray(rotor_speed_rad_s, dtype=float))

    def rotor_speed_rad_s(self, rotor_thrust_n):
        """The inverse, w_i = sqrt(F_i / kT), of a thrust that is not negative."""
        return np.sqrt(np.maximum(np.asarray(rotor_thrust_n, dtype=float), 0.0) / self.k_thrust)

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.k_thrust * self.rotor_speed_max_rad_s**2

    @property
    def rotor_thrust_min_n(self) -> float:
        return self.k_thrust * self.rotor_speed_min_rad_s**2

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * GRAVITY

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return float(np.sqrt(self.hover_thrust_n / (4 * self.k_thrust)))


QUADX_1KG = Airframe()


@dataclass(frozen=True)
class RealisticParameters:
    """What the realistic world adds to the airframe (sitl/vehicle/aero.py, battery.py): a separate
    table, so the OCP's description (and its solver cache key) stays the airframe's alone.

    Sources:
    - Rotor drag k_d, k_z (the "H force", -w_i diag(k_d, k_d, k_z) v_air,i at each hub), translational
      lift k_h (T_i += k_h (u_x^2 + u_y^2)) and blade flapping k_flap: RotorPy's AscTec Hummingbird
      (rotorpy/vehicles/hummingbird_params.py; Folk et al. 2023, after Faessler et al., RA-L 2018),
      whose 0.17 m arm and 0.1 m rotors are ours. At our hover speed (700 rad/s) k_d gives a linear
      drag of 4 w_h k_d = 0.33 N per m/s, about Faessler's measured 0.3-0.4 s^-1 times our 1 kg mass.
    - Ground effect: Cheeseman & Bennett, "The effect of the ground on a helicopter rotor in forward
      flight", ARC R&M 3021, 1955: T_IGE / T_OGE = 1 / (1 - (R / 4 z)^2), z the rotor's height.
    - Motor spread: a few percent, as Bauersfeld & Scaramuzza (RA-L 2022) find between motors of one type.
    - Battery: the 4S 5 Ah pack BATTERY_STATUS reports (autopilot/mavlink/telemetry.py: 4.2 to 3.5 V a
      cell, linear in state of charge), with PX4's load compensation model V = V_oc - I R
      (BAT1_R_INTERNAL) and a rotor speed cap proportional to the voltage (a motor's speed is
      Kv x voltage; full speed at 16.8 V).
    """

    rotor_drag_xy: float = 1.19e-4  # k_d, N/(rad/s * m/s)
    rotor_drag_z: float = 2.32e-4  # k_z, N/(rad/s * m/s)
    translational_lift: float = 3.39e-3  # k_h, N/(m/s)^2
    flapping: float = 0.0  # k_flap, N m/(rad/s * m/s) (RotorPy's Hummingbird value)
    rotor_radius_m: float = 0.10
    rotor_height_m: float = 0.10  # rotor plane above the centre of mass (ground contact is at z = 0)
    thrust_spread: float = 0.03  # 1 sigma of each rotor's kT relative to the airframe's
    time_constant_spread: float = 0.05  # 1 sigma of each motor's time constant
    battery_cells: int = 4
    battery_capacity_ah: float = 5.0
    cell_full_v: float = 4.2
    cell_empty_v: float = 3.5
    battery_resistance_ohm: float = 0.03  # the pack's internal resistance
    powertrain_efficiency: float = 0.75  # shaft power / electrical power (motor and ESC)


REALISTIC = RealisticParameters()
