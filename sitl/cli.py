"""The `quadpilot` command: one entry point, a subcommand per job."""

from __future__ import annotations

import argparse
import importlib
import sys

from autopilot.mavlink.ports import API, GCS_BIND, HOST, QGC, SIM, ports


def _positive_factor(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive factor of real time, not {text!r}")
    return value


def _speed(text: str) -> str:
    """'max' or a positive factor (_positive_factor's: NaN and inf are not), kept as the children's text."""
    if text != "max":
        try:
            _positive_factor(text)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"--speed must be 'max' or a positive factor, not {text!r}") from None
    return text


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, not {text!r}")
    return value


def _vector3(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, not {text!r}")
    return values


def _fault(text: str):
    from sitl.vehicle.sensors import Fault
    try:
        return Fault.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc))


def _sensor_options(p) -> None:
    from sitl.vehicle.sensors import DEFAULT_PROFILE, PROFILES
    p.add_argument("--sensors", choices=sorted(PROFILES), default=DEFAULT_PROFILE,
                   help=f"simulated sensor profile (default {DEFAULT_PROFILE}; sitl/vehicle/sensors.py)")
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="KIND@START[:DUR][=VALUE]",
                   help="scheduled sensor fault, sim time in s, e.g. gnss_dropout@30:5, gnss_bias@20:10=3,0,0 "
                        "(kinds: gnss_dropout gnss_stuck gnss_bias vision_dropout baro_stuck baro_bias "
                        "mag_stuck mag_bias); repeatable")


def _world_options(p) -> None:
    """--world, --wind, --turbulence: the simulated world (sitl/vehicle/world.py), for fly, sitl and sim."""
    from sitl.vehicle.wind import TURBULENCE
    from sitl.vehicle.world import DEFAULT_WORLD, WORLDS
    p.add_argument("--world", choices=sorted(WORLDS), default=DEFAULT_WORLD,
                   help=f"truth physics (default {DEFAULT_WORLD}): ideal = the NMPC's model exactly; realistic "
                        "adds rotor drag, ground effect, motor spread, battery sag and turbulence")
    p.add_argument("--wind", type=_vector3, default=(0.0, 0.0, 0.0), help="mean wind E,N,U in m/s")
    p.add_argument("--turbulence", choices=TURBULENCE,
                   help="Dryden turbulence (MIL-F-8785C) about the mean wind (default: light in the realistic "
                        "world, none in the ideal)")


def _world_args(args) -> tuple[str, ...]:
    """The world options as `quadpilot sim` arguments."""
    # --option=value, as a value may begin with "-" (a wind of -1,0,0)
    out = ("--world", args.world, f"--wind={','.join(map(str, args.wind))}")
    return out + (("--turbulence", args.turbulence) if args.turbulence else ())


def _model_option(p) -> None:
    p.add_argument("--model", metavar="MODEL.json",
                   help="an identified model for the NMPC (quadpilot identify): its mass, drag and rotor drag")


def _param(text: str) -> tuple[str, float]:
    """NAME=VALUE, checked against the parameter table (so a typo is refused before anything starts)."""
    from autopilot.params import ParamError, ParamStore
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ParamError(f"{text!r} is not NAME=VALUE")
        return name, ParamStore().check(name, float(value))
    except (ParamError, ValueError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _param_option(p) -> None:
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter's value for this run, over the parameter file's (which it does not "
                        "change), e.g. QP_TRAJ_TYPE=1; repeatable")


def _check_model(args) -> str | None:
    """The one-line refusal of a bad --model, before anything starts (None: fine or not given)."""
    if getattr(args, "model", None) is None:
        return None
    from autopilot.control.model import ModelFileError, load_model_file
    try:
        load_model_file(args.model)
    except ModelFileError as exc:
        return f"quadpilot {args.command}: {exc}"
    return None


def _world_metadata(args) -> dict[str, str]:
    """What the log records of the world (the flight summary prints it)."""
    from sitl.vehicle.world import WORLDS
    return {"world": args.world, "wind": ",".join(f"{v:g}" for v in args.wind),
            "turbulence": args.turbulence or WORLDS[args.world].turbulence, "model": args.model or ""}


def _push(text: str):
    from sitl.vehicle.sim import Push
    try:
        return Push.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc))


def _endpoints(text: str) -> list[tuple[str, int]]:
    out = []
    for part in filter(None, text.split(",")):
        host, _, port = part.rpartition(":")
        out.append((host or HOST, int(port)))
    return out


def _foxglove_option(p) -> None:
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve the flight live to Foxglove on ws://localhost:PORT (default 8765; needs the "
                        "live extra: pip install 'quadpilot[live]')")


def _sim_endpoint(text: str) -> str:
    from autopilot.mavlink.link import parse_endpoint
    try:
        parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc))
    return text


def _signing_option(p, text: str) -> None:
    p.add_argument("--signing-key", metavar="FILE", help=f"MAVLink 2 signing: {text} (README: Signing)")


def _home(text: str) -> tuple[float, float, float]:
    lat, lon, alt = _vector3(text)
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"--home is LAT,LON,ALT (degrees, degrees, m AMSL), not {text!r}")
    return lat, lon, alt


def parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line; with `command` (a subcommand's name), only that subcommand is built. Each
    builder imports what its options name (controllers, estimators, the tools): every flight starts
    a simulator and an autopilot through this parser, and building them all cost each about a second."""
    p = argparse.ArgumentParser(prog="quadpilot", description="NMPC quadrotor autopilot in the loop with a simulator")
    sub = p.add_subparsers(dest="command", required=True)
    for name, build in COMMANDS.items():
        if command in (name, None) or command not in COMMANDS:
            build(sub)
    return p


def _fly_parser(sub) -> None:
    from autopilot.controllers import CONTROLLERS, DEFAULT_CONTROLLER
    from autopilot.main import ESTIMATORS
    from sitl.vehicle.sim import IMU_CONVENTIONS

    fly = sub.add_parser("fly", help="fly a mission file in the built-in simulator and print a summary")
    fly.add_argument("mission", help="QGC .plan or QGC WPL 110 .waypoints file")
    fly.add_argument("--log", help="MCAP log path (default logs/<time>-<mission>-<controller>.mcap)")
    fly.add_argument("--controller", choices=sorted(CONTROLLERS), default=DEFAULT_CONTROLLER)
    fly.add_argument("--speed", type=_speed, default="max", help="'max' (lockstep, as fast as possible) or a factor of real time")
    fly.add_argument("--seed", type=int, default=0)
    fly.add_argument("--timeout", type=float, default=600.0, help="wall-clock seconds before giving up")
    fly.add_argument("--mass-scale", type=float, default=1.0, help="simulated vehicle's mass / the model's (model error)")
    _world_options(fly)
    _model_option(fly)
    _param_option(fly)
    fly.add_argument("--push", type=_push, action="append", default=[], metavar="T:FX,FY,FZ:DURATION",
                     help="an external force pulse on the simulated vehicle (s, N ENU, s); repeatable")
    fly.add_argument("--no-disturbance-estimate", action="store_true",
                     help="NMPC without its offset-free disturbance estimate (for comparison)")
    fly.add_argument("--energy-weight", type=float, default=0.0,
                     help="weight of the paper's eq. 8 energy in the NMPC cost (default 0: tracking only)")
    fly.add_argument("--instance", type=int, help="port offset i (default: the first free one)")
    _signing_option(fly, "the autopilot and this ground station sign with this key file (created if missing)")
    fly.add_argument("--sim-transport", choices=("tcp", "udp"), default="tcp",
                     help="the simulator link: tcp (PX4's default, the simulator listens) or udp")
    fly.add_argument("--imu", choices=IMU_CONVENTIONS, default="delta-v",
                     help="the simulator's accelerometer: delta-v (step mean) or instantaneous (Gazebo's, RotorPy's)")
    fly.add_argument("--estimator", choices=sorted(ESTIMATORS), default="ekf",
                     help="state source: the EKF on the simulated sensors, or the simulator's truth")
    _sensor_options(fly)
    _foxglove_option(fly)



def _sitl_parser(sub) -> None:
    from autopilot.controllers import CONTROLLERS, DEFAULT_CONTROLLER

    sitl = sub.add_parser("sitl", help="run simulator and autopilot for outside ground stations until Ctrl-C")
    sitl.add_argument("--speed", type=_speed, default="1",
                      help="a factor of real time, or 'max': lockstep as fast as possible while armed, real time "
                           "while disarmed (where ground stations connect and talk in wall-clock time)")
    sitl.add_argument("--seed", type=int, default=0)
    sitl.add_argument("--log")
    sitl.add_argument("--controller", choices=sorted(CONTROLLERS), default=DEFAULT_CONTROLLER)
    sitl.add_argument("--instance", type=int, help="port offset i (default: the first free one)")
    sitl.add_argument("--vehicles", type=_positive_int, default=1,
                      help="simulator/autopilot pairs, system ids 1..N on instances i..i+N-1 (PX4's multi-instance "
                           "ports: MAVSDK 14540+i+k, QGC 14550+i shared)")
    sitl.add_argument("--params", default="logs/params.json",
                      help="parameter file, kept across restarts (default logs/params.json)")
    _signing_option(sitl, "the autopilots' key file (created if missing)")
    _foxglove_option(sitl)
    _world_options(sitl)
    _model_option(sitl)



def _sim_parser(sub) -> None:
    from autopilot.geometry import DEFAULT_HOME
    from sitl.vehicle.sim import IMU_CONVENTIONS

    sim = sub.add_parser("sim", help="the simulator process alone")
    sim.add_argument("--instance", type=int, default=0, help=f"port offset i: listens on tcp:{HOST}:{SIM}+i")
    sim.add_argument("--sim", type=_sim_endpoint, metavar="tcp:HOST:PORT|udp:HOST:PORT",
                     help="the simulator link: tcp listens there for the autopilot (PX4's default, "
                          f"tcp:{HOST}:{SIM}+i); udp sends to an autopilot listening there")
    sim.add_argument("--imu", choices=IMU_CONVENTIONS, default="delta-v",
                     help="accelerometer: delta-v (the step's mean specific force, default) or instantaneous "
                          "(the specific force at the sample, as Gazebo's and RotorPy's)")
    sim.add_argument("--home", type=_home, default=DEFAULT_HOME, metavar="LAT,LON,ALT",
                     help="where the vehicle starts (default PX4 SITL's, %s)" % ",".join(map(str, DEFAULT_HOME)))
    sim.add_argument("--speed", type=_speed, default="max")
    sim.add_argument("--idle-speed", type=_positive_factor, metavar="F",
                     help="pace simulated time at F times real time while the autopilot is disarmed (default: --speed)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--rate", type=float, default=400.0, help="physics and IMU rate, Hz")
    sim.add_argument("--mass-scale", type=float, default=1.0, help="truth mass / model mass")
    sim.add_argument("--duration", type=float, help="stop after this much simulated time, s")
    _world_options(sim)
    sim.add_argument("--push", type=_push, action="append", default=[], metavar="T:FX,FY,FZ:DURATION",
                     help="an external force pulse (s, N ENU, s); repeatable")
    _sensor_options(sim)



def _autopilot_parser(sub) -> None:
    from autopilot.control.codegen import DEFAULT_SOLVER, SOLVERS
    from autopilot.controllers import CONTROLLERS, DEFAULT_CONTROLLER
    from autopilot.main import ESTIMATORS

    ap = sub.add_parser("autopilot", help="the autopilot process alone")
    ap.add_argument("--instance", type=int, default=0,
                    help=f"port offset i: simulator tcp:{HOST}:{SIM}+i, GCS bind {GCS_BIND}+i")
    ap.add_argument("--sim", type=_sim_endpoint, metavar="tcp:HOST:PORT|udp:HOST:PORT",
                    help="the simulator link: tcp connects to a listening simulator, retrying until it "
                         f"listens (PX4's default, tcp:{HOST}:{SIM}+i); udp listens there")
    ap.add_argument("--controller", choices=sorted(CONTROLLERS), default=DEFAULT_CONTROLLER)
    ap.add_argument("--estimator", choices=sorted(ESTIMATORS), default="ekf",
                    help="state source for the controller: ekf (autopilot/estimation, from the sensors) or "
                         "truth (the simulator's ground truth, for controller-only experiments)")
    ap.add_argument("--control-rate", type=float, default=100.0, help="Hz")
    ap.add_argument("--solver", choices=SOLVERS, default=DEFAULT_SOLVER, help="NMPC solver (see README)")
    ap.add_argument("--log", help="MCAP log path")
    ap.add_argument("--params", help="parameter file kept across restarts (default params.json next to --log)")
    _param_option(ap)
    _signing_option(ap, "the key file (created with a random key if missing; default: "
                        "mavlink-signing-key.bin beside the parameter file, once SETUP_SIGNING sets a key)")
    ap.add_argument("--gcs-targets", type=_endpoints, help="comma-separated host:port telemetry targets "
                    f"(default {HOST}:{QGC}+i,{HOST}:{API}+i)")
    ap.add_argument("--system-id", type=int, help="MAVLink system id (default: the MAV_SYS_ID parameter, 1)")
    ap.add_argument("--hold-on-ground", action="store_true",
                    help="freeze simulated time on the ground until a flight starts (repeatable lockstep runs)")
    ap.add_argument("--meta", action="append", default=[], help="key=value recorded in the log's metadata")
    ap.add_argument("--foxglove", type=int, metavar="PORT", help="serve the live view to Foxglove on this port")
    ap.add_argument("--no-disturbance-estimate", action="store_true",
                    help="NMPC without its offset-free disturbance estimate")
    ap.add_argument("--energy-weight", type=float, default=0.0,
                    help="weight of the paper's eq. 8 energy in the NMPC cost (default 0: tracking only)")
    _model_option(ap)
    ap.add_argument("--realtime", action="store_true",
                    help="the simulator is paced by the wall clock: an NMPC solution later than one control "
                         "period hands that tick to the LQR fallback")
    ap.add_argument("--idle-realtime", action="store_true",
                    help="the simulator is paced by the wall clock while disarmed (quadpilot sim --idle-speed): "
                         "waits for it then sleep rather than poll")


def _tool(module: str, function: str):
    """A tool's `add_*_parser(sub)`, imported when its subcommand is built."""
    return lambda sub: getattr(importlib.import_module(module), function)(sub)


def _gcs_parser(sub) -> None:
    from sitl.ground.station import DEFAULT_CONNECT, MODES

    gcs = sub.add_parser("gcs", help="ground-station commands for a running autopilot (ours or PX4)",
                         description="Exit codes: 0 done, 1 refused / no answer, 2 bad argument or file.")
    gsub = gcs.add_subparsers(dest="gcs_command", required=True)

    def command(name, help_text):
        c = gsub.add_parser(name, help=help_text)
        c.add_argument("--connect", default=DEFAULT_CONNECT,
                       help=f"pymavlink connection string (default {DEFAULT_CONNECT}, where the autopilot "
                            "sends QGC's telemetry)")
        _signing_option(c, "sign what is sent with this key file and take only signed messages")
        return c

    command("upload", "upload a mission file (.plan or .waypoints)").add_argument("mission")
    command("download", "download the mission into a QGC .plan").add_argument("output", help=".plan path to write")
    command("clear", "delete the mission")
    fly = command("fly", "upload a mission, arm, start, follow progress until landed (lands if the mission does not)")
    fly.add_argument("mission")
    fly.add_argument("--timeout", type=float, default=600.0, help="wall-clock seconds before giving up")
    command("status", "mode, armed, position, battery and energy, mission progress")
    command("arm", "arm the motors")
    command("disarm", "disarm the motors").add_argument("--force", action="store_true",
                                                        help="even in flight (the vehicle falls)")
    command("takeoff", "take off (arm first)").add_argument("--altitude", type=float,
                                                           help="m above home (default MIS_TAKEOFF_ALT)")
    command("mode", "switch flight mode").add_argument("mode", help=" | ".join(sorted(MODES)))
    goto = command("goto", "fly to a position and hold there (DO_REPOSITION, as MAVSDK's goto_location)")
    goto.add_argument("lat", type=float, help="degrees")
    goto.add_argument("lon", type=float, help="degrees")
    goto.add_argument("alt", type=float, help="m above home")
    goto.add_argument("--yaw", type=float, help="heading on arrival, degrees from north (default: kept)")
    goto.add_argument("--speed", type=float, help="m/s (default MPC_XY_CRUISE)")
    goto.add_argument("--timeout", type=float, default=60.0,
                      help="wall-clock seconds to wait for the arrival (0: return once accepted)")
    orbit = command("orbit", "circle a point (DO_ORBIT), facing its centre")
    orbit.add_argument("--radius", type=float, default=2.0, help="m; > 0 clockwise, < 0 counter-clockwise")
    orbit.add_argument("--speed", type=float, default=1.0, help="m/s along the circle")
    orbit.add_argument("--lat", type=float, help="centre, degrees (default: where the vehicle is)")
    orbit.add_argument("--lon", type=float)
    orbit.add_argument("--alt", type=float, help="m above home (default: the current altitude)")
    orbit.add_argument("--turns", type=float, help="full circles, then hold (default: until told otherwise)")
    offboard = command("offboard", "offboard control from this script: a square flown by position setpoints")
    offboard.add_argument("--size", type=float, default=2.0, help="side of the square, m (north, then east)")
    offboard.add_argument("--timeout", type=float, default=30.0, help="wall-clock seconds per corner")
    command("land", "land where the vehicle is")
    command("rtl", "return to launch and land")
    param = command("param", "read and write parameters")
    psub = param.add_subparsers(dest="param_command", required=True)
    psub.add_parser("list", help="every parameter and its value")
    psub.add_parser("get", help="one parameter").add_argument("name")
    pset = psub.add_parser("set", help="change a parameter (kept across restarts)")
    pset.add_argument("name")
    pset.add_argument("value", type=float)
    for sp in psub.choices.values():  # --connect after the subcommand too
        sp.add_argument("--connect", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        sp.add_argument("--signing-key", default=argparse.SUPPRESS, help=argparse.SUPPRESS)


# In `quadpilot --help`'s order. `gcs` alone needs neither CasADi nor the autopilot: scripted
# ground-station calls, one process each, would otherwise pay both (about 2 s of CPU a call).
COMMANDS = {"fly": _fly_parser, "sitl": _sitl_parser, "sim": _sim_parser, "autopilot": _autopilot_parser,
            "gcs": _gcs_parser, "review": _tool("sitl.tools.review", "add_review_parser"),
            "log": _tool("sitl.tools.review", "add_log_parser"), "bench": _tool("sitl.tools.bench", "add_bench_parser"),
            "campaign": _tool("sitl.tools.campaign", "add_campaign_parser"),
            "identify": _tool("sitl.tools.identify", "add_identify_parser")}


def fly_child_args(args) -> tuple[tuple[str, ...], tuple[str, ...], dict[str, str]]:
    """The simulator's and the autopilot's arguments for parsed `fly` options, and what the log records
    of the world (also `campaign`'s flights)."""
    # --option=value, as a value may begin with "-" (a wind of -1,0,0)
    sim_args = (f"--mass-scale={args.mass_scale}", *_world_args(args),
                *(f"--push={p.t_s}:{','.join(map(str, p.force_n))}:{p.duration_s}" for p in args.push))
    ap_args = ("--no-disturbance-estimate",) if args.no_disturbance_estimate else ()
    ap_args += ("--energy-weight", str(args.energy_weight))
    sim_args += ("--imu", getattr(args, "imu", "delta-v"), "--sensors", args.sensors,
                 *(f"--fault={f.spec}" for f in args.fault))
    ap_args += ("--estimator", args.estimator) + (("--model", args.model) if args.model else ())
    ap_args += tuple(f"--param={name}={value!r}" for name, value in getattr(args, "param", ()))
    ap_args += ("--foxglove", str(args.foxglove)) if getattr(args, "foxglove", None) is not None else ()
    return sim_args, ap_args, _world_metadata(args)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser(argv[0] if argv else None).parse_args(argv)
    if hasattr(args, "func"):  # subcommands that carry their handler (review, log, bench)
        return args.func(args)
    refusal = _check_model(args)
    if refusal:
        print(refusal, file=sys.stderr)
        return 2
    if args.command == "fly":
        from sitl.launcher import fly
        return fly(args.mission, args.log, args.controller, args.speed, args.seed, args.timeout,
                   *fly_child_args(args), transport=args.sim_transport, instance=args.instance,
                   signing_key=args.signing_key)
    if args.command == "sitl":
        from sitl.launcher import sitl
        return sitl(args.speed, args.seed, args.log, args.controller, instance=args.instance,
                    params_path=args.params, foxglove_port=args.foxglove, sim_args=_world_args(args),
                    model_path=args.model, vehicles=args.vehicles, signing_key=args.signing_key)
    if args.command in ("sim", "autopilot"):
        from sitl.tools.sampler import start_if_asked

        start_if_asked(args.command)  # `quadpilot bench sitl` asks, through the environment
    if args.command == "sim":
        from sitl.vehicle.sim import SimConfig, main as sim_main
        return sim_main(SimConfig(link=args.sim or ports(args.instance).sim_endpoint, imu=args.imu,
                                  home=args.home, rate_hz=args.rate,
                                  speed=None if args.speed == "max" else float(args.speed),
                                  idle_speed=args.idle_speed, seed=args.seed,
                                  mass_scale=args.mass_scale, duration_s=args.duration, wind=args.wind,
                                  world=args.world, turbulence=args.turbulence,
                                  pushes=tuple(args.push),
                                  sensors=args.sensors, faults=tuple(args.fault)))
    if args.command == "autopilot":
        from autopilot.main import AutopilotConfig, main as ap_main
        p = ports(args.instance)
        meta = dict(kv.split("=", 1) for kv in args.meta if "=" in kv)
        return ap_main(AutopilotConfig(sim=args.sim or p.sim_endpoint, gcs_bind=p.gcs_bind_address,
                                       gcs_targets=tuple(args.gcs_targets or p.gcs_targets),
                                       onboard_targets=(p.api_address,), system_id=args.system_id,
                                       controller=args.controller,
                                       estimator=args.estimator, control_rate_hz=args.control_rate, solver=args.solver,
                                       disturbance_estimate=not args.no_disturbance_estimate,
                                       energy_weight=args.energy_weight, model_path=args.model,
                                       realtime=args.realtime, idle_realtime=args.idle_realtime,
                                       log_path=args.log, params_path=args.params, signing_key=args.signing_key,
                                       param_overrides=dict(args.param), hold_on_ground=args.hold_on_ground, metadata=meta,
                                       foxglove_port=args.foxglove))
    if args.command == "gcs":
        from sitl.ground.station import run
        return run(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
