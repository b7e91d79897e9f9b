"""`quadpilot bench solver`: the NMPC solvers side by side, closed loop along the paper's helix.

Each run flies the same OCP with one solver and one model variant for --ticks control ticks at
100 Hz: the real controller node (autopilot.control.nmpc) against the simulator's truth dynamics
(sitl.vehicle.dynamics, 400 Hz, motor lag and drag on), starting in hover at the helix's first waypoint.
All runs happen one after another in this process, so their times compare on equal terms. Times are
per tick, measured around the controller's call from Python (reference sampling, disturbance
estimate, the solver and its ctypes/CasADi call): what a tick of the autopilot costs.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from autopilot import mission as m
from autopilot.control import codegen, ocp, solver
from autopilot.control.nmpc import NmpcController
from autopilot.geometry import DEFAULT_HOME, LocalProjection
from autopilot.navigator import Plan
from sitl.ground.mission_file import bundled, load_mission
from sitl.tools import closed_loop

CONTROL_HZ = closed_loop.CONTROL_HZ
SOLVERS = ("hpipm-rti", "qrqp-rti", "ipopt")
MODELS = ("plain", "aero")


def helix_plan(projection: LocalProjection) -> tuple[Plan, np.ndarray]:
    """The helical mission without its takeoff, from hover at its first waypoint."""
    items = [it for it in load_mission(bundled("helical.plan")).items if it.command != m.NAV_TAKEOFF]
    first = next(it for it in items if it.command == m.NAV_WAYPOINT)
    start = projection.to_enu(first.lat_deg, first.lon_deg, projection.alt_m + first.z)
    items = [m.MissionItem(i, it.frame, it.command, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
             for i, it in enumerate(items)]
    return Plan.from_mission(items, projection, projection.alt_m, start, np.pi / 2, 0.0), start


def make_solver(name: str, config: ocp.OcpConfig, log):
    if name == "ipopt":
        return solver.IpoptSolver(config)
    return solver.load_solver(config, codegen.build_library(config, name, log=log))


def run(name: str, variant: str, ticks: int, log=lambda *_: None) -> dict:
    config = ocp.OcpConfig(variant=variant)
    controller = NmpcController(make_solver(name, config, log), f"nmpc-{variant}", 1.0 / CONTROL_HZ)
    plan, start = helix_plan(LocalProjection(*DEFAULT_HOME))
    times, errors, statuses = [], [], []
    for tick in closed_loop.fly(controller, plan, config.airframe, start, np.pi / 2, ticks):
        times.append(tick.tick_ms)
        statuses.append(tick.decision.solution.status)
        errors.append(np.linalg.norm(tick.x[:3] - tick.reference.position[0]))
    times = np.array(times)
    return {"solver": name, "model": variant, "default": name == codegen.DEFAULT_SOLVER,
            "median_ms": float(np.median(times)), "p99_ms": float(np.percentile(times, 99)),
            "max_ms": float(times.max()), "rmse_m": float(np.sqrt(np.mean(np.square(errors)))),
            "ticks": ticks, "failed_ticks": sum(s != "ok" for s in statuses)}


def table(results: list[dict]) -> str:
    ipopt = {r["model"]: r for r in results if r["solver"] == "ipopt"}
    lines = [f"{'model':6} {'solver':10} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'RMSE m':>8} "
             f"{'vs IPOPT':>9} {'failed':>6}"]
    for r in results:
        ref = ipopt.get(r["model"])
        speedup = f"{ref['median_ms'] / r['median_ms']:8.1f}x" if ref else "        -"
        mark = " *" if r["default"] else ""
        lines.append(f"{r['model']:6} {r['solver']:10} {r['median_ms']:10.3f} {r['p99_ms']:8.3f} "
                     f"{r['max_ms']:8.2f} {r['rmse_m']:8.4f} {speedup:>9} {r['failed_ticks']:6d}{mark}")
    lines.append("* shipped default; times per 100 Hz tick, closed loop along the helix, this process, one core")
    return "\n".join(lines)


def bench_solver(ticks: int, as_json: bool, solvers=SOLVERS, models=MODELS) -> int:
    if ticks < 1:
        print("quadpilot bench solver: --ticks must be positive", file=sys.stderr)
        return 2
    results = []
    for variant in models:
        for name in solvers:
            print(f"bench: {variant} / {name}: {ticks} ticks ...", file=sys.stderr, flush=True)
            results.append(run(name, variant, ticks, log=lambda text: print(text, file=sys.stderr)))
    print(json.dumps({"results": results}, indent=2) if as_json else table(results))
    return 0


def add_bench_parser(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="benchmarks that print figures")
    sub = bench.add_subparsers(dest="bench_command", required=True)
    s = sub.add_parser("solver", help="NMPC solvers side by side against IPOPT, closed loop along the helix")
    s.add_argument("--ticks", type=int, default=1000, help="control ticks per run (default 1000 = 10 s)")
    s.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    s.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma-separated subset of {', '.join(SOLVERS)}")
    s.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of plain, aero")
    s.set_defaults(func=lambda a: bench_solver(a.ticks, a.json, _subset(a.solvers, SOLVERS),
                                               _subset(a.models, MODELS)))
    from sitl.tools.bench_paper import add_paper_parser
    from sitl.tools.bench_sitl import add_sitl_parser

    add_paper_parser(sub)
    add_sitl_parser(sub)


def _subset(text: str, allowed) -> tuple[str, ...]:
    chosen = tuple(v for v in text.split(",") if v)
    unknown = [v for v in chosen if v not in allowed]
    if unknown:
        raise SystemExit(f"quadpilot bench: unknown {', '.join(unknown)}; choose from {', '.join(allowed)}")
    return chosen
