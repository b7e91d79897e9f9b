"""The realistic world's battery: a LiPo pack whose voltage sags with state of charge and current, and
caps the rotor speed (parameters and sources: airframe.RealisticParameters).

    V_oc(SoC) = cells (V_empty + (V_full - V_empty) SoC)     the open-circuit voltage BATTERY_STATUS
                                                           reports (autopilot/mavlink/telemetry.py)
    I = P_shaft / (eta V),   V = V_oc - I R                  (PX4's load-compensated model; solved for V)
    SoC' = -I / capacity
    w_max = w_max,airframe V / (cells V_full)               a motor's speed is Kv x voltage

P_shaft = sum_i kM kT w_i^3, the rotors' shaft power (the yaw reaction torque times the rotor speed).
"""

from __future__ import annotations

import math

from autopilot.airframe import REALISTIC, Airframe, RealisticParameters


class Battery:
    def __init__(self, airframe: Airframe, params: RealisticParameters = REALISTIC, state_of_charge: float = 1.0):
        self.params = params
        self.torque_per_thrust = airframe.k_moment * airframe.k_thrust
        self.rotor_speed_max = airframe.rotor_speed_max_rad_s
        self.capacity_c = params.battery_capacity_ah * 3600.0
        self.state_of_charge = float(state_of_charge)
        self.current_a = 0.0
        self.voltage_v = self.open_circuit_v

    @property
    def open_circuit_v(self) -> float:
        p = self.params
        return p.battery_cells * (p.cell_empty_v + (p.cell_full_v - p.cell_empty_v) * max(self.state_of_charge, 0.0))

    @property
    def full_v(self) -> float:
        return self.params.battery_cells * self.params.cell_full_v

    def shaft_power_w(self, rotor_speeds) -> float:
        return self.torque_per_thrust * sum(abs(w) ** 3 for w in rotor_speeds)

    def step(self, rotor_speeds, dt: float) -> float:
        """Draw the rotors' power for dt; returns the rotor speed cap (rad/s) at the new voltage."""
        p = self.params
        electrical = self.shaft_power_w(rotor_speeds) / p.powertrain_efficiency
        v_oc, r = self.open_circuit_v, p.battery_resistance_ohm
        # V = V_oc - R P / V  ->  V^2 - V_oc V + R P = 0, the larger root (a pack asked for more than
        # V_oc^2 / 4R collapses: held at half its open-circuit voltage)
        disc = v_oc * v_oc - 4.0 * r * electrical
        self.voltage_v = 0.5 * (v_oc + math.sqrt(disc)) if disc > 0 else 0.5 * v_oc
        self.current_a = electrical / self.voltage_v if self.voltage_v > 0 else 0.0
        self.state_of_charge -= self.current_a * dt / self.capacity_c
        return self.rotor_speed_cap

    @property
    def rotor_speed_cap(self) -> float:
        return self.rotor_speed_max * self.voltage_v / self.full_v
