"""The NMPC's fallback: a discrete LQR designed on the model linearised at hover.

Used for the ticks where the NMPC has no usable solution (failed, non-finite, or late in real time):
it needs no solver, so it always answers, and the NMPC takes over again as soon as it solves. It uses
the NMPC's own weights (hover.py), so the two controllers want the same thing and the hand-over is
smooth: the hover model of the 12 states other than q_w, errors in the reference's heading frame,
inputs the four rotor thrusts about hover, clipped to the rotor limits.
"""

from __future__ import annotations

import sys

import numpy as np

from autopilot.control import design_cache, hover, ocp


class HoverLqr:
    def __init__(self, config: ocp.OcpConfig, period_s: float,
                 state_weights=ocp.DEFAULT_STATE_WEIGHTS, input_weights=ocp.DEFAULT_INPUT_WEIGHTS):
        a, b, self.t_hover = hover.hover_model(config, period_s)
        q, r = hover.weights(config, state_weights, input_weights)
        self.gain = design_cache.cached("hover-lqr", {"a": a, "b": b, "q": q, "r": r},
                                        lambda: {"gain": _dlqr(a, b, q, r)}, [sys.modules[__name__]])["gain"]
        self.t_min, self.t_max = ocp.rotor_thrust_bounds(config)

    def rotor_thrusts(self, x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        """Rotor thrusts (N) for state x and reference state x_ref (13 each)."""
        err = hover.heading_frame_error(np.asarray(x, dtype=float), np.asarray(x_ref, dtype=float))
        return np.clip(self.t_hover - self.gain @ err, self.t_min, self.t_max)


def _dlqr(a, b, q, r) -> np.ndarray:
    import control  # seconds to import: only a process that designs (design_cache missed) pays it

    return np.asarray(control.dlqr(a, b, q, r)[0])
