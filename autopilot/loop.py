"""The autopilot's loop: one thread serving the simulator link (lockstep, data-driven) and the
ground-station link (wall clock) in turn.

Each simulator step runs the whole chain inside SimLink.step() (see sim_link.py); the GCS link is
served between steps. `GroundHold` makes lockstep runs repeatable when a ground station drives them:
GCS requests are left waiting in the socket buffer until the vehicle has settled for
HOLD_AFTER_S of simulated time and the estimator converged; from then on, while the vehicle sits on
the ground with nothing to fly, steps are not answered (simulated time stands still) until a takeoff
or mission starts. How long the GCS took to upload and arm then cannot change the flight.
Waits poll while the simulator answers quickly (link.Waiter): lockstep at full speed is a ping-pong;
not while it is paced (--realtime; --idle-realtime while disarmed), when they would only spin away a
core: between two bursts of a paced simulator's steps each wait polled its 2 ms out before it slept.
"""

from __future__ import annotations

from typing import Callable

from autopilot.mavlink.gcs import GcsLink
from autopilot.mavlink.link import Waiter
from autopilot.mavlink.sim_link import SimLink

ESTIMATOR_WAIT_S = 30.0  # sim time a held run waits for the estimator before it lets the GCS in anyway
HOLD_AFTER_S = 0.5  # sim time the vehicle settles on the ground before a hold may begin


class GroundHold:
    def __init__(self, sim: SimLink, arm_check: Callable[[], str | None], flying: Callable[[], bool]):
        self.sim, self.arm_check, self.flying = sim, arm_check, flying
        self._gcs_in_at: float | None = None  # the simulated time the GCS was first let in

    def gcs_in(self) -> bool:
        """Whether GCS requests are served: from the first moment the vehicle settled on, for good.
        An estimator that complains later (a fix lost in flight) must not silence the ground station's
        link; only a simulator that starts again from an earlier time closes it again."""
        t = self.sim.time_s
        if self._gcs_in_at is None or t < self._gcs_in_at:
            self._gcs_in_at = t if self.settled() else None
        return self._gcs_in_at is not None

    def settled(self) -> bool:
        t = self.sim.time_s if self.sim.time_usec >= 0 else -1.0
        # the clock first: past ESTIMATOR_WAIT_S the estimator's answer (asked every loop turn) cannot matter
        return t >= HOLD_AFTER_S and (t >= ESTIMATOR_WAIT_S or self.arm_check() is None)

    def holding(self) -> bool:
        return not self.flying() and self.settled()


def run(sim: SimLink, gcs: GcsLink, hold: GroundHold | None, stopped: Callable[[], bool],
        after_step: Callable[[], None] = lambda: None, paced: Callable[[], bool] = lambda: False) -> None:
    """Serve both links until stopped(). after_step() is work that can wait until a step is answered
    (the log's encoding): it then runs while the simulator computes the next step, not before.
    `paced()`: the simulator keeps the wall clock's time now, so waits for it sleep."""
    waiter = Waiter()
    gcs_fd = gcs.link.fileno()
    while not stopped():
        sim.service()
        # Descriptors, not the links: select() would ask each link's fileno() at every poll of a wait.
        # The simulator's changes when its TCP connection does (service() reconnects).
        sim_fd = sim.fileno()
        ready = waiter.wait([sim_fd, gcs_fd], 0.02, poll=not paced())
        if sim_fd in ready:
            sim.receive()
        # Until the hold begins, GCS requests wait in the socket buffer: every command of a held
        # run then acts at the same simulated instant.
        settling = hold is not None and not hold.gcs_in()
        if gcs_fd in ready and not settling:
            gcs.poll()
        else:
            gcs.missions.poll()
        if sim.step_waiting and not (hold is not None and hold.holding()):
            sim.step()
            after_step()
        if not settling:  # a held run stays silent till then: `fly` waits for its first heartbeat
            gcs.update()
