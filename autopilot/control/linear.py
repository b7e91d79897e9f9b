"""The paper's baselines: LQI and H-infinity controllers designed on the hover-linearised model.

Both act on the same error state: the reduced state (p, v, q_x, q_y, q_z, w; q_w has no first-order
dynamics at hover) minus the navigator's reference, plus the integrals of the position and yaw
(q_z) errors, 16 states. Inputs are the four rotor thrusts about hover, so the mixer, the rotor
limits and the logging are the NMPC's. One design serves every trajectory, as the paper's NMPC did.

LQI (python-control `dlqr` on the model discretised at the control period): the NMPC's own state and
input weights, plus integral weights chosen on the square and checked on the helix: enough to
remove a steady offset within a few seconds without overshoot.

H-infinity (python-control `care`, SLICOT via slycot): full-information state feedback on the
continuous-time plant, disturbance w = [forces on the three velocity states (N), torques on the three
body rates (N m)], performance z = [H^1/2 x_aug ; R^1/2 u] with the LQI's weights, so the two differ
in what they guard against: the worst-case disturbance rather than the average. The gain is applied
at the control rate (100 Hz, far above the loop's bandwidth). A dynamic output-feedback design
(`hinfsyn` with y = x_aug + noise) was tried first: it wound up and diverged on the helix when the
rotors saturated, and gave nothing a state-feedback design lacks when the whole state is measured.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from autopilot.control import design_cache, ocp
from autopilot.control.contract import Decision
from autopilot.control.hover import NR, heading_frame_error, hover_model, hover_thrusts, weights
from autopilot.control.reference import reference_states
from autopilot.msgs import ReferenceHorizon

INTEGRATED = [0, 1, 2, 8]  # reduced indices of p_x, p_y, p_z and q_z
NA = NR + len(INTEGRATED)  # 16
INTEGRAL_WEIGHTS = (150.0, 150.0, 150.0, 20.0)
FORCE_DISTURBANCE_N = 1.0
TORQUE_DISTURBANCE_NM = 0.05
GAMMA_MARGIN = 2.0  # below ~2 gamma_min the loop is stiff enough that the unmodelled 40 ms motor lag destabilises it on the helix


def augment_continuous(a, b):
    """Add the integrators: d/dt integral = (p, q_z) error."""
    aa = np.zeros((NA, NA))
    aa[:NR, :NR] = a
    for row, idx in enumerate(INTEGRATED):
        aa[NR + row, idx] = 1.0
    return aa, np.vstack([b, np.zeros((len(INTEGRATED), b.shape[1]))])


def augment_discrete(a, b, dt):
    aa = np.eye(NA)
    aa[:NR, :NR] = a
    for row, idx in enumerate(INTEGRATED):
        aa[NR + row, idx] = dt
    return aa, np.vstack([b, np.zeros((len(INTEGRATED), b.shape[1]))])


def design_lqi(config: ocp.OcpConfig, dt: float, state_weights=ocp.DEFAULT_STATE_WEIGHTS,
               input_weights=ocp.DEFAULT_INPUT_WEIGHTS) -> np.ndarray:
    a, b, _ = hover_model(config, dt)
    aa, bb = augment_discrete(a, b, dt)
    q, r = weights(config, state_weights, input_weights, INTEGRAL_WEIGHTS)

    def design():
        import control  # seconds to import: only a process that designs (design_cache missed) pays it

        return {"gain": control.dlqr(aa, bb, q, r)[0]}

    return design_cache.cached("lqi", {"a": aa, "b": bb, "q": q, "r": r}, design, [sys.modules[__name__]])["gain"]


def design_hinf(config: ocp.OcpConfig, state_weights=ocp.DEFAULT_STATE_WEIGHTS,
                input_weights=ocp.DEFAULT_INPUT_WEIGHTS) -> tuple[np.ndarray, float]:
    """Full-information H-infinity state feedback u = -K x_aug and the gamma it guarantees.

    The game Riccati equation A'X + XA + H - X (B2 R^-1 B2' - gamma^-2 B1 B1') X = 0 is python-control's
    `care` with the stacked input [B2 B1] and the indefinite weight diag(R, -gamma^2 I); gamma_min is
    found by bisection (the smallest gamma with a stabilising X >= 0) and the design uses
    GAMMA_MARGIN * gamma_min (measured: closer to the optimum the gain grows until the motor lag,
    which the design model leaves out, makes the helix diverge).
    """
    a, b, _ = hover_model(config)
    aa, b2 = augment_continuous(a, b)
    q, r = weights(config, state_weights, input_weights, INTEGRAL_WEIGHTS)
    b1 = np.zeros((NA, 6))
    b1[3:6, 0:3] = np.eye(3) * FORCE_DISTURBANCE_N / config.airframe.mass_kg  # forces on the velocities
    b1[9:12, 3:6] = np.diag(TORQUE_DISTURBANCE_NM / np.array(config.airframe.inertia_kg_m2))

    def design():
        import control  # see design_lqi

        def gain(gamma):
            try:
                x, _, g = control.care(aa, np.hstack([b2, b1]), q, np.block([
                    [r, np.zeros((ocp.NU, 6))], [np.zeros((6, ocp.NU)), -gamma ** 2 * np.eye(6)]]))
            except (ValueError, np.linalg.LinAlgError, ArithmeticError):
                return None
            k = np.asarray(g)[:ocp.NU]
            stable = np.linalg.eigvals(aa - b2 @ k).real.max() < 0
            return k if stable and np.linalg.eigvalsh((x + x.T) / 2).min() > -1e-9 else None

        low, high = 1e-2, 1e3
        if gain(high) is None:
            raise RuntimeError("H-infinity design: no stabilising solution even for a large gamma")
        for _ in range(50):
            mid = math.sqrt(low * high)
            low, high = (low, mid) if gain(mid) is not None else (mid, high)
        gamma = GAMMA_MARGIN * high
        return {"gain": gain(gamma), "gamma": gamma}

    found = design_cache.cached("hinf", {"a": aa, "b1": b1, "b2": b2, "q": q, "r": r}, design, [sys.modules[__name__]])
    return found["gain"], float(found["gamma"])


class LinearController:
    """LQI or H-infinity on the error state, without preview (controller contract, contract.py)."""

    preview_steps = 0

    def __init__(self, config: ocp.OcpConfig, kind: str, period_s: float,
                 state_weights=ocp.DEFAULT_STATE_WEIGHTS, input_weights=ocp.DEFAULT_INPUT_WEIGHTS):
        self.name = kind
        self.config = config
        self.period = period_s
        self.preview_dt = config.dt
        self.t_hover = hover_thrusts(config)
        self.t_min, self.t_max = ocp.rotor_thrust_bounds(config)
        if kind == "lqi":
            self.gain = design_lqi(config, period_s, state_weights, input_weights)
        elif kind == "hinf":
            self.gain, self.gamma = design_hinf(config, state_weights, input_weights)
        else:
            raise ValueError(f"unknown linear controller {kind!r}")
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(len(INTEGRATED))

    def update(self, t: float, x: np.ndarray, reference: ReferenceHorizon) -> Decision:
        ref = reference_states(reference, x[6:10])[0]
        e = heading_frame_error(np.asarray(x, dtype=float), ref)
        du = -self.gain @ np.concatenate([e, self.integral])
        thrusts = np.clip(self.t_hover + du, self.t_min, self.t_max)
        # Integrate after computing the input (forward Euler, as the discrete design assumes), and
        # not while a rotor saturates (anti-windup by conditional integration).
        if np.all(thrusts == self.t_hover + du):
            self.integral += self.period * e[INTEGRATED]
        return Decision(thrusts, None, self.name, np.zeros(3), None)

    def applied(self, x, rotor_thrusts_n) -> None:
        pass
