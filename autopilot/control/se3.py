"""Geometric tracking on SE(3) with differential-flatness feedforward: the baseline researchers compare
an NMPC with (Lee, Leok & McClamroch, CDC 2010; Mellinger & Kumar, ICRA 2011; RotorPy's SE3Control;
Sun et al., T-RO 2022).

Position and velocity errors with the reference's acceleration give the desired force; its direction
and the reference's yaw give the desired attitude R_d, its projection on the body z axis the
collective thrust. The reference's jerk gives the desired body rates (Mellinger's h_omega: the part of
the jerk normal to the thrust, over the thrust's acceleration, turns the thrust direction), and the
moment is Lee's: -K_R e_R - K_w e_w, scaled by the inertia, plus the gyroscopic w x J w. Force and
moment go to the rotors through the inverse of the mixer matrix (paper eq. 2).

Gains tuned once on `helical` (truth state, seed 0) and kept for every mission: RotorPy's position
gains, then the attitude gains lowered until the 40 ms motor lag and the 100 Hz tick, which RotorPy's
Hummingbird defaults ignore, stopped ringing. No integral term, as published: a steady force the
model misses (wind, a mass error) leaves an offset.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.airframe import GRAVITY
from autopilot.control import ocp
from autopilot.control.contract import Decision
from autopilot.geometry import quat_to_rot
from autopilot.msgs import ReferenceHorizon

KP_POS = np.array([6.5, 6.5, 15.0])  # 1/s^2, RotorPy's SE3Control
KD_POS = np.array([4.0, 4.0, 9.0])  # 1/s, RotorPy's
KP_ATT = 150.0  # 1/s^2 (RotorPy: 310-544 for its lighter vehicles)
KD_ATT = 22.0  # 1/s


def _vee(s: np.ndarray) -> np.ndarray:
    return np.array([s[2, 1], s[0, 2], s[1, 0]])


class Se3Controller:
    """Lee's geometric controller with Mellinger's flatness feedforward (controller contract, contract.py)."""

    preview_steps = 1  # the next sample gives the yaw rate

    def __init__(self, config: ocp.OcpConfig, name: str, period_s: float):
        self.name = name
        self.airframe = a = config.airframe
        self.preview_dt = period_s
        self.inertia = np.diag(a.inertia_kg_m2)
        self.to_thrusts = np.linalg.inv(a.mixer)

    def reset(self) -> None:
        pass

    def update(self, t: float, x: np.ndarray, reference: ReferenceHorizon) -> Decision:
        m = self.airframe.mass_kg
        p, v, w = x[0:3], x[3:6], x[10:13]
        r = quat_to_rot(x[6:10])
        force = m * (-KP_POS * (p - reference.position[0]) - KD_POS * (v - reference.velocity[0])
                     + reference.acceleration[0] + np.array([0.0, 0.0, GRAVITY]))
        thrust = float(force @ r[:, 2])
        b3 = force / np.linalg.norm(force)
        yaw = float(reference.yaw[0])
        b2 = np.cross(b3, [math.cos(yaw), math.sin(yaw), 0.0])
        b2 /= np.linalg.norm(b2)
        r_d = np.column_stack([np.cross(b2, b3), b2, b3])

        # Flatness: the jerk normal to the thrust turns it; the yaw rate spins about world z.
        jerk = reference.jerk[0]
        h = m / np.linalg.norm(force) * (jerk - (b3 @ jerk) * b3)
        yaw_rate = math.remainder(float(reference.yaw[1] - reference.yaw[0]), 2 * math.pi) / reference.dt
        w_d = np.array([-h @ r_d[:, 1], h @ r_d[:, 0], yaw_rate * r_d[2, 2]])

        e_r = 0.5 * _vee(r_d.T @ r - r.T @ r_d)
        e_w = w - r.T @ r_d @ w_d
        moment = self.inertia @ (-KP_ATT * e_r - KD_ATT * e_w) + np.cross(w, self.inertia @ w)
        thrusts = self.to_thrusts @ np.concatenate([[thrust], moment])
        return Decision(thrusts, None, self.name, np.zeros(3), None)

    def applied(self, x, rotor_thrusts_n) -> None:
        pass
