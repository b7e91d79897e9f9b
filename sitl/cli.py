"""The `quadpilot` command: one entry point, a subcommand per job."""

from __future__ import annotations

import argparse
import sys


def _speed(text: str) -> str:
    if text != "max":
        try:
            if float(text) <= 0:
                raise ValueError
        except ValueError:
            raise argparse.ArgumentTypeError(f"--speed must be 'max' or a positive factor, not {text!r}")
    return text


def _endpoints(text: str) -> list[tuple[str, int]]:
    out = []
    for part in filter(None, text.split(",")):
        host, _, port = part.rpartition(":")
        out.append((host or "127.0.0.1", int(port)))
    return out


def parser() -> argparse.ArgumentParser:
    from autopilot.control.codegen import DEFAULT_SOLVER, SOLVERS
    from autopilot.main import CONTROLLERS, ESTIMATORS

    p = argparse.ArgumentParser(prog="quadpilot", description="NMPC quadrotor autopilot in the loop with a simulator")
    sub = p.add_subparsers(dest="command", required=True)

    fly = sub.add_parser("fly", help="fly a mission file in the built-in simulator and print a summary")
    fly.add_argument("mission", help="QGC .plan or QGC WPL 110 .waypoints file")
    fly.add_argument("--log", help="MCAP log path (default logs/<time>-<mission>-<controller>.mcap)")
    fly.add_argument("--controller", choices=sorted(CONTROLLERS), default="nmpc-aero")
    fly.add_argument("--speed", type=_speed, default="max", help="'max' (lockstep, as fast as possible) or a factor of real time")
    fly.add_argument("--seed", type=int, default=0)
    fly.add_argument("--timeout", type=float, default=600.0, help="wall-clock seconds before giving up")

    sitl = sub.add_parser("sitl", help="run simulator and autopilot for outside ground stations until Ctrl-C")
    sitl.add_argument("--speed", type=_speed, default="1")
    sitl.add_argument("--seed", type=int, default=0)
    sitl.add_argument("--log")
    sitl.add_argument("--controller", choices=sorted(CONTROLLERS), default="nmpc-aero")

    sim = sub.add_parser("sim", help="the simulator process alone")
    sim.add_argument("--instance", type=int, default=0, help="port offset: sends to the autopilot on 4560+i")
    sim.add_argument("--speed", type=_speed, default="max")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--rate", type=float, default=400.0, help="physics and IMU rate, Hz")
    sim.add_argument("--mass-scale", type=float, default=1.0, help="truth mass / model mass")
    sim.add_argument("--duration", type=float, help="stop after this much simulated time, s")

    ap = sub.add_parser("autopilot", help="the autopilot process alone")
    ap.add_argument("--instance", type=int, default=0, help="port offset i: simulator 4560+i, GCS bind 18570+i")
    ap.add_argument("--controller", choices=sorted(CONTROLLERS), default="nmpc-aero")
    ap.add_argument("--estimator", choices=ESTIMATORS, default="truth",
                    help="state source for the controller (only 'truth' so far: the simulator's ground truth)")
    ap.add_argument("--control-rate", type=float, default=100.0, help="Hz")
    ap.add_argument("--solver", choices=SOLVERS, default=DEFAULT_SOLVER, help="NMPC solver (see README)")
    ap.add_argument("--log", help="MCAP log path")
    ap.add_argument("--gcs-targets", type=_endpoints, help="comma-separated host:port telemetry targets "
                    "(default 127.0.0.1:14550+i,127.0.0.1:14540+i)")
    ap.add_argument("--hold-on-ground", action="store_true",
                    help="freeze simulated time on the ground until a flight starts (repeatable lockstep runs)")
    ap.add_argument("--meta", action="append", default=[], help="key=value recorded in the log's metadata")

    gcs = sub.add_parser("gcs", help="ground-station scripts")
    gsub = gcs.add_subparsers(dest="gcs_command", required=True)
    up = gsub.add_parser("upload", help="upload a mission file to a running autopilot")
    up.add_argument("mission")
    up.add_argument("--connect", default="udpin:0.0.0.0:14550", help="pymavlink connection string")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.command == "fly":
        from sitl.launcher import fly
        return fly(args.mission, args.log, args.controller, args.speed, args.seed, args.timeout)
    if args.command == "sitl":
        from sitl.launcher import sitl
        return sitl(args.speed, args.seed, args.log, args.controller)
    if args.command == "sim":
        from sitl.sim import SimConfig, SIM_PORT, main as sim_main
        return sim_main(SimConfig(autopilot=("127.0.0.1", SIM_PORT + args.instance), rate_hz=args.rate,
                                  speed=None if args.speed == "max" else float(args.speed), seed=args.seed,
                                  mass_scale=args.mass_scale, duration_s=args.duration))
    if args.command == "autopilot":
        from autopilot.main import AutopilotConfig, main as ap_main
        i = args.instance
        targets = args.gcs_targets or [("127.0.0.1", 14550 + i), ("127.0.0.1", 14540 + i)]
        meta = dict(kv.split("=", 1) for kv in args.meta if "=" in kv)
        return ap_main(AutopilotConfig(sim_bind=("127.0.0.1", 4560 + i), gcs_bind=("127.0.0.1", 18570 + i),
                                       gcs_targets=tuple(targets), controller=args.controller,
                                       estimator=args.estimator, control_rate_hz=args.control_rate, solver=args.solver,
                                       log_path=args.log, hold_on_ground=args.hold_on_ground, metadata=meta))
    if args.command == "gcs" and args.gcs_command == "upload":
        from sitl.gcs import upload_file
        return upload_file(args.connect, args.mission)
    return 2


if __name__ == "__main__":
    sys.exit(main())
