"""`quadpilot autopilot`: wiring and the main loop, nothing else.

One thread, driven by the simulator: every HIL_SENSOR is one step of sensors -> estimator ->
commander -> (every control period) navigator reference -> NMPC -> mixer -> HIL_ACTUATOR_CONTROLS,
each stage publishing its typed message on the bus, which the MCAP logger records. The GCS link is
served between steps, on wall-clock time.

`hold_on_ground` makes lockstep runs repeatable when a ground station drives them: GCS requests are
left waiting until the vehicle has settled for HOLD_AFTER_S of simulated time; from then on, while
it sits on the ground with nothing to fly, the autopilot stops answering the simulator (simulated
time stands still) until a takeoff or mission starts. How long the GCS took to upload and arm then
cannot change the flight.
"""

from __future__ import annotations

import dataclasses
import json
import select
import signal
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from autopilot import airframe as af
from autopilot.bus import Bus
from autopilot.commander import Commander
from autopilot.estimation.node import EstimatorNode
from autopilot.control import codegen, ocp
from autopilot.control.linear import LinearController
from autopilot.control.nmpc import NmpcController
from autopilot.control.solver import load_solver
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.logging import run_info
from autopilot.logging.flight_log import FlightLog
from autopilot.logging.foxglove import FoxgloveAdapter
from autopilot.logging.mavlink_log import MavlinkRecorder
from autopilot.mavlink import hil_bridge
from autopilot.mavlink.gcs import GcsLink
from autopilot.mavlink.link import Address, UdpLink
from autopilot.mixer import Mixer
from autopilot.params import NMPC_PARAMS, ParamStore, nmpc_weights
from autopilot.msgs import (ActuatorCommand, ControlInput, Event, MissionProgress, Power, Prediction, SolverStatus,
                            VehicleState)

# controller -> the model variant it is designed on (the baselines use the plain model's linearisation)
CONTROLLERS = {"nmpc": "plain", "nmpc-aero": "aero", "lqi": "plain", "hinf": "plain"}
BASELINES = ("lqi", "hinf")
ESTIMATORS = ("ekf", "truth")  # ekf: autopilot/estimation; truth: the simulator's, for controller-only work
ESTIMATOR_WAIT_S = 30.0  # sim time a held run waits for the estimator before it lets the GCS in anyway
HOLD_AFTER_S = 0.5  # sim time the vehicle settles on the ground before a hold may begin
IDLE_MOTOR_COMMAND = 0.1  # armed on the ground: props spin slowly, as PX4's idle


@dataclass(frozen=True)
class AutopilotConfig:
    sim_bind: Address = ("127.0.0.1", 4560)
    gcs_bind: Address = ("127.0.0.1", 18570)
    gcs_targets: tuple[Address, ...] = (("127.0.0.1", 14550), ("127.0.0.1", 14540))
    controller: str = "nmpc-aero"
    estimator: str = "ekf"
    control_rate_hz: float = 100.0  # the HPIPM/Riccati RTI takes ~0.15 ms: 100 Hz costs 1.5% of a core
    solver: str = codegen.DEFAULT_SOLVER
    disturbance_estimate: bool = True  # offset-free NMPC (control/disturbance.py)
    energy_weight: float = 0.0  # w_E of the NMPC's eq. 8 energy term (ocp.py); 0: the paper's tracking cost
    realtime: bool = False  # paced by the wall clock: late solutions hand over to the fallback
    log_path: str | None = None
    params_path: str | None = None  # parameter file; default params.json next to the log (none without a log)
    hold_on_ground: bool = False
    home: tuple[float, float, float] = DEFAULT_HOME
    metadata: dict = field(default_factory=dict)


class Autopilot:
    def __init__(self, config: AutopilotConfig, log=print):
        if config.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {config.controller!r}; choose from {sorted(CONTROLLERS)}")
        if config.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {config.estimator!r}; choose from {ESTIMATORS}")
        self.config = config
        self.log = log
        self.airframe = af.QUADX_1KG
        self.bus = Bus()
        self.projection = LocalProjection(*config.home)
        self.ocp_config = ocp.OcpConfig(variant=CONTROLLERS[config.controller], airframe=self.airframe)
        library = (None if config.controller in BASELINES
                   else codegen.build_library(self.ocp_config, config.solver, log=log))
        params_path = config.params_path or (str(Path(config.log_path).with_name("params.json"))
                                             if config.log_path else None)
        self.params = ParamStore(path=params_path, warn=log)
        self._library, self._weights_changed = library, False
        # NMPC weights are solver parameters set at construction: a change made on the ground takes
        # effect at the next takeoff (a new solver); one made in flight waits for the one after.
        self.params.subscribe(lambda name, _: setattr(self, "_weights_changed",
                                                      self._weights_changed or name in NMPC_PARAMS))
        self.controller = self._make_controller()
        self.mixer = Mixer(self.airframe)
        self.commander = Commander(self.projection, self.params)
        self.estimator = EstimatorNode(self.bus, self.projection) if config.estimator == "ekf" else None
        self.commander.arm_check = self._arm_check
        self.flight_log = None
        if config.log_path:
            meta = {"controller": config.controller, "estimator": config.estimator,
                    "control_rate_hz": str(config.control_rate_hz), "solver": config.solver,
                    "solver_cache_key": library.key if library else "",
                    "ocp": json.dumps(self.ocp_config.describe(), default=str)}
            meta.update({**run_info.run_metadata(), **{k: str(v) for k, v in config.metadata.items()}})
            self.flight_log = FlightLog(config.log_path, meta)
            self.flight_log.attach(self.bus)
            self.foxglove = FoxgloveAdapter(self.flight_log, self.projection, plan=lambda: self.commander.plan)
            self.foxglove.attach(self.bus)
            run_info.attach_run_files(self.flight_log, {"autopilot": config, "ocp": self.ocp_config.describe(),
                                      "navigator": self.commander.nav_config, "params": self.params.values()},
                                      config.metadata.get("mission_file"))
        self.sim = UdpLink(config.sim_bind)
        self.gcs_link = UdpLink(config.gcs_bind)
        if self.flight_log is not None:  # raw MAVLink of both links, stamped with sim time
            for name, link in (("sim", self.sim), ("gcs", self.gcs_link)):
                link.tap = MavlinkRecorder(self.flight_log, name, lambda: max(self._last_sensor_us, 0) * 1e-6,
                                           self.foxglove.statustext)
        self.gcs = GcsLink(self.gcs_link, list(config.gcs_targets), self.commander, self.projection,
                           on_mission=self._on_mission, log=log)
        self._stop = False
        self._truth: VehicleState | None = None
        self._precise_truth = False  # an ODOMETRY truth arrived: ignore the quantised HIL_STATE_QUATERNION
        self._state: VehicleState | None = None  # the controller's state: the estimate (or the truth)
        self._sensor_queue: list = []  # (topic, msg) from HIL_GPS / VISION_POSITION_ESTIMATE, for the next step
        self._sensor_last_t: dict[str, float] = {}
        self._last_sensor_us = -1
        self._last_reply = None
        self._pending = None
        self._next_control_t = 0.0
        self._motors = np.zeros(4)
        self._energy_eq8 = 0.0
        self._energy_j = 0.0
        self._was_flying = False
        self._reached_logged = 0
        self._last_progress = None
        self._last_arming = (False, False)

    def _make_controller(self):
        cfg = self.config
        if cfg.controller in BASELINES:
            return LinearController(self.ocp_config, cfg.controller, 1.0 / cfg.control_rate_hz,
                                    **nmpc_weights(self.params))
        solver = load_solver(self.ocp_config, self._library, **nmpc_weights(self.params),
                             energy_weight=cfg.energy_weight)
        cfg = self.config
        # In real time a solution later than a control period is not used; in lockstep time waits.
        deadline = 1e3 / cfg.control_rate_hz if cfg.realtime else None
        return NmpcController(solver, cfg.controller, 1.0 / cfg.control_rate_hz,
                              cfg.disturbance_estimate, deadline)

    def stop(self, *_):
        self._stop = True

    # -- events ---------------------------------------------------------------------------------
    def _on_mission(self, items) -> None:
        self.commander.set_mission(items)
        self._event("info", f"Mission accepted: {len(items)} items")
        if self.flight_log is not None:
            self.flight_log.add_attachment(
                f"mission-{len(items)}-items.json",
                json.dumps([dataclasses.asdict(it) for it in items]).encode(), "application/json")

    def _event(self, level: str, text: str) -> None:
        t = self._last_sensor_us * 1e-6 if self._last_sensor_us >= 0 else 0.0
        self.bus.publish("/events", Event(t, level, text))
        self.gcs.statustext(level, text)

    # -- the step -------------------------------------------------------------------------------
    def _arm_check(self) -> str | None:
        """The estimator's pre-arm check (commander.arm asks it): None when ready to fly."""
        return self.estimator.arm_check() if self.estimator is not None else None

    def _settled(self) -> bool:
        """A held run lets the GCS in once the vehicle has settled and the estimator converged."""
        t = self._last_sensor_us * 1e-6
        return t >= HOLD_AFTER_S and (self._arm_check() is None or t >= ESTIMATOR_WAIT_S)

    def _holding(self) -> bool:
        c = self.commander
        return self.config.hold_on_ground and not c.flying and self._settled()

    def _on_sim_message(self, msg) -> None:
        kind = msg.get_type()
        if kind == "ODOMETRY":  # the simulator's float-precision truth (sitl/sim.py)
            self._truth = hil_bridge.truth_from_odometry(msg)
            self._precise_truth = True
        elif kind == "HIL_STATE_QUATERNION" and not self._precise_truth:
            self._truth = hil_bridge.truth_from_hil_state(msg, self.projection)
        elif kind == "HIL_GPS":
            self._sensor_queue.append(("/sensors/gnss", hil_bridge.gnss_from_hil_gps(msg)))
        elif kind == "VISION_POSITION_ESTIMATE":
            self._sensor_queue.append(("/sensors/vision", hil_bridge.external_position_from_vision(msg)))
        elif kind == "HIL_SENSOR":
            if msg.time_usec == self._last_sensor_us and self._last_reply is not None:
                self.sim.send(self._last_reply, self._sim_addr)  # our answer was lost: say it again
            elif msg.time_usec > self._last_sensor_us:
                self._pending = msg

    def _step(self, sensor) -> None:
        t = sensor.time_usec * 1e-6
        bus, c = self.bus, self.commander
        self._publish_sensors(sensor)  # the estimator runs on /sensors/imu and publishes /estimator/state
        truth = self._truth
        if truth is not None:
            bus.publish("/vehicle/truth", truth)
        if self.estimator is None:
            self._state = truth
            if truth is not None:
                bus.publish("/estimator/state", truth)  # --estimator truth
        else:
            self._state = self.estimator.state
            for notice in self.estimator.drain_notices():
                self._event(notice.level, notice.text)
        state = self._state
        if state is not None:
            c.update(t, state)
        for notice in c.drain_notices():
            self._event(notice.level, notice.text)
        while self._reached_logged < len(c.reached):
            self._event("info", f"Mission item {c.reached[self._reached_logged]} reached")
            self._reached_logged += 1
        self._reached_logged = min(self._reached_logged, len(c.reached))

        progress = MissionProgress(t, c.mission_seq(), len(c.mission), c.phase())
        if (progress.seq, progress.total, progress.state) != self._last_progress:
            self._last_progress = (progress.seq, progress.total, progress.state)
            bus.publish("/mission/current", progress)
        # A tick is due by the clock, or at once when arming or flying changed (motors stop at touchdown).
        due = t + 1e-9 >= self._next_control_t or (c.armed, c.flying) != self._last_arming
        if due and state is not None:
            self._last_arming = (c.armed, c.flying)
            period = 1.0 / self.config.control_rate_hz
            self._next_control_t = t + period
            self._control(t, state, period)
        self._last_sensor_us = sensor.time_usec
        cmd = ActuatorCommand(t, tuple(float(u) for u in self._motors), c.armed)
        self._last_reply = hil_bridge.actuator_message(cmd, sensor.time_usec)
        self.sim.send(self._last_reply, self._sim_addr)

    def _publish_sensors(self, sensor) -> None:
        """This step's samples, the IMU last: GNSS and external position that came with it (once each,
        though the simulator may have re-sent them), then magnetometer and barometer if updated."""
        bus = self.bus
        for topic, msg in self._sensor_queue:
            if msg.t > self._sensor_last_t.get(topic, -1.0):
                self._sensor_last_t[topic] = msg.t
                bus.publish(topic, msg)
        self._sensor_queue.clear()
        for topic, msg in (("/sensors/mag", hil_bridge.mag_from_hil_sensor(sensor)),
                           ("/sensors/baro", hil_bridge.baro_from_hil_sensor(sensor))):
            if msg is not None:
                bus.publish(topic, msg)
        bus.publish("/sensors/imu", hil_bridge.imu_from_hil_sensor(sensor))

    def _control(self, t: float, state: VehicleState, period: float) -> None:
        bus, c = self.bus, self.commander
        if c.flying and c.plan is not None:
            if not self._was_flying:
                if self._weights_changed:
                    self._weights_changed = False
                    self.controller = self._make_controller()
                self.controller.reset()
            x = np.concatenate([state.position, state.velocity, state.quaternion, state.angular_velocity])
            decision = self.controller.update(t, x, c.plan)
            u = decision.u
            bus.publish("/reference", c.plan.reference(t))
            if decision.solution is not None:  # an NMPC tick (the linear baselines solve nothing)
                self._publish_solution(t, decision)
            if decision.change is not None:
                self._event("warning" if decision.source != "nmpc" else "info",
                            f"{decision.change} at t={t:.2f}s")
            mix = self.mixer.mix(u)
            speeds, self._motors = mix.rotor_speed_rad_s, mix.motor_commands
            self.controller.applied(x, self.airframe.k_thrust * speeds ** 2)
        else:
            idle = IDLE_MOTOR_COMMAND if c.armed else 0.0
            self._motors = np.full(4, idle)
            speeds = self._motors * self.airframe.rotor_speed_max_rad_s
            u = self.mixer.inputs_from_speeds(speeds)
        self._was_flying = c.flying
        bus.publish("/control/input", ControlInput(
            t, float(u[0]), (float(u[1]), float(u[2]), float(u[3])), tuple(float(w) for w in speeds),
            self.controller.name))
        bus.publish("/actuator/command", ActuatorCommand(t, tuple(float(m) for m in self._motors), c.armed))
        p_eq8, p_w = self.mixer.power(speeds)
        self._energy_eq8 += p_eq8 * period
        self._energy_j += p_w * period
        bus.publish("/power", Power(t, p_eq8, p_w, self._energy_eq8, self._energy_j))

    def _publish_solution(self, t: float, decision) -> None:
        sol = decision.solution
        self.bus.publish("/nmpc/status", SolverStatus(t, sol.solve_time_ms, sol.iterations, sol.status, sol.cost,
                                                      sol.qp, decision.source,
                                                      tuple(float(f) for f in decision.force)))
        self.bus.publish("/nmpc/prediction", Prediction(t, tuple(float(v) for v in sol.states[:, 0:3].ravel())))

    # -- the loop -------------------------------------------------------------------------------
    def run(self) -> int:
        cfg = self.config
        self.log(f"autopilot: {cfg.controller}, estimator {cfg.estimator}, control {cfg.control_rate_hz:g} Hz; "
                 f"simulator port {self.sim.address[1]}, GCS port {self.gcs_link.address[1]} -> "
                 + ", ".join(f"{h}:{p}" for h, p in cfg.gcs_targets))
        self._sim_addr = None
        try:
            while not self._stop:
                ready, _, _ = select.select([self.sim, self.gcs_link], [], [], 0.02)
                if self.sim in ready:
                    for msg, addr in self.sim.receive():
                        self._sim_addr = addr
                        self._on_sim_message(msg)
                # Until the hold begins, GCS requests wait in the socket buffer: every command of
                # a held run then acts at the same simulated instant.
                settling = cfg.hold_on_ground and not self._settled()
                if self.gcs_link in ready and not settling:
                    self.gcs.poll()
                else:
                    self.gcs.missions.poll()
                if self._pending is not None and not self._holding():
                    sensor, self._pending = self._pending, None
                    self._step(sensor)
                if not settling:  # a held run stays silent till then: `fly` waits for its first heartbeat
                    self.gcs.update(max(self._last_sensor_us, 0) * 1e-6, self._state, self._energy_j)
        finally:
            if self.flight_log is not None:
                self.flight_log.close()
            self.sim.close()
            self.gcs_link.close()
            self.log("autopilot: stopped" + (f", log {cfg.log_path}" if cfg.log_path else ""))
        return 0


def main(config: AutopilotConfig) -> int:
    pilot = Autopilot(config)
    signal.signal(signal.SIGTERM, pilot.stop)
    signal.signal(signal.SIGINT, pilot.stop)
    return pilot.run()
