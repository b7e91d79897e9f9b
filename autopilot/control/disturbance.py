"""Offset-free tracking: an estimate of the constant external force the model does not know about.

A mass error, a steady wind or a miscalibrated thrust all show up the same way: the vehicle's
velocity does not change as the model predicted. Each control tick this observer compares the
measured velocity with the model's prediction over the last period (made with the input that was
applied and the current estimate) and moves the estimate toward the force that explains the
difference. The NMPC predicts with the estimate (ocp.py's `d`), so in steady state the prediction
matches and the position offset vanishes: the integrating-disturbance form of offset-free MPC.
"""

from __future__ import annotations

import ctypes
import functools
import math
import sys

import casadi as ca
import numpy as np

from autopilot import compiled
from autopilot.control import codegen, model, ocp

TIME_CONSTANT_S = 0.5  # how fast the estimate follows: slower than the attitude loop, faster than a gust
LIMIT_FRACTION_OF_WEIGHT = 0.5  # never believe a disturbance larger than half the vehicle's weight
STEP_NAME = "observer_step"  # the generated function's name in its library


@functools.lru_cache(maxsize=8)
def library(config: ocp.OcpConfig, period_s: float, cache_dir=None) -> ctypes.CDLL:
    """ocp.thrust_step over one control period, compiled into the solver cache on first use (keyed by
    what it reads of the config, the period and the source of the modules that shape it: a change of
    the NMPC's weights or boxes builds no new one)."""
    model_fields = {name: config.describe()[name] for name in ("variant", "rk4_substeps", "airframe", "rotor_drag")}
    key = codegen.content_key({"observer": model_fields, "period_s": period_s},
                              (sys.modules[__name__], model, ocp, codegen))

    def generate(tmp):
        step = ocp.thrust_step(config, dt=period_s)
        args = step.sx_in()
        cg = ca.CodeGenerator("observer.c", {"with_header": False, "casadi_int": "long long int"})
        cg.add(ca.Function(STEP_NAME, args, step.call(args)))
        cg.generate(str(tmp) + "/")
        return [str(tmp / "observer.c")]

    path, _ = codegen.build_cached(key, "observer", "the disturbance observer's model step", generate,
                                   {"functions": [STEP_NAME]}, cache_dir, lib_name="observer.so")
    return ctypes.PyDLL(str(path))  # keeps the GIL: a call of a microsecond costs less than releasing it


class DisturbanceObserver:
    def __init__(self, config: ocp.OcpConfig, period_s: float, time_constant_s: float = TIME_CONSTANT_S):
        self.mass = config.airframe.mass_kg
        self.period = period_s
        self.gain = min(1.0, period_s / time_constant_s)
        self.limit = LIMIT_FRACTION_OF_WEIGHT * config.airframe.hover_thrust_n
        # The model's step, generated to C and called on arrays bound once (~1 us; CasADi's virtual
        # machine through its buffer interface took ~5 us, a Python call of the Function ~120 us)
        self._x, self._t, self._d, self._next = np.zeros(ocp.NX), np.zeros(ocp.NU), np.zeros(3), np.zeros(ocp.NX)
        self._evaluate = compiled.Bound(library(config, period_s), STEP_NAME, [self._x, self._t, self._d],
                                        [self._next])
        self._next_velocity = self._next[3:6]
        self.force = np.zeros(3)
        self._primed = False  # applied() has put the last state and thrusts in the evaluation's inputs

    def reset(self) -> None:
        self.force[:] = 0.0
        self._primed = False

    def update(self, x: np.ndarray) -> np.ndarray:
        """Call once per tick with the state estimate, before solving; returns the force (N, ENU)."""
        if self._primed:
            # force + gain * (mass * (v - v_predicted) / period), the residual force's step, in plain
            # floats (three values: numpy's per-call cost was most of it); a new array, the last one
            # was handed out
            mass, period, gain = self.mass, self.period, self.gain
            fx, fy, fz = [f + gain * (mass * (v - p) / period) for f, v, p in
                          zip(self.force.tolist(), x[3:6].tolist(), self._next_velocity.tolist())]
            self.force = np.array((fx, fy, fz))
            # The norm is at most sqrt(3) times the largest component: with each under half the limit
            # it is inside it, and the norm (a BLAS call, ~3 us of a tick in flight) can change
            # nothing. Anything else (a NaN too) is judged by the norm.
            half = 0.5 * self.limit
            if not (abs(fx) < half and abs(fy) < half and abs(fz) < half):
                norm = math.sqrt(self.force.dot(self.force))  # np.linalg.norm's arithmetic, without its checks
                if norm > self.limit:
                    self.force *= self.limit / norm
        return self.force

    def applied(self, x: np.ndarray, rotor_thrusts: np.ndarray) -> None:
        """The state and the rotor thrusts the vehicle flew with over the coming period: the model's
        prediction over it is made now, with the current estimate (which holds until the next
        update), not in the next tick before its solve."""
        self._x[:], self._t[:], self._d[:] = x, rotor_thrusts, self.force
        self._evaluate()
        self._primed = True
