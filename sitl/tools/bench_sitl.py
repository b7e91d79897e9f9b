"""`quadpilot bench sitl`: how fast the lockstep loop runs, and where each simulated second goes.

Flies the square at --speed max in three configurations as `quadpilot fly` does (two processes,
MAVLink over UDP, lockstep, the ground station uploading and starting the mission):

  default      EKF on the rtk sensors, full MCAP log
  truth        --estimator truth --sensors ideal, full MCAP log
  truth-nolog  --estimator truth --sensors ideal, no log

Per configuration, --flights flights give the real-time factor (simulated time / wall time spent
stepping, from the simulator's own count: the steps the autopilot holds on the ground while the
ground station uploads are left out; the median over the flights). One more flight, with the
sampling profiler of sitl/tools/sampler.py in both children, gives per process the wall
milliseconds per simulated second in each category of sampler.py (socket wait without the held
time). The profiler is kept out of the timed flights because it slows a flight by a tenth or more
now that a step is short; its shares of the profiled flight's wall time are applied to the timed
flights' wall time, so a breakdown adds up to what the factor says. Figures from a shared machine
are noisy: compare runs made one right after the other. The host's figures come first (`host`): its
cores, its load average before and after, and the CPU time of a fixed piece of pure-Python work, by
which factors from two machines compare (the same code flew the square at 12.4x in one round and at
5.5x in another, on 2-core machines of the same kind).
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from autopilot import controllers, mission as m
from autopilot.mavlink.ports import ports
from sitl import launcher
from sitl.ground.mission_file import bundled, load_mission
from sitl.tools import summary
from sitl.tools.sampler import ENV, OUTSIDE

MISSION = "square.plan"
CONFIGS = {
    "default": {"sim": ("--sensors", "rtk"), "autopilot": ("--estimator", "ekf"), "log": True},
    "truth": {"sim": ("--sensors", "ideal"), "autopilot": ("--estimator", "truth"), "log": True},
    "truth-nolog": {"sim": ("--sensors", "ideal"), "autopilot": ("--estimator", "truth"), "log": False},
}
_STOPPED = re.compile(r"sim: stopped at t = ([\d.]+) s; ([\d.]+) s of wall time stepping .*?, ([\d.]+) s held")
_PACED = re.compile(r"paced x[\d.]+: [\d.]+ s windows x([\d.]+) to x([\d.]+), (\d+) of (\d+) short")


class BenchError(RuntimeError):
    pass


def fly_once(config: str, work: Path, first_instance: int, timeout_s: float = 600.0, items=None,
             watch=None, speed: str = "max", profiled: bool = False) -> dict:
    """One flight of the square (or of `items`) in `config` at `speed` (max or a factor); its figures,
    with the sampler's breakdown if `profiled`. watch(children), if given, runs in a thread while it flies."""
    from sitl.ground.station import GcsError, GroundStation  # slow import, only needed here

    spec = CONFIGS[config]
    controller = controllers.DEFAULT_CONTROLLER
    log_path = str(work / f"{config}.mcap") if spec["log"] else None
    profile = work / f"{config}-profile"
    out_path = work / f"{config}{'-profiled' if profiled else ''}.out"
    if profiled:
        os.environ[ENV] = str(profile)
    try:
        with launcher.claimed_instance(first_instance) as instance, open(out_path, "w") as out:
            api = ports(instance).api_address
            wall_start = time.monotonic()
            children = launcher.start_children(instance, controller, speed, 0, log_path, hold_on_ground=True,
                                               gcs_targets=(api,), metadata={"bench": f"sitl {config}"},
                                               sim_args=spec["sim"], autopilot_args=spec["autopilot"],
                                               stdout=out)
            if watch is not None:
                threading.Thread(target=watch, args=(children,), daemon=True).start()
            try:
                station = GroundStation(f"udpin:{api[0]}:{api[1]}", alive=children.alive, out=out)
                station.fly_mission(items or load_mission(bundled(MISSION)).items, timeout_s=timeout_s)
            except GcsError as exc:
                raise BenchError(f"{config}: the flight failed: {exc} (see {out_path})") from exc
            finally:
                children.stop()
            fly_wall = time.monotonic() - wall_start
    finally:
        os.environ.pop(ENV, None)
    stopped = _STOPPED.search(out_path.read_text())
    if stopped is None:
        raise BenchError(f"{config}: the simulator did not report its stepping time (see {out_path})")
    sim_s, stepping_s, held_s = map(float, stopped.groups())
    row = {"config": config, "rtf": sim_s / stepping_s, "wall_s": stepping_s, "sim_s": sim_s,
           "fly_wall_s": fly_wall, "held_s": held_s, "rmse_m": None, "solve_ms_total": None,
           "breakdown_ms_per_sim_s": {}}
    paced = _PACED.search(out_path.read_text())
    if paced is not None:  # --speed F: the factor over each 10 s window of simulated time
        low, high, short, windows = paced.groups()
        row["windows"] = {"min": float(low), "max": float(high), "short": int(short), "count": int(windows)}
    for role in ("sim", "autopilot") if profiled else ():
        try:
            seconds = json.loads((profile / f"{role}.json").read_text())["seconds"]
        except (OSError, ValueError, KeyError) as exc:
            raise BenchError(f"{config}: no profile from the {role} ({exc})") from exc
        seconds.pop(OUTSIDE, None)
        if "socket wait" in seconds:
            seconds["socket wait"] = max(0.0, seconds["socket wait"] - held_s)
        row["breakdown_ms_per_sim_s"][role] = {k: 1e3 * v / sim_s for k, v in sorted(seconds.items())}
    if log_path and not profiled:  # the profiled flight gives only its breakdown
        figures = summary.summarize(log_path)
        row["rmse_m"] = figures.get("rmse_m")
        if figures.get("solve_ms_mean") is not None:
            row["solve_ms_total"] = figures["solve_ms_mean"] * figures["solver_ticks"]
    return row


def reference_ms(repeats: int = 7) -> float:
    """The least CPU time, in ms, of `repeats` runs of a fixed piece of pure-Python work: calls, a small
    tuple, float arithmetic and a dict, 300,000 times over (what a step's Python is made of). The least,
    as timeit advises: on a shared machine it was 96 to 160 ms from one minute to the next."""
    def work() -> float:
        seen, total = {}, 0.0
        for i in range(300_000):
            key = (i & 63, i & 7)
            seen[key] = seen.get(key, 0.0) + i * 0.5
            total += abs(seen[key] - total) * 1e-9
        return total

    times = []
    collecting = gc.isenabled()
    gc.disable()  # the collector's passes would time whatever else this process holds, not the machine
    try:
        for _ in range(repeats):
            start = time.process_time()
            work()
            times.append(1e3 * (time.process_time() - start))
    finally:
        if collecting:
            gc.enable()
    return min(times)


def host_figures(when: str = "before") -> dict:
    """The host's cores, and its load average and reference_ms() now, under "..._before" or "..._after"."""
    return {"cores": launcher.usable_cores(), f"load_1min_{when}": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            f"reference_ms_{when}": reference_ms()}


def host_line(host: dict) -> str:
    def known(key: str, fmt: str) -> str:  # "X before and Y after", of those measured
        return " and ".join(f"{host[f'{key}_{when}']:{fmt}} {when}" for when in ("before", "after")
                            if host.get(f"{key}_{when}") is not None) or "n/a"

    return (f"host: {host['cores']} cores; load {known('load_1min', '.2f')}; a fixed piece of Python work "
            f"(bench_sitl.reference_ms) took {known('reference_ms', '.0f')} (ms of CPU): compare machines by it")


def median_row(rows: list[dict], profiled: dict) -> dict:
    """One row for a configuration: medians over its timed flights (the RMSE is the same every flight),
    and the profiled flight's breakdown scaled to their wall time per simulated second."""
    out = dict(rows[0])
    for key in ("rtf", "wall_s", "sim_s", "fly_wall_s", "held_s", "solve_ms_total"):
        values = [r[key] for r in rows if r[key] is not None]
        out[key] = statistics.median(values) if values else None
    out["flights"] = len(rows)
    out["rtf_flights"] = [r["rtf"] for r in rows]  # the spread: a shared machine's noise is in it
    out["profiled_rtf"] = profiled["rtf"]
    scale = profiled["rtf"] / out["rtf"]
    out["breakdown_ms_per_sim_s"] = {role: {k: v * scale for k, v in cats.items()}
                                     for role, cats in profiled["breakdown_ms_per_sim_s"].items()}
    # the NMPC's share of the autopilot's wall time per simulated second (the issue's "a third")
    autopilot = out["breakdown_ms_per_sim_s"]["autopilot"]
    out["solve_share"] = autopilot.get("nmpc solve", 0.0) / (1e3 / out["rtf"])
    return out


def table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        rmse = "n/a" if r["rmse_m"] is None else f"{r['rmse_m']:.6f}"
        spread = ", ".join(f"{x:.2f}" for x in r["rtf_flights"])
        lines.append(f"{r['config']:12} {r['rtf']:6.2f}x real time  ({r['sim_s']:.1f} s simulated in "
                     f"{r['wall_s']:.1f} s stepping, {r['fly_wall_s']:.1f} s the whole fly; median of "
                     f"{spread})  RMSE {rmse} m  NMPC solve {100 * r['solve_share']:.0f}% of the wall time")
        lines.append(f"    (breakdown from one profiled flight, {r['profiled_rtf']:.2f}x under the sampler, "
                     f"scaled to the timed flights)")
        for role, cats in r["breakdown_ms_per_sim_s"].items():
            parts = ", ".join(f"{k} {v:.0f}" for k, v in sorted(cats.items(), key=lambda kv: -kv[1]))
            lines.append(f"    {role:9} ms per simulated s: {parts}")
    return "\n".join(lines)


def bench_sitl(flights: int, as_json: bool, configs=tuple(CONFIGS), first_instance: int = 0,
               keep: str | None = None) -> int:
    if flights < 1:
        print("quadpilot bench sitl: --flights must be positive", file=sys.stderr)
        return 2
    launcher.build_solver(controllers.DEFAULT_CONTROLLER)
    host = host_figures()
    print(f"bench sitl: {host_line(host)}", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-sitl-") as tmp:
        work = Path(keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = []
        for config in configs:
            flown = []
            for n in range(flights + 1):
                profiled = n == flights
                what = "profiled flight" if profiled else f"flight {n + 1}/{flights}"
                print(f"bench sitl: {config} {what} ...", file=sys.stderr, flush=True)
                try:
                    flown.append(fly_once(config, work, first_instance, profiled=profiled))
                except BenchError as exc:
                    print(f"quadpilot bench sitl: {exc}", file=sys.stderr)
                    return 1
            *timed, profiled_row = flown
            rows.append(median_row(timed, profiled_row))
    host |= host_figures("after")
    print(json.dumps({"host": host, "rows": rows}, indent=2) if as_json else host_line(host) + "\n" + table(rows))
    return 0


LAP_S = 55.0  # simulated seconds of one lap of the square at its mission speed


def soak_items(minutes: float) -> list:
    """The square with a DO_JUMP that flies its laps again for about `minutes` of simulated time."""
    items = load_mission(bundled(MISSION)).items
    *flight, land = items
    first_corner = next(i for i, it in enumerate(flight) if it.command == m.NAV_WAYPOINT) + 1
    repeats = max(0, min(m.MAX_JUMP_REPEAT, round(minutes * 60.0 / LAP_S) - 1))
    jump = m.MissionItem(len(flight), m.FRAME_MISSION, m.DO_JUMP, param1=first_corner, param2=repeats,
                         param3=0.0, param4=0.0)
    return [*flight, jump, dataclasses.replace(land, seq=len(flight) + 1)]


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def bench_soak(minutes: float, as_json: bool, first_instance: int = 0, keep: str | None = None,
               speed: str = "max") -> int:
    """The default configuration for `minutes` of simulated flight at `speed` (max, or a factor F to
    hold, as `fly --speed F`): its real-time factor (paced: also per 10 s window) and the resident
    memory of both processes, early (after a tenth of the wall time) and at the end."""
    if minutes <= 0:
        print("quadpilot bench soak: --minutes must be positive", file=sys.stderr)
        return 2
    launcher.build_solver(controllers.DEFAULT_CONTROLLER)
    samples: list[tuple[float, list[float | None]]] = []

    def watch(children) -> None:
        start = time.monotonic()
        while children.alive():
            samples.append((time.monotonic() - start, [_rss_mb(p.pid) for p in children.procs]))
            time.sleep(1.0)

    with tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp:
        work = Path(keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        print(f"bench soak: {minutes:g} min of simulated flight at --speed {speed} ...", file=sys.stderr, flush=True)
        try:
            row = fly_once("default", work, first_instance, timeout_s=minutes * 60.0 * 20, items=soak_items(minutes),
                           watch=watch, speed=speed)
        except BenchError as exc:
            print(f"quadpilot bench soak: {exc}", file=sys.stderr)
            return 1
    samples = [(t, rss) for t, rss in samples if None not in rss]
    if len(samples) < 3:
        print("quadpilot bench soak: too few memory samples", file=sys.stderr)
        return 1
    early = next(rss for t, rss in samples if t >= samples[-1][0] * 0.1)
    late = samples[-1][1]
    out = {"minutes": minutes, "speed": speed, "rtf": row["rtf"], "sim_s": row["sim_s"], "wall_s": row["wall_s"],
           "rmse_m": row["rmse_m"], "windows": row.get("windows"),
           "rss_mb": {role: {"early": e, "end": l, "growth": l / e - 1.0}
                      for role, e, l in zip(("autopilot", "sim"), early, late)},
           # the curve, about 20 points: (wall s, autopilot MB, sim MB)
           "rss_series": [(round(t, 1), *rss) for t, rss in samples[::max(1, len(samples) // 20)]]}
    if as_json:
        print(json.dumps(out, indent=2))
    else:
        print(f"soak: {out['sim_s']:.0f} s simulated in {out['wall_s']:.0f} s ({out['rtf']:.2f}x real time)")
        if out["windows"] is not None:
            w = out["windows"]
            print(f"    --speed {speed}: 10 s windows x{w['min']:.3f} to x{w['max']:.3f}, {w['short']} of "
                  f"{w['count']} short by more than 3%")
        for role, r in out["rss_mb"].items():
            print(f"    {role:9} RSS {r['early']:.0f} MB early, {r['end']:.0f} MB at the end ({100 * r['growth']:+.1f}%)")
    return 0


def add_sitl_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("sitl", help="real-time factor of the lockstep loop and where its time goes")
    p.add_argument("--flights", type=int, default=3, help="flights per configuration (default 3; medians)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} instead of the table')
    p.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated subset of {', '.join(CONFIGS)}")
    p.add_argument("--first-instance", type=int, default=0, help="search for free ports from this instance")
    p.add_argument("--keep", help="keep the logs and outputs in this directory")
    from sitl.cli import _speed
    from sitl.tools.bench import _subset

    p.set_defaults(func=lambda a: bench_sitl(a.flights, a.json, _subset(a.configs, tuple(CONFIGS)),
                                             a.first_instance, a.keep))
    s = bench_subparsers.add_parser("soak", help="a long flight at --speed max (or paced): real-time factor "
                                                 "and memory")
    s.add_argument("--minutes", type=float, default=30.0, help="simulated minutes (default 30)")
    s.add_argument("--speed", type=_speed, default="max",
                   help="'max' (default) or a factor of real time to hold, as fly --speed")
    s.add_argument("--json", action="store_true")
    s.add_argument("--first-instance", type=int, default=0, help="search for free ports from this instance")
    s.add_argument("--keep", help="keep the log and outputs in this directory")
    s.set_defaults(func=lambda a: bench_soak(a.minutes, a.json, a.first_instance, a.keep, a.speed))
