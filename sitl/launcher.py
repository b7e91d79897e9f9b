"""`quadpilot fly` and `quadpilot sitl`: start the simulator and the autopilot as child processes.

Each run takes the first instance i whose ports (autopilot/mavlink/ports.py) are all free, so that
several flights can run side by side. `fly` itself is the ground station, on the instance's API port.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from autopilot import controllers
from autopilot.mavlink.ports import HOST, ports
from sitl.ground.mission_file import MissionFileError, load_mission
from sitl.tools import summary

MAX_INSTANCES = 64


class FlyError(RuntimeError):
    pass


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((HOST, port))
            return True
        except OSError:
            return False


def pick_instance(start: int = 0, count: int = 1) -> int:
    """The first instance i >= start such that i .. i+count-1 have all their ports free."""
    for i in range(start, start + MAX_INSTANCES):
        if all(_port_free(port) for k in range(count) for port in ports(i + k).all):
            return i
    raise FlyError(f"no {count} free instance(s) from {start} to {start + MAX_INSTANCES - 1}: each has one of "
                   f"its ports ({', '.join(f'{port}+i' for port in ports(0).all)}) taken")


def _numbered(path: str | None, system_id: int) -> str | None:
    """Vehicle 1 keeps the path; vehicle k > 1 writes beside it with "-k" before the suffix."""
    if path is None or system_id == 1:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}-{system_id}{p.suffix}"))


@dataclass
class Children:
    procs: list[subprocess.Popen]

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.procs)

    def stop(self, timeout: float = 10.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def start_children(instance: int, controller: str, speed: str, seed: int, log_path: str | None,
                   hold_on_ground: bool, gcs_targets: tuple[tuple[str, int], ...], metadata: dict[str, str],
                   sim_args: tuple[str, ...] = (), autopilot_args: tuple[str, ...] = ()) -> Children:
    py = [sys.executable, "-m", "sitl.cli"]
    pilot = py + ["autopilot", "--instance", str(instance), "--controller", controller,
                  "--gcs-targets", ",".join(f"{host}:{port}" for host, port in gcs_targets)]
    if log_path:
        pilot += ["--log", log_path]
    if hold_on_ground:
        pilot.append("--hold-on-ground")
    for key, value in metadata.items():
        pilot += ["--meta", f"{key}={value}"]
    if speed != "max":
        pilot.append("--realtime")
    pilot += list(autopilot_args)
    sim = py + ["sim", "--instance", str(instance), "--speed", speed, "--seed", str(seed), *sim_args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return Children([subprocess.Popen(pilot, env=env), subprocess.Popen(sim, env=env)])


def default_log_path(mission_path: Path, controller: str) -> str:
    Path("logs").mkdir(exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return str(Path("logs") / f"{stamp}-{mission_path.stem}-{controller}.mcap")


def build_solver(controller: str) -> None:
    """Compile the NMPC here, with progress, before the children start (they then load the cache)."""
    controllers.build_library(controller)


def fly(mission_path: str, log_path: str | None, controller: str, speed: str, seed: int,
        timeout_s: float, sim_args: tuple[str, ...] = (), autopilot_args: tuple[str, ...] = ()) -> int:
    # pymavlink's mavutil is slow to import; only the ground station needs it
    from sitl.ground.station import GcsError, GroundStation

    try:
        mission = load_mission(mission_path)
    except MissionFileError as exc:
        print(f"quadpilot fly: {exc}", file=sys.stderr)
        return 2
    log_path = log_path or default_log_path(Path(mission_path), controller)
    build_solver(controller)
    instance = pick_instance()
    api = ports(instance).api_address
    children = start_children(instance, controller, speed, seed, log_path, hold_on_ground=True,
                              gcs_targets=(api,),
                              metadata={"mission_file": str(mission_path), "seed": str(seed), "speed": speed,
                                        "sim_args": " ".join(sim_args)},
                              sim_args=sim_args, autopilot_args=autopilot_args)
    wall_start = time.monotonic()
    try:
        station = GroundStation(f"udpin:{api[0]}:{api[1]}", alive=children.alive)
        station.fly_mission(mission.items, timeout_s=timeout_s)
    except GcsError as exc:
        print(f"quadpilot fly: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("quadpilot fly: interrupted", file=sys.stderr)
        return 130
    finally:
        children.stop()
    wall = time.monotonic() - wall_start
    figures = summary.summarize(log_path)
    print(summary.format_summary(figures))
    print(f"wall time        {wall:8.1f} s")
    return 0


def sitl(speed: str, seed: int, log_path: str | None, controller: str, instance: int | None = None,
         params_path: str | None = None, vehicles: int = 1) -> int:
    """`vehicles` simulator/autopilot pairs on consecutive instances, as PX4's multi-instance SITL:
    vehicle k (system id k) on instance i+k-1, its API port 14540+i+k-1; all send QGC's telemetry to
    the first instance's QGC port (14550+i), where a ground station sees every system."""
    build_solver(controller)
    instance = pick_instance(count=vehicles) if instance is None else instance
    qgc = ports(instance).qgc_address
    # SIGTERM (a test, a service manager) stops the children as Ctrl-C does, instead of orphaning them.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    children = Children([])
    lines = []
    for k in range(vehicles):
        p, system_id = ports(instance + k), k + 1
        params = _numbered(params_path, system_id)
        # One vehicle keeps its MAV_SYS_ID parameter; a fleet is numbered 1..N.
        args = (("--system-id", str(system_id)) if vehicles > 1 else ()) + (("--params", params) if params else ())
        children.procs += start_children(instance + k, controller, speed, seed + k, _numbered(log_path, system_id),
                                         hold_on_ground=False, gcs_targets=(qgc, p.api_address),
                                         metadata={"seed": str(seed + k), "speed": speed},
                                         autopilot_args=args).procs
        lines.append(f"  vehicle {system_id}: instance {instance + k}, MAVSDK udpin://0.0.0.0:{p.api}, "
                     f"parameters {params or 'not kept'}")
    print(f"quadpilot sitl: {vehicles} vehicle(s) from instance {instance}; ground stations: QGC udp:{qgc[1]}, "
          f"MAVProxy --master=udpin:0.0.0.0:{qgc[1]}; Ctrl-C stops\n" + "\n".join(lines), flush=True)
    try:
        while children.alive():
            time.sleep(0.2)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        children.stop()
