"""What every controller takes and gives: the written contract of a control tick.

A controller is handed, once per control period, the state estimate and the navigator's reference
horizon, and answers with a Decision whose `thrusts` are the four rotor thrusts it wants. The mixer
(autopilot/mixer.py) clips them to the rotor limits and turns them into motor commands, then tells the
controller what was flown (`applied`), which is what an observer of the vehicle needs. Controllers
know nothing of the bus, the clock or MAVLink; autopilot/control/node.py connects them.

Frames and units (as the messages, autopilot/msgs.py): state x = [p (m, ENU), v (m/s, ENU),
q ([w, x, y, z], body FLU to ENU), omega (rad/s, body FLU)], 13 floats; thrusts in N per rotor in
PX4 quad-X motor order; time t in seconds of simulation time.

To add one: write a class with these members in autopilot/control/, and one line in
autopilot/controllers.py that says how to build it.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from autopilot.control.solver import Solution
from autopilot.msgs import ReferenceHorizon, frozen


@frozen
class Decision:
    thrusts: np.ndarray  # (4,) N per rotor, PX4 quad-X order: what to fly, before the rotor limits
    solution: Solution | None  # the NMPC's solve of this tick; None for a controller that solves nothing
    source: str  # what produced `thrusts`: the controller's name, or "lqr-fallback"
    force: np.ndarray  # (3,) N, ENU: the external force the controller assumed (zeros if none)
    change: str | None  # a hand-over worth an event ("NMPC back in control"), or None


class Controller(Protocol):
    name: str  # as in the registry and the log's /control/input
    preview_steps: int  # samples of the reference needed after now (0: no preview)
    preview_dt: float  # s between those samples

    def reset(self) -> None:
        """Forget everything learnt in flight: called at each takeoff."""

    def update(self, t: float, x: np.ndarray, reference: ReferenceHorizon) -> Decision:
        """One control tick: state x (13,) at time t, the reference from t on (preview_steps + 1 samples)."""

    def applied(self, x: np.ndarray, rotor_thrusts_n: np.ndarray) -> None:
        """The rotor thrusts the vehicle flew with after the limits, from state x, until the next tick."""
