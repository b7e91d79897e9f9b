"""The simulator link: HIL messages in, one lockstep step at a time; HIL_ACTUATOR_CONTROLS out.

Each HIL_SENSOR is one step of simulated time. The messages that came with it are turned into typed
messages (hil_bridge.py: frames converted there) and published in this order: `/vehicle/truth`, the
step's GNSS and external position (each once: the simulator re-sends a step whose answer it did
not get), magnetometer and barometer if updated, and `/sensors/imu` last, which is the estimator's
clock. Everything downstream (estimator, commander, navigator, controller, mixer) runs inside that
publication; the step's answer is then the latest `/actuator/command`, sent with the step's time.

A HIL_SENSOR of a step already answered means the answer was lost: it is sent again, unchanged.
The simulator's float-precision truth (ODOMETRY, sitl/vehicle's) is preferred to the quantised
HIL_STATE_QUATERNION once it has been seen.
"""

from __future__ import annotations

from autopilot.geometry import LocalProjection
from autopilot.mavlink import hil_bridge
from autopilot.mavlink.link import Address, UdpLink
from autopilot.msgs import ActuatorCommand, VehicleState


class SimLink:
    def __init__(self, bus, link: UdpLink, projection: LocalProjection):
        self.bus = bus
        self.link = link
        self.projection = projection
        self.peer: Address | None = None
        self.time_usec = -1  # the last step published
        self._pending = None  # the next step's HIL_SENSOR
        self._truth: VehicleState | None = None
        self._precise_truth = False
        self._queue: list = []  # (topic, msg) of hil_bridge.SENSOR_MESSAGES, for the next step
        self._last_t: dict[str, float] = {}
        self._reply = None
        self._command = ActuatorCommand(0.0, (0.0, 0.0, 0.0, 0.0), False)
        bus.subscribe("/actuator/command", self._on_command)

    @property
    def time_s(self) -> float:
        return max(self.time_usec, 0) * 1e-6

    @property
    def step_waiting(self) -> bool:
        return self._pending is not None

    def fileno(self) -> int:
        return self.link.fileno()

    def receive(self) -> None:
        for msg, addr in self.link.receive():
            self.peer = addr
            self._on_message(msg)

    def step(self) -> None:
        """Publish the waiting step's messages and answer it."""
        sensor, self._pending = self._pending, None
        bus = self.bus
        if self._truth is not None:
            bus.publish("/vehicle/truth", self._truth)
        for topic, msg in self._queue:
            if msg.t > self._last_t.get(topic, -1.0):
                self._last_t[topic] = msg.t
                bus.publish(topic, msg)
        self._queue.clear()
        for topic, msg in (("/sensors/mag", hil_bridge.mag_from_hil_sensor(sensor)),
                           ("/sensors/baro", hil_bridge.baro_from_hil_sensor(sensor))):
            if msg is not None:
                bus.publish(topic, msg)
        self.time_usec = sensor.time_usec
        bus.publish("/sensors/imu", hil_bridge.imu_from_hil_sensor(sensor))
        self._reply = hil_bridge.actuator_message(self._command, sensor.time_usec)
        self.link.send(self._reply, self.peer)

    def _on_command(self, _topic: str, cmd: ActuatorCommand) -> None:
        self._command = cmd

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        if kind == "ODOMETRY":
            self._truth = hil_bridge.truth_from_odometry(msg)
            self._precise_truth = True
        elif kind == "HIL_STATE_QUATERNION" and not self._precise_truth:
            self._truth = hil_bridge.truth_from_hil_state(msg, self.projection)
        elif kind in hil_bridge.SENSOR_MESSAGES:
            topic, convert = hil_bridge.SENSOR_MESSAGES[kind]
            self._queue.append((topic, convert(msg)))
        elif kind == "HIL_SENSOR":
            if msg.time_usec == self.time_usec and self._reply is not None:
                self.link.send(self._reply, self.peer)  # our answer was lost: say it again
            elif msg.time_usec > self.time_usec:
                self._pending = msg
