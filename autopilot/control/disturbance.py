"""Offset-free tracking: an estimate of the constant external force the model does not know about.

A mass error, a steady wind or a miscalibrated thrust all show up the same way: the vehicle's
velocity does not change as the model predicted. Each control tick this observer compares the
measured velocity with the model's prediction over the last period (made with the input that was
applied and the current estimate) and moves the estimate toward the force that explains the
difference. The NMPC predicts with the estimate (ocp.py's `d`), so in steady state the prediction
matches and the position offset vanishes: the integrating-disturbance form of offset-free MPC.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.control import ocp

TIME_CONSTANT_S = 0.5  # how fast the estimate follows: slower than the attitude loop, faster than a gust
LIMIT_FRACTION_OF_WEIGHT = 0.5  # never believe a disturbance larger than half the vehicle's weight


class DisturbanceObserver:
    def __init__(self, config: ocp.OcpConfig, period_s: float, time_constant_s: float = TIME_CONSTANT_S):
        self.mass = config.airframe.mass_kg
        self.period = period_s
        self.gain = min(1.0, period_s / time_constant_s)
        self.limit = LIMIT_FRACTION_OF_WEIGHT * config.airframe.hover_thrust_n
        # Evaluated in place through CasADi's buffer interface: the same virtual machine as a call,
        # without the ~120 us a Python call spends converting its arguments and result (100 Hz).
        self._x, self._t, self._d, self._next = np.zeros(ocp.NX), np.zeros(ocp.NU), np.zeros(3), np.zeros(ocp.NX)
        buffer, self._evaluate = ocp.thrust_step(config, dt=period_s).buffer()
        for i, a in enumerate((self._x, self._t, self._d)):
            buffer.set_arg(i, memoryview(a))
        buffer.set_res(0, memoryview(self._next))
        self._buffer = buffer  # holds the views the evaluation writes through
        self._next_velocity = self._next[3:6]
        self.force = np.zeros(3)
        self._primed = False  # applied() has put the last state and thrusts in the evaluation's inputs

    def reset(self) -> None:
        self.force[:] = 0.0
        self._primed = False

    def update(self, x: np.ndarray) -> np.ndarray:
        """Call once per tick with the state estimate, before solving; returns the force (N, ENU)."""
        if self._primed:
            self._d[:] = self.force
            self._evaluate()
            # mass * (v - v_predicted) / period, the residual force, scaled by the gain: in place
            step = x[3:6] - self._next_velocity
            step *= self.mass
            step /= self.period
            step *= self.gain
            self.force = self.force + step  # a new array: the last one was handed out
            norm = math.sqrt(self.force.dot(self.force))  # np.linalg.norm's arithmetic, without its checks
            if norm > self.limit:
                self.force *= self.limit / norm
        return self.force

    def applied(self, x: np.ndarray, rotor_thrusts: np.ndarray) -> None:
        """The state and the rotor thrusts the vehicle flew with over the coming period."""
        self._x[:], self._t[:] = x, rotor_thrusts
        self._primed = True
