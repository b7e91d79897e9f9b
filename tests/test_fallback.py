"""The NMPC node's failure policy: a tick without a usable solution is flown by the hover LQR, and the
NMPC takes over again at its next good solution. Failures are injected around the real solver."""

from __future__ import annotations

import dataclasses

import numpy as np

from autopilot.control import codegen, ocp, solver
from autopilot.control.nmpc import NmpcController
from autopilot.navigator import Plan
from sitl.tools import closed_loop

CONFIG = ocp.OcpConfig()
FAILING_TICKS = range(40, 240)  # 2 s on the LQR alone: long enough to show it holds the vehicle


class Injected:
    """The real compiled solver, with its answer marked failed on chosen ticks."""

    def __init__(self, inner):
        self.inner, self.tick = inner, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, *args):
        sol = self.inner.solve(*args)
        self.tick += 1
        if self.tick - 1 in FAILING_TICKS:
            return dataclasses.replace(sol, status="non_finite", thrusts=np.full(4, np.nan))
        return sol


def test_lqr_flies_the_failed_ticks_and_the_nmpc_takes_back_over():
    inner = solver.load_solver(CONFIG, codegen.build_library(CONFIG))
    controller = NmpcController(Injected(inner), "nmpc-aero", 0.01)
    # Facing north, as every flight starts: the LQR is designed at yaw 0 and must hold at any heading.
    plan = Plan([], {}, 0.0, (1.0, 0.0, 2.0), np.pi / 2)  # hold 1 m east of where the vehicle hovers
    sources, changes = [], []
    for k, tick in enumerate(closed_loop.fly(controller, plan, CONFIG.airframe, (0.0, 0.0, 2.0), np.pi / 2, 400)):
        d = tick.decision
        assert np.all(np.isfinite(d.thrusts))  # the failed solution's NaN never reaches the motors
        sources.append(d.source)
        if d.change:
            changes.append((k, d.change))
    assert [i for i, s in enumerate(sources) if s == "lqr-fallback"] == list(FAILING_TICKS)
    assert changes == [(40, "NMPC non_finite: LQR fallback engaged"), (240, "NMPC back in control")]
    assert controller.fallback_ticks == len(FAILING_TICKS) and controller.handovers == 2
    assert np.linalg.norm(tick.x[:3] - [1.0, 0.0, 2.0]) < 0.02  # and it got there (by the last tick)
