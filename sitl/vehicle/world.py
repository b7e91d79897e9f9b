"""The simulator's world profiles: which truth physics apply (`--world`).

- ideal: the truth is the OCP's model (dynamics.py: rigid body, eq. 4 drag, eq. 6 rotational drag,
  eq. 5 gyroscopic torque, motor lag, ground contact), the world of the paper's comparison and the
  model cross-check; calm air unless --wind / --turbulence say otherwise.
- realistic: what users come to measure; adds rotor drag, translational lift and ground effect
  (aero.py), RotorPy's parasitic drag form, a seeded motor-to-motor spread, a sagging battery that caps
  rotor speed (battery.py) and light Dryden turbulence (wind.py) about the mean --wind.
"""

from __future__ import annotations

from dataclasses import dataclass

from sitl.vehicle.dynamics import IDEAL_EFFECTS, REALISTIC_EFFECTS, Effects


@dataclass(frozen=True)
class World:
    effects: Effects
    motor_spread: bool
    battery: bool
    turbulence: str  # the default level of wind.TURBULENCE


WORLDS = {
    "ideal": World(IDEAL_EFFECTS, motor_spread=False, battery=False, turbulence="none"),
    "realistic": World(REALISTIC_EFFECTS, motor_spread=True, battery=True, turbulence="light"),
}
DEFAULT_WORLD = "realistic"
# Each random part of the world draws from its own stream of the run's seed, so that switching one
# on does not change the sensor noise (the simulator's own stream) or another part.
WIND_STREAM, SPREAD_STREAM = 1, 2
