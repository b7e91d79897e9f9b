"""The simulator's ground truth as the state estimate (`--estimator truth`), for controller-only
experiments: an estimator with the EKF node's interface (estimation/node.py) that is always converged.

On each `/sensors/imu` (the step's clock, as for the EKF) it republishes the step's `/vehicle/truth`
as `/estimator/state`."""

from __future__ import annotations

from autopilot.msgs import VehicleState


class TruthEstimator:
    def __init__(self, bus, _projection=None):  # the EKF node's signature; truth needs no projection
        self.bus = bus
        self.state: VehicleState | None = None
        bus.subscribe("/vehicle/truth", self._on_truth)
        bus.subscribe("/sensors/imu", self._on_imu)

    def arm_check(self) -> str | None:
        return None

    def _on_truth(self, _topic: str, truth: VehicleState) -> None:
        self.state = truth

    def _on_imu(self, _topic: str, _imu) -> None:
        if self.state is not None:
            self.bus.publish("/estimator/state", self.state)
