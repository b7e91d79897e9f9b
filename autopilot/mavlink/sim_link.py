"""The simulator link, as PX4's simulator_mavlink: HIL messages in, one lockstep step at a time;
HIL_ACTUATOR_CONTROLS out; HEARTBEAT at 1 Hz.

Transport (link.py): TCP, the autopilot connecting to a listening simulator and retrying until it
listens (PX4's default, what Gazebo classic, jMAVSim and RotorPy expect), or UDP, the autopilot
listening. Only the connected simulator is obeyed. Over UDP anyone can send to the port, so a sender
must show it is a lockstep simulator before it is one: its HIL_SENSOR is answered (with the latest
command, the disarmed zeros of the first step) but not stepped, and the first sender to send the
next step after that answer becomes the simulator (one that only repeats a step never does). What
it sent meanwhile other than HIL_SENSOR (its fixes, state and origin) is then taken, so the flight
starts at its second step, whoever else was sending. Another sender may take
over once the simulator has been silent for PEER_TIMEOUT_S; frames from anyone else are counted
(`foreign_frames`) and reported on `/events`, never acted on.

Each HIL_SENSOR is one step of simulated time. The messages that came with it are turned into typed
messages (hil_bridge.py: frames converted there) and published in this order: `/vehicle/truth` (when
an estimator reads it; see Truth below), the step's GNSS and external position (each once: a simulator may re-send a step whose answer it did not
get), then magnetometer and barometer, and `/sensors/imu` last, which is the estimator's clock.
Everything downstream runs inside that publication. The step's answer is its `/actuator/command`,
sent with the step's time the moment it is published (as PX4's simulator_mavlink sends on each
actuator_outputs): what the chain does after the command (the log's records, what the next tick
needs) runs while the simulator steps. A step without a new command (three of four at 100 Hz
control) is answered with the latest once the chain is done. Of the steps a simulator that does not wait
(RotorPy waits 10 ms of wall time) sent meanwhile, only the newest is stepped. A HIL_SENSOR of a
step already answered means the
answer was lost: it is sent again, unchanged.

Sensors the simulator does not send (only accel and gyro, say) are synthesised from its
HIL_STATE_QUATERNION (estimation/synthetic.py, PX4's SENS_EN_*SIM). Every sample, real or synthesised,
passes the injected failures (failure_injection.py: MAV_CMD_INJECT_FAILURE) on its way to the bus.
Home is the first position fix, real or synthesised: the shared projection is moved there before the
fix is published. A fix whose height is imprecise (a standard receiver) does not start the
estimator's height, which starts at 0 where the vehicle stands (estimation/node.py, PX4's baro height
reference): the truth's heights are then taken from there too, or the log would carry that fix's
height error (metres) as an offset.

Truth, for the log and `--estimator truth` only (the EKF never reads it: then it is worked out and
published after the step's answer, `truth_first=False`): the simulator's
HIL_STATE_QUATERNION, with body rates from the step's gyro; or, when the simulator sends them (ours
does), LOCAL_POSITION_NED + ATTITUDE_QUATERNION from its GPS_GLOBAL_ORIGIN, at float precision.
"""

from __future__ import annotations

import time
from collections import deque

from autopilot.estimation.node import PRECISE_HEIGHT_M
from autopilot.estimation.synthetic import SyntheticSensors
from autopilot.geometry import LocalProjection
from autopilot.mavlink import hil_bridge
from autopilot.mavlink.link import Address
from autopilot.msgs import ActuatorCommand, Event, VehicleState

HEARTBEAT_PERIOD_S = 1.0
PEER_TIMEOUT_S = 2.0  # wall clock: a UDP simulator silent this long may be replaced by a new one
HIL_SENSOR_BARO = hil_bridge.mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE
CANDIDATES_MAX = 8  # UDP senders tried as the simulator at once; more are foreign
CANDIDATE_FRAMES = 64  # frames kept from each (a step is about six)


class _Candidate:
    """A UDP sender not yet the simulator: the step it was answered, what it sent besides."""

    def __init__(self):
        self.answered: int | None = None
        self.frames: deque = deque(maxlen=CANDIDATE_FRAMES)


class SimLink:
    def __init__(self, bus, link, projection: LocalProjection, params, log=print, failures=None,
                 truth_first: bool = True):
        self.bus = bus
        self.truth_first = truth_first  # /vehicle/truth before the sensors (an estimator reads it), or after the answer
        self.failures = failures  # a FailureInjector, or None
        self.link = link
        self.projection = projection
        self.log = log
        self.stream = hasattr(link, "maintain")  # TCP: the connection is the simulator
        self.peer: Address | None = None
        self.foreign_frames = 0
        self._foreign_from: dict[Address, int] = {}
        self._candidates: dict[Address, _Candidate] = {}
        self._peer_heard = 0.0
        self._connected = False
        self._next_heartbeat = 0.0
        self.time_usec = -1  # the last step published
        # The newest HIL_SENSOR not yet stepped. A simulator that does not wait for the answer (RotorPy
        # gives up after 10 ms and flies that step at zero thrust) may send the next step before this
        # one is done: the older one is then dropped, not stepped. Its answer would come too late to
        # be its own (RotorPy takes the first answer waiting as the current step's), and stepping
        # every one in turn, slower than the simulator, would fly on ever older sensors.
        self._waiting = None
        self._state = None  # the latest HIL_STATE_QUATERNION
        self._local = self._attitude = None  # the latest LOCAL_POSITION_NED, ATTITUDE_QUATERNION
        self._origin: tuple[int, int, int] | None = None  # GPS_GLOBAL_ORIGIN (degE7, degE7, mm)
        self._origin_key, self._origin_local = None, None  # what _origin_enu projected, and where to
        self.home_set = False
        self._datum: float | None = 0.0  # the truth's height where the frame's is 0 (None: take the next)
        self.synthetic = SyntheticSensors(params)
        self._queue: list = []  # (topic, msg) of hil_bridge.SENSOR_MESSAGES, for the next step
        self._last_t: dict[str, float] = {}
        self._reply = None
        self._answering: int | None = None  # the step's time while its chain runs and it is not answered yet
        self._command = ActuatorCommand(0.0, (0.0, 0.0, 0.0, 0.0), False)
        self._actuator = hil_bridge.actuator_fields(self._command)  # the answer's payload but its time, per command
        self._events: list[tuple[str, str]] = []  # said at the next step (they carry simulated time)
        bus.subscribe("/actuator/command", self._on_command)

    @property
    def time_s(self) -> float:
        return max(self.time_usec, 0) * 1e-6

    @property
    def step_waiting(self) -> bool:
        return self._waiting is not None

    def fileno(self) -> int:
        return self.link.fileno()

    # -- connection -----------------------------------------------------------------------------
    def service(self) -> None:
        """Every loop turn: connect (TCP, retrying), and the 1 Hz heartbeat."""
        connected = self.link.maintain() if self.stream else self.peer is not None
        now = time.monotonic()
        if connected and not self._connected:
            where = f"tcp:{self.link.peer[0]}:{self.link.peer[1]}" if self.stream else f"udp:{self.peer[0]}:{self.peer[1]}"
            self.log(f"autopilot: simulator connected on {where}")
            self._next_heartbeat = now
        elif self._connected and not connected:
            self.log("autopilot: simulator disconnected; waiting for it again")
        self._connected = connected
        if connected and now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            self.link.send(hil_bridge.heartbeat(self._command.armed), self.peer)

    def receive(self) -> None:
        now = time.monotonic()
        received = self.link.receive(views=True)  # fields are all it reads
        if self.stream:  # the connection is the simulator
            if received:
                self.peer, self._peer_heard = received[-1][1], now
            for msg, _ in received:
                self._on_message(msg)
            return
        for msg, addr in received:
            if addr != self.peer:
                if self.peer is not None and now - self._peer_heard <= PEER_TIMEOUT_S:
                    self._foreign(addr)
                    continue
                if not self._try(msg, addr):
                    continue
            self._peer_heard = now
            self._on_message(msg)

    def _try(self, msg, addr: Address) -> bool:
        """UDP, no live simulator: True when this frame makes `addr` the simulator (see the top)."""
        cand = self._candidates.get(addr)
        if cand is None:
            if len(self._candidates) >= CANDIDATES_MAX:
                self._foreign(addr)
                return False
            cand = self._candidates[addr] = _Candidate()
        if msg.get_type() != "HIL_SENSOR":
            cand.frames.append(msg)
            return False
        if cand.answered is None or msg.time_usec <= cand.answered:
            cand.answered = msg.time_usec
            self.link.send_payloads(hil_bridge.actuator_message(self._actuator, msg.time_usec), addr)
            return False
        self.peer = addr
        self._candidates.clear()
        for held in cand.frames:
            self._on_message(held)
        return True

    def _foreign(self, addr: Address) -> None:
        self.foreign_frames += 1
        n = self._foreign_from[addr] = self._foreign_from.get(addr, 0) + 1
        if n in (1, 10, 100, 1000, 10000):
            self._events.append(("warning", f"Simulator link: {n} frame{'s' * (n > 1)} from {addr[0]}:{addr[1]}, "
                                            "not the simulator, ignored"))

    # -- one step -------------------------------------------------------------------------------
    def step(self) -> None:
        """Publish the waiting step's messages and answer it."""
        sensor, self._waiting = self._waiting, None
        bus, t = self.bus, sensor.time_usec * 1e-6
        fixes, self._queue = self._queue, []
        synthetic = ()
        state = self._state
        if state is not None:
            if sensor.fields_updated & hil_bridge.HIL_SENSOR_MAG:
                self.synthetic.heard("mag", t)
            if sensor.fields_updated & HIL_SENSOR_BARO:
                self.synthetic.heard("baro", t)
            synthetic = self.synthetic.sample(state.time_usec * 1e-6, lambda: hil_bridge.synthetic_truth(state))
            if synthetic:
                fixes = fixes + [(topic, msg) for topic, msg in synthetic if topic == "/sensors/gnss"]
        if not self.home_set:
            self._set_home(fixes)
        if self._events:
            for level, text in self._events:
                bus.publish("/events", Event(t, level, text))
            self._events.clear()
        if self.truth_first:
            self._publish_truth(sensor, t)
        for topic, msg in fixes:
            if msg.t > self._last_t.get(topic, -1.0):
                self._last_t[topic] = msg.t
                self._publish_sample(topic, msg)
        for topic, msg in synthetic:
            if topic != "/sensors/gnss":
                self._publish_sample(topic, msg)
        for topic, sample in (("/sensors/mag", hil_bridge.mag_from_hil_sensor(sensor)),
                              ("/sensors/baro", hil_bridge.baro_from_hil_sensor(sensor))):
            if sample is not None:  # the converters know which fields this step updated
                self._publish_sample(topic, sample)
        self.time_usec = self._answering = sensor.time_usec
        self._publish_sample("/sensors/imu", hil_bridge.imu_from_hil_sensor(sensor))
        if self._answering is not None:  # no command this step
            self._answer()
        if not self.truth_first:
            self._publish_truth(sensor, t)

    def _publish_truth(self, sensor, t: float) -> None:
        truth = self._truth(sensor, t)
        if truth is not None:
            self.bus.publish("/vehicle/truth", truth)

    def _answer(self) -> None:
        self._reply = hil_bridge.actuator_message(self._actuator, self._answering)
        self._answering = None
        self.link.send_payloads(self._reply, self.peer)

    def _publish_sample(self, topic: str, msg) -> None:
        if self.failures is not None and self.failures.failures:  # nearly always none injected
            msg = self.failures.sensor(topic, msg)
        if msg is not None:
            self.bus.publish(topic, msg)

    def _set_home(self, fixes) -> None:
        for topic, fix in fixes:
            if topic == "/sensors/gnss" and fix.fix_type >= 3:
                self.projection.reset(fix.lat_deg, fix.lon_deg, fix.alt_m)
                self.home_set = True
                if not fix.epv_m <= PRECISE_HEIGHT_M:  # nan: no accuracy, not precise either
                    self._datum = None
                self._events.append(("info", f"Home set from the first position fix: {fix.lat_deg:.7f}, "
                                             f"{fix.lon_deg:.7f}, {fix.alt_m:.2f} m"))
                return

    def _truth(self, sensor, t: float) -> VehicleState | None:
        if self._local is not None and self._attitude is not None and self._origin is not None:
            origin = self._origin_enu()
            if self._datum is None:  # this step's height is the frame's 0
                self._datum = hil_bridge.precise_truth(t, self._local, self._attitude, origin).position[2]
            return hil_bridge.precise_truth(t, self._local, self._attitude, origin, self._datum)
        if self._state is None:
            return None
        truth = hil_bridge.truth_from_hil_state(self._state, self.projection,
                                                hil_bridge.imu_from_hil_sensor(sensor).gyro_rad_s)
        if self._datum is None:
            self._datum = truth.position[2]
        if self._datum:
            x, y, z = truth.position
            truth = VehicleState(truth.t, (x, y, z - self._datum), truth.velocity, truth.quaternion,
                                 truth.angular_velocity)
        return truth

    def _origin_enu(self):
        """GPS_GLOBAL_ORIGIN in the local frame, projected again only when it or home moved (not every step)."""
        p = self.projection
        key = (self._origin, p.lat_deg, p.lon_deg, p.alt_m)
        if key != self._origin_key:
            lat, lon, alt = self._origin
            self._origin_key = key
            self._origin_local = tuple(float(v) for v in p.to_enu(lat * 1e-7, lon * 1e-7, alt * 1e-3))
        return self._origin_local

    def _on_command(self, _topic: str, cmd: ActuatorCommand) -> None:
        self._command = cmd
        self._actuator = hil_bridge.actuator_fields(cmd)
        if self._answering is not None:  # the step's command: its answer
            self._answer()

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HIL_STATE_QUATERNION":
            self._state = msg
        elif kind == "LOCAL_POSITION_NED":
            self._local = msg
        elif kind == "ATTITUDE_QUATERNION":
            self._attitude = msg
        elif kind == "GPS_GLOBAL_ORIGIN":
            self._origin = (msg.latitude, msg.longitude, msg.altitude)
        elif kind in hil_bridge.SENSOR_MESSAGES:
            topic, convert = hil_bridge.SENSOR_MESSAGES[kind]
            sample = convert(msg)
            self._queue.append((topic, sample))
            self.synthetic.heard("gnss", sample.t)
        elif kind == "HIL_SENSOR":
            if msg.time_usec == self.time_usec and self._reply is not None:
                self.link.send_payloads(self._reply, self.peer)  # our answer was lost: say it again
            elif msg.time_usec > (self._waiting.time_usec if self._waiting is not None else self.time_usec):
                self._waiting = msg

