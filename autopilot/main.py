"""`quadpilot autopilot`: builds the nodes and connects them; the flight logic is theirs.

Data flows one way, each stage a bus node publishing typed messages (autopilot/msgs.py):

  SimLink (mavlink/sim_link.py)   /vehicle/truth, /sensors/*            one lockstep step per HIL_SENSOR
  estimator (estimation/)         /estimator/state                      EKF, or the truth (--estimator truth)
  CommanderNode                   /vehicle/status, /mission/*, /events  arming, modes, mission progress
  NavigatorNode                   /reference/horizon, /reference        the control tick
  ControlNode (control/node.py)   /control/setpoint, /nmpc/*            the controller from the registry
  MixerNode                       /control/input, /actuator/command, /power   -> SimLink answers the step
  GcsLink (mavlink/gcs.py) serves ground stations; FlightLog (logging/) records every topic to MCAP.
"""

from __future__ import annotations

import json
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

from autopilot import airframe as af
from autopilot import controllers, loop
from autopilot.bus import Bus
from autopilot.commander import Commander
from autopilot.commander_node import CommanderNode
from autopilot.control import codegen, ocp
from autopilot.control.node import ControlNode
from autopilot.estimation.node import EstimatorNode
from autopilot.estimation.truth import TruthEstimator
from autopilot.failsafe import Failsafe
from autopilot.failure_injection import FailureInjector
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.land_detector import LandDetector
from autopilot.logging import live, run_info
from autopilot.logging.mavlink_log import MavlinkRecorder
from autopilot.mavlink.gcs import GcsLink
from autopilot.mavlink.link import Address, TcpLink, UdpLink, parse_endpoint
from autopilot.mavlink.ports import ports
from autopilot.mavlink.signing import KEY_FILE_NAME, SigningKeyError, create_key
from autopilot.mavlink.sim_link import SimLink
from autopilot.mixer import Mixer
from autopilot.mixer_node import MixerNode
from autopilot.navigator_node import NavigatorNode
from autopilot.params import CONTROLLER_PARAMS, ParamStore, nmpc_weights

ESTIMATORS = {"ekf": EstimatorNode, "truth": TruthEstimator}  # truth: the simulator's, for controller-only work


@dataclass(frozen=True)
class AutopilotConfig:
    sim: str = ports(0).sim_endpoint  # tcp:HOST:PORT connects to a listening simulator; udp:HOST:PORT listens
    gcs_bind: Address = ports(0).gcs_bind_address
    gcs_targets: tuple[Address, ...] = ports(0).gcs_targets
    onboard_targets: tuple[Address, ...] = (ports(0).api_address,)  # with PX4's onboard stream rates
    system_id: int | None = None  # MAVLink system id; None: the MAV_SYS_ID parameter
    controller: str = controllers.DEFAULT_CONTROLLER
    estimator: str = "ekf"
    control_rate_hz: float = 100.0  # the HPIPM/Riccati RTI takes ~0.15 ms: 100 Hz costs 1.5% of a core
    solver: str = codegen.DEFAULT_SOLVER
    disturbance_estimate: bool = True  # offset-free NMPC (control/disturbance.py)
    energy_weight: float = 0.0  # w_E of the NMPC's eq. 8 energy term (ocp.py); 0: the paper's tracking cost
    model_path: str | None = None  # an identified model (MODEL.json) for the NMPC; None: the airframe's
    realtime: bool = False  # paced by the wall clock: late solutions hand over to the fallback
    idle_realtime: bool = False  # paced by the wall clock while disarmed (quadpilot sim --idle-speed)
    log_path: str | None = None
    params_path: str | None = None  # parameter file; default params.json next to the log (none without a log)
    param_overrides: dict = field(default_factory=dict)  # name -> value for this run, over the file's
    signing_key: str | None = None  # MAVLink signing key file (signing.py); default beside the parameter file
    hold_on_ground: bool = False
    home: tuple[float, float, float] = DEFAULT_HOME
    metadata: dict = field(default_factory=dict)
    foxglove_port: int | None = None  # the live view's port (logging/live.py); None: no live view


def flight_stack(bus: Bus, config: AutopilotConfig, projection: LocalProjection, params: ParamStore,
                 library: codegen.Library | None, failures: FailureInjector | None = None):
    """The nodes from the estimator to the mixer on `bus`: everything but the links and the log.
    Returns (commander, estimator, control node)."""
    spec, period = controllers.spec(config.controller), 1.0 / config.control_rate_hz

    def build():
        ocp_config = ocp.with_params(controllers.ocp_config(config.controller, config.model_path), params)
        return spec.build(config.controller, controllers.Build(
            ocp_config, period, **nmpc_weights(params), library=library,
            disturbance_estimate=config.disturbance_estimate, energy_weight=config.energy_weight,
            deadline_ms=1e3 * period if config.realtime else None, params=params.values()))

    commander = Commander(projection, params)
    estimator = ESTIMATORS[config.estimator](bus, projection)
    failsafe = Failsafe(bus, params, projection)
    commander.arm_check = lambda: estimator.arm_check() or failsafe.arm_check()
    CommanderNode(bus, commander, LandDetector(af.QUADX_1KG), failsafe)
    control = ControlNode(bus, build, CONTROLLER_PARAMS, params)
    NavigatorNode(bus, period, control.controller.preview_steps, control.controller.preview_dt)
    MixerNode(bus, Mixer(af.QUADX_1KG), period, failures)
    return commander, estimator, control


class Autopilot:
    def __init__(self, config: AutopilotConfig, log=print):
        spec = controllers.spec(config.controller)
        if config.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {config.estimator!r}; choose from {sorted(ESTIMATORS)}")
        self.config, self.log, self._stop = config, log, False
        self.bus = bus = Bus()
        projection = LocalProjection(*config.home)
        ocp_config = controllers.ocp_config(config.controller, config.model_path)
        library = codegen.build_library(ocp_config, config.solver, log=log) if spec.solver else None
        params_path = config.params_path or (str(Path(config.log_path).with_name("params.json"))
                                             if config.log_path else None)
        self.params = params = ParamStore(path=params_path, warn=log, overrides=config.param_overrides)
        self.failures = FailureInjector(bus, params)
        self.commander, self.estimator, self.control = flight_stack(bus, config, projection, params, library,
                                                                    self.failures)
        scheme, address = parse_endpoint(config.sim)
        self.sim = SimLink(bus, TcpLink(address) if scheme == "tcp" else UdpLink(address), projection, params, log,
                           self.failures, truth_first=config.estimator == "truth")
        self.live = None if config.foxglove_port is None else live.serve(bus, projection, config.foxglove_port, log)
        self.flight_log = None
        if config.log_path:
            meta = {"controller": config.controller, "estimator": config.estimator, "solver": config.solver,
                    "control_rate_hz": str(config.control_rate_hz), "solver_cache_key": library.key if library else "",
                    "ocp": json.dumps(ocp_config.describe(), default=str), "model": config.model_path or "",
                    **{k: str(v) for k, v in config.metadata.items()}}
            files = {"autopilot": config, "ocp": ocp_config.describe(), "navigator": self.commander.nav_config,
                     "params": params.values()}
            self.flight_log, self._foxglove = run_info.start_log(config.log_path, bus, projection, meta, files,
                                                                 config.metadata.get("mission_file"))
        if config.system_id is not None:
            params.set("MAV_SYS_ID", config.system_id)
        system_id = int(params["MAV_SYS_ID"])
        key_path = config.signing_key or (str(Path(params_path).with_name(KEY_FILE_NAME)) if params_path else None)
        if config.signing_key and not Path(config.signing_key).exists():
            create_key(config.signing_key)
            log(f"autopilot: new signing key in {config.signing_key} (give it to the ground station)")
        self.gcs = GcsLink(bus, UdpLink(config.gcs_bind, system_id=system_id), list(config.gcs_targets),
                           self.commander, projection, sim_time=lambda: self.sim.time_s, log=log,
                           onboard=config.onboard_targets, system_id=system_id, signing_key=key_path,
                           failures=self.failures)
        if self.flight_log is not None:  # raw MAVLink of both links, stamped with sim time
            for name, link in (("sim", self.sim.link), ("gcs", self.gcs.link)):
                link.tap = MavlinkRecorder(self.flight_log, name, lambda: self.sim.time_s, self._foxglove.statustext)
        self.hold = (loop.GroundHold(self.sim, self.estimator.arm_check, lambda: self.commander.flying)
                     if config.hold_on_ground else None)

    def stop(self, *_):
        self._stop = True

    def run(self) -> int:
        cfg = self.config
        self.log(f"autopilot: {cfg.controller}, estimator {cfg.estimator}, control {cfg.control_rate_hz:g} Hz; "
                 f"simulator {cfg.sim} ({'connecting' if self.sim.stream else 'listening'}), GCS port {self.gcs.link.address[1]} -> "
                 + ", ".join(f"{h}:{p}" for h, p in cfg.gcs_targets)
                 + (f"; signing on (key {self.gcs.signing.path})" if self.gcs.signing.active else "")
                 + ("; paced by the simulator while disarmed: waits sleep then" if cfg.idle_realtime else ""))
        try:
            loop.run(self.sim, self.gcs, self.hold, lambda: self._stop,
                     after_step=self.flight_log.drain if self.flight_log is not None else lambda: None,
                     paced=lambda: cfg.realtime or (cfg.idle_realtime and not self.commander.armed))
        finally:
            if self.flight_log is not None:
                self.flight_log.close()
            self.sim.link.close()
            self.gcs.signing.close()
            self.gcs.link.close()
            if self.live is not None:
                self.live.close()
            self.log("autopilot: stopped" + (f", log {cfg.log_path}" if cfg.log_path else ""))
        return 0


def main(config: AutopilotConfig) -> int:
    try:
        pilot = Autopilot(config)
    except SigningKeyError as exc:
        print(f"quadpilot autopilot: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, pilot.stop)
    signal.signal(signal.SIGINT, pilot.stop)
    return pilot.run()
