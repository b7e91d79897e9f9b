"""`quadpilot fly` and `quadpilot sitl`: start the simulator and the autopilot as child processes.

Each run takes the first instance i whose ports (autopilot/mavlink/ports.py) are all free and claimed
by no other run (claimed_instance), so that several flights can run side by side. `fly` itself is the
ground station, on the instance's API port.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from autopilot import controllers
from autopilot.estimation import ekf
from autopilot.mavlink.ports import HOST, ports
from autopilot.mavlink.signing import SigningKeyError, create_key, load_key
from sitl.ground.mission_file import MissionFileError, load_mission
from sitl.tools import summary
from sitl.vehicle import dynamics

MAX_INSTANCES = 64
# One lock file per port number: a run claims its ports here before its children bind them.
CLAIMS_DIR = Path(tempfile.gettempdir()) / f"quadpilot-ports-{os.getuid()}"


class FlyError(RuntimeError):
    pass


def usable_cores() -> int:
    """The cores this process may run on: its affinity, or os.cpu_count() where there is none (macOS)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _port_free(port: int) -> bool:
    """Free for UDP and for TCP: the simulator link is TCP by default, the others UDP."""
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind((HOST, port))
            except OSError:
                return False
    return True


def _tcp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((HOST, port))
            return True
        except OSError:
            return False


def foxglove_port_error(autopilot_args: tuple[str, ...]) -> str | None:
    """Why the live view asked for in `autopilot_args` (--foxglove PORT) cannot be served, if it cannot."""
    if "--foxglove" not in autopilot_args:
        return None
    port = int(autopilot_args[autopilot_args.index("--foxglove") + 1])
    return None if _tcp_port_free(port) else f"the Foxglove live view's port {port} is taken; pick another"


def signing_key_error(path: str | None) -> str | None:
    """Why an existing signing key file cannot be used, if it cannot (a missing one is created)."""
    if path is None or not Path(path).exists():
        return None
    try:
        load_key(path)
    except SigningKeyError as exc:
        return str(exc)
    return None


def _claim(numbers: set[int]) -> list[int] | None:
    """Exclusive locks on the lock files of `numbers` (their fds), or None if another process holds one."""
    CLAIMS_DIR.mkdir(exist_ok=True)
    fds = []
    for number in sorted(numbers):
        fd = os.open(CLAIMS_DIR / f"{number}.lock", os.O_RDWR | os.O_CREAT, 0o600)
        fds.append(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            _release(fds)
            return None
    return fds


def _release(fds: list[int]) -> None:
    for fd in fds:
        os.close(fd)  # closing drops the flock


@contextlib.contextmanager
def claimed_instance(start: int = 0, count: int = 1):
    """The first instance i >= start such that i .. i+count-1 have all their ports free, claimed for the
    block. Free ports alone do not do: the children bind them only once started, so two runs picking at
    once would both take i; and PX4's numbering overlaps (instance i's QGC port is instance i+10's API
    port) while nothing need bind the QGC port. So a run claims every port number of its instances (an
    flock per number, which the kernel drops when the process dies) and no other run takes one of them."""
    for i in range(start, start + MAX_INSTANCES):
        numbers = {port for k in range(count) for port in ports(i + k).all}
        fds = _claim(numbers)
        if fds is None:
            continue
        if all(_port_free(port) for port in numbers):
            break
        _release(fds)
    else:
        raise FlyError(f"no {count} free instance(s) from {start} to {start + MAX_INSTANCES - 1}: each has one "
                       f"of its ports ({', '.join(f'{port}+i' for port in ports(0).all)}) taken or claimed")
    try:
        yield i
    finally:
        _release(fds)


def _instance(instance: int | None, start: int, count: int = 1):
    """The caller's instance as given (its ports are the caller's business), or a claimed free one."""
    return claimed_instance(start, count) if instance is None else contextlib.nullcontext(instance)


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


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:
    """In a child, before exec: SIGTERM this process when its parent dies, so that a launcher killed
    outright (a campaign worker lost, kill -9) leaves no simulator or autopilot holding its ports."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def start_children(instance: int, controller: str, speed: str, seed: int, log_path: str | None,
                   hold_on_ground: bool, gcs_targets: tuple[tuple[str, int], ...], metadata: dict[str, str],
                   sim_args: tuple[str, ...] = (), autopilot_args: tuple[str, ...] = (),
                   transport: str = "tcp", stdout=None, idle_speed: str | None = None) -> Children:
    """`transport`: the simulator link, tcp (PX4's default: the simulator listens) or udp. `idle_speed`:
    the simulator's pace while the autopilot is disarmed (None: `speed` throughout)."""
    py = [sys.executable, "-m", "sitl.cli"]
    link = ("--sim", f"udp:{HOST}:{ports(instance).sim}") if transport == "udp" else ()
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
    elif idle_speed is not None:
        pilot.append("--idle-realtime")
    pilot += [*autopilot_args, *link]
    sim = py + ["sim", "--instance", str(instance), "--speed", speed, "--seed", str(seed), *sim_args, *link]
    if idle_speed is not None:
        sim += ["--idle-speed", idle_speed]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return Children([subprocess.Popen(pilot, env=env, stdout=stdout, preexec_fn=_die_with_parent),
                     subprocess.Popen(sim, env=env, stdout=stdout, preexec_fn=_die_with_parent)])


def default_log_path(mission_path: Path, controller: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return str(Path("logs") / f"{stamp}-{mission_path.stem}-{controller}.mcap")


def build_solver(controller: str, model_path: str | None = None) -> None:
    """Compile the NMPC, the EKF and the simulator's truth dynamics here, with progress, before the
    children start (they then load the cache)."""
    controllers.build_library(controller, model_path=model_path)
    ekf.library()
    dynamics.library()


def fly_mission(mission_path: str, log_path: str, controller: str, speed: str, seed: int, timeout_s: float,
                sim_args: tuple[str, ...] = (), autopilot_args: tuple[str, ...] = (),
                metadata: dict[str, str] | None = None, instance_start: int = 0, out=sys.stdout,
                transport: str = "tcp", instance: int | None = None, signing_key: str | None = None) -> dict:
    """Fly one mission file on a fresh simulator/autopilot pair at the first free instance from
    `instance_start`; the flight's figures (sitl.tools.summary) plus wall_s and instance.
    `signing_key`: the autopilot and the ground station sign with it (a new random key if missing).
    Raises MissionFileError for a bad file and FlyError when the flight fails."""
    # pymavlink's mavutil is slow to import; only the ground station needs it
    from sitl.ground.station import GcsError, GroundStation

    mission = load_mission(mission_path)
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)  # only once the mission is known good
    if signing_key is not None:
        if not Path(signing_key).exists():
            create_key(signing_key)
        autopilot_args = (*autopilot_args, "--signing-key", signing_key)
    metadata = metadata or {}
    build_solver(controller, metadata.get("model") or None)
    with _instance(instance, instance_start) as instance:
        api = ports(instance).api_address
        children = start_children(instance, controller, speed, seed, log_path, hold_on_ground=True,
                                  gcs_targets=(api,),
                                  metadata={"mission_file": str(mission_path), "seed": str(seed), "speed": speed,
                                            "sim_args": " ".join(sim_args), **metadata},
                                  sim_args=sim_args, autopilot_args=autopilot_args, transport=transport)
        wall_start = time.monotonic()
        station = None
        try:
            station = GroundStation(f"udpin:{api[0]}:{api[1]}", alive=children.alive, out=out, signing_key=signing_key)
            station.fly_mission(mission.items, timeout_s=timeout_s)
        except GcsError as exc:
            raise FlyError(str(exc)) from exc
        finally:
            children.stop()
            if station is not None:  # frees the API port for the next flight of a long-lived caller
                if station.dropped:
                    station.say(f"ground station: {station.dropped} received frames dropped (damaged, or unsigned "
                                "or badly signed)")
                station.conn.close()
    return summary.summarize(log_path) | {"wall_s": time.monotonic() - wall_start, "instance": instance}


def fly(mission_path: str, log_path: str | None, controller: str, speed: str, seed: int,
        timeout_s: float, sim_args: tuple[str, ...] = (), autopilot_args: tuple[str, ...] = (),
        metadata: dict[str, str] | None = None, transport: str = "tcp", instance: int | None = None,
        signing_key: str | None = None) -> int:
    if (error := foxglove_port_error(autopilot_args) or signing_key_error(signing_key)) is not None:
        print(f"quadpilot fly: {error}", file=sys.stderr)
        return 2
    log_path = log_path or default_log_path(Path(mission_path), controller)
    try:
        figures = fly_mission(mission_path, log_path, controller, speed, seed, timeout_s, sim_args, autopilot_args,
                              metadata, transport=transport, instance=instance, signing_key=signing_key)
    except MissionFileError as exc:
        print(f"quadpilot fly: {exc}", file=sys.stderr)
        return 2
    except FlyError as exc:
        print(f"quadpilot fly: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("quadpilot fly: interrupted", file=sys.stderr)
        return 130
    print(summary.format_summary(figures))
    print(f"wall time        {figures['wall_s']:8.1f} s")
    return 0


def sitl(speed: str, seed: int, log_path: str | None, controller: str, instance: int | None = None,
         params_path: str | None = None, foxglove_port: int | None = None, sim_args: tuple[str, ...] = (),
         model_path: str | None = None, vehicles: int = 1, signing_key: str | None = None) -> int:
    """`vehicles` simulator/autopilot pairs on consecutive instances, as PX4's multi-instance SITL:
    vehicle k (system id k) on instance i+k-1, its API port 14540+i+k-1; all send QGC's telemetry to
    the first instance's QGC port (14550+i), where a ground station sees every system."""
    common = ("--model", model_path) if model_path else ()
    live = ("--foxglove", str(foxglove_port)) if foxglove_port is not None else ()  # the first vehicle's
    if (error := foxglove_port_error(live) or signing_key_error(signing_key)) is not None:
        print(f"quadpilot sitl: {error}", file=sys.stderr)
        return 2
    if signing_key is not None and not Path(signing_key).exists():
        create_key(signing_key)  # here, not by each vehicle's autopilot: all of them get the one key
    build_solver(controller, model_path)
    with _instance(instance, 0, vehicles) as instance:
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
            args += common + (live if k == 0 else ()) + (("--signing-key", signing_key) if signing_key else ())
            children.procs += start_children(instance + k, controller, speed, seed + k, _numbered(log_path, system_id),
                                             hold_on_ground=False, gcs_targets=(qgc, p.api_address),
                                             metadata={"seed": str(seed + k), "speed": speed,
                                                       "sim_args": " ".join(sim_args)},
                                             sim_args=sim_args, autopilot_args=args,
                                             # on the ground, disarmed, real time: a ground station
                                             # connects and talks in wall-clock time, and full speed
                                             # there would burn a core on seconds nobody flies
                                             idle_speed="1" if speed == "max" else None).procs
            lines.append(f"  vehicle {system_id}: instance {instance + k}, MAVSDK udpin://0.0.0.0:{p.api}, "
                         f"parameters {params or 'not kept'}")
        print(f"quadpilot sitl: {vehicles} vehicle(s) from instance {instance}; ground stations: QGC udp:{qgc[1]}, "
              f"MAVProxy --master=udpin:0.0.0.0:{qgc[1]}"
              + (f"; Foxglove ws://localhost:{foxglove_port}" if foxglove_port is not None else "")
              + "; Ctrl-C stops\n" + "\n".join(lines), flush=True)
        try:
            while children.alive():
                time.sleep(0.2)
            return 1
        except KeyboardInterrupt:
            return 0
        finally:
            children.stop()
