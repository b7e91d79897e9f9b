"""The mixer on the bus: `/control/setpoint` in, `/control/input`, `/actuator/command` and `/power` out.

An active setpoint's rotor thrusts are mixed (mixer.py: rotor limits, saturation, motor commands);
an inactive one idles the motors when armed (the latest `/vehicle/status`) and stops them when not.
Power (paper eq. 8 and shaft watts) is integrated here over each control period into the flight's
energy, which the battery telemetry and the log report. An injected motor failure
(failure_injection.py) stops that motor's output here, as PX4's control allocator does.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from autopilot.mixer import Mixer
from autopilot.msgs import ActuatorCommand, ControlInput, Power, RotorSetpoint


class MixerNode:
    def __init__(self, bus, mixer: Mixer, period_s: float, failures=None):
        self.bus = bus
        self.failures = failures  # a FailureInjector, or None
        self.mixer = mixer
        self._effectiveness = mixer.airframe.mixer  # the airframe is frozen: built once, not each tick
        # The idle mixes, stopped and armed, as mix_floats() gives its tuples (Mix's field order): they
        # depend on the airframe alone
        self._idle = {armed: tuple(_vec(a) for a in dataclasses.astuple(mixer.idle(armed))) for armed in (False, True)}
        self.period = period_s
        self.energy_eq8 = 0.0
        self.energy_j = 0.0
        bus.subscribe("/control/setpoint", self._on_setpoint)

    def _on_setpoint(self, _topic: str, sp: RotorSetpoint) -> None:
        bus, t = self.bus, sp.t
        armed = bus.latest["/vehicle/status"].armed
        if sp.active:
            asked_n = sp.thrust_n
            speeds, commands, saturated, thrusts = self.mixer.mix_floats(asked_n)
        else:
            speeds, commands, saturated, thrusts = self._idle[armed]
            asked_n = thrusts
        # The command first: the simulator link answers the step with it, and what follows waits for no one.
        command = ActuatorCommand(t, commands, armed)
        bus.publish("/actuator/command", self.failures.actuators(command) if self.failures is not None else command)
        # U = M t (eq. 2) through ndarray.dot: the same BLAS gemv as @, without matmul's ufunc dispatch
        u = self._effectiveness.dot(np.array(asked_n, dtype=float)).tolist()
        bus.publish("/control/input", ControlInput(t, u[0], tuple(u[1:]), speeds, sp.controller, thrusts, asked_n,
                                                   saturated))
        p_eq8, p_w = self.mixer.power(speeds)
        self.energy_eq8 += p_eq8 * self.period
        self.energy_j += p_w * self.period
        bus.publish("/power", Power(t, p_eq8, p_w, self.energy_eq8, self.energy_j))


def _vec(a: np.ndarray) -> tuple:
    return tuple(a.tolist())
