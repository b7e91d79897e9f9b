"""A closed loop in one process: any controller (the contract of autopilot/control/contract.py), the
autopilot's mixer and the simulator's truth dynamics, without links, estimator or processes.

For what needs the controller alone against the plant, fast: the solver bench and the fast tests.
The reference comes from a navigator Plan the way the navigator node publishes it; the vehicle
starts in hover (rotors spun up) at `start`, facing `yaw`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from autopilot.airframe import Airframe
from autopilot.control.contract import Controller, Decision
from autopilot.mixer import Mixer
from autopilot.msgs import ReferenceHorizon
from autopilot.navigator import Plan
from sitl.vehicle import dynamics

CONTROL_HZ, PHYSICS_HZ = 100, 400


@dataclass(frozen=True)
class Tick:
    t: float
    x: np.ndarray  # (13,) the state the controller saw
    reference: ReferenceHorizon
    decision: Decision
    tick_ms: float  # wall time of sampling the reference and the controller's update


def fly(controller: Controller, plan: Plan, airframe: Airframe, start, yaw: float, ticks: int) -> Iterator[Tick]:
    plant = dynamics.Dynamics(airframe, dt=1.0 / PHYSICS_HZ)
    x = dynamics.initial_state(airframe, position=np.asarray(start, dtype=float), yaw=yaw)
    x[dynamics.ROTOR_SPEED] = airframe.hover_rotor_speed_rad_s
    mixer = Mixer(airframe)
    for k in range(ticks):
        t = k / CONTROL_HZ
        x13 = x[:13].copy()
        begin = time.perf_counter()
        reference = plan.horizon(t, controller.preview_steps, controller.preview_dt)
        decision = controller.update(t, x13, reference)
        elapsed_ms = (time.perf_counter() - begin) * 1e3
        mix = mixer.mix(decision.thrusts)
        controller.applied(x13, mix.rotor_thrust_n)
        yield Tick(t, x13, reference, decision, elapsed_ms)
        for _ in range(PHYSICS_HZ // CONTROL_HZ):
            x = plant.step(x, mix.motor_commands)
