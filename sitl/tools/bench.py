"""`quadpilot bench solver`: the NMPC solvers side by side, closed loop along the paper's helix.

Each run flies the same OCP with one solver and one model variant for --ticks control ticks at
100 Hz: the real controller (autopilot.control.nmpc) against the simulator's truth dynamics
(sitl.vehicle.dynamics, 400 Hz, motor lag and drag on). Two scenarios: `helix`, from hover at the
helix's first waypoint, and `constrained`, the same but starting 3 m off in x and 1 m low, so the
rotor boxes and the velocity and tilt boxes are active for the first second. All runs happen one
after another in this process, so their times compare on equal terms.

Two times per tick, labelled: `solve` is the solver's own call (the C solve for the RTIs, the CasADi
call for IPOPT), which is what the flights log as /nmpc/status solve_time_ms; `tick` is the whole
controller call from Python (reference sampling, disturbance estimate, packing, the solve), what a
tick of the autopilot costs; their difference is the Python overhead. RMSE is over the ticks after
TRANSIENT_S (the start-up transient of the constrained start is not tracking).
"""

from __future__ import annotations

import json
import sys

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
SCENARIOS = {"helix": np.zeros(3), "constrained": np.array([-3.0, 0.0, -1.0])}  # start offset from the helix, m
TRANSIENT_S = 2.0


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


def run(name: str, variant: str, ticks: int, scenario: str = "helix", log=lambda *_: None) -> dict:
    config = ocp.OcpConfig(variant=variant)
    controller = NmpcController(make_solver(name, config, log), f"nmpc-{variant}", 1.0 / CONTROL_HZ)
    plan, start = helix_plan(LocalProjection(*DEFAULT_HOME))
    ticks_ms, solve_ms, errors, statuses, t = [], [], [], [], []
    for tick in closed_loop.fly(controller, plan, config.airframe, start + SCENARIOS[scenario], np.pi / 2, ticks):
        ticks_ms.append(tick.tick_ms)
        solve_ms.append(tick.decision.solution.solve_time_ms)
        statuses.append(tick.decision.solution.status)
        errors.append(np.linalg.norm(tick.x[:3] - tick.reference.position[0]))
        t.append(tick.t)
    ticks_ms, solve_ms, errors = np.array(ticks_ms), np.array(solve_ms), np.array(errors)
    tracking = np.array(t) >= TRANSIENT_S
    return {"solver": name, "model": variant, "scenario": scenario, "default": name == codegen.DEFAULT_SOLVER,
            "median_ms": float(np.median(solve_ms)), "p99_ms": float(np.percentile(solve_ms, 99)),
            "max_ms": float(solve_ms.max()), "tick_median_ms": float(np.median(ticks_ms)),
            "tick_p99_ms": float(np.percentile(ticks_ms, 99)),
            "python_overhead_ms": float(np.median(ticks_ms - solve_ms)),
            "rmse_m": float(np.sqrt(np.mean(np.square(errors[tracking])))) if tracking.any() else None,
            "ticks": ticks, "failed_ticks": sum(s != "ok" for s in statuses)}


def table(results: list[dict]) -> str:
    ref = {(r["model"], r["scenario"], r["solver"]): r for r in results}
    lines = [f"{'scenario':11} {'model':6} {'solver':10} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} "
             f"{'tick ms':>8} {'py ms':>6} {'RMSE m':>8} {'vs IPOPT':>9} {'vs qrqp':>8} {'failed':>6}"]
    for r in results:
        ratios = []
        for other in ("ipopt", "qrqp-rti"):
            o = ref.get((r["model"], r["scenario"], other))
            ratios.append(f"{o['median_ms'] / r['median_ms']:.1f}x" if o else "-")
        mark = " *" if r["default"] else ""
        rmse = "-" if r["rmse_m"] is None else f"{r['rmse_m']:.4f}"
        lines.append(f"{r['scenario']:11} {r['model']:6} {r['solver']:10} {r['median_ms']:10.3f} {r['p99_ms']:8.3f} "
                     f"{r['max_ms']:8.2f} {r['tick_median_ms']:8.3f} {r['python_overhead_ms']:6.3f} {rmse:>8} "
                     f"{ratios[0]:>9} {ratios[1]:>8} {r['failed_ticks']:6d}{mark}")
    lines.append("* shipped default; median/p99/max: the solver's call (what flights log), tick: the whole "
                 "controller call, py: their difference (median); RMSE after the first "
                 f"{TRANSIENT_S:g} s; 100 Hz ticks, closed loop, this process, one core")
    return "\n".join(lines)


def bench_solver(ticks: int, as_json: bool, solvers=SOLVERS, models=MODELS, scenarios=tuple(SCENARIOS)) -> int:
    if ticks < 1:
        print("quadpilot bench solver: --ticks must be positive", file=sys.stderr)
        return 2
    results = []
    for scenario in scenarios:
        for variant in models:
            for name in solvers:
                print(f"bench: {scenario} / {variant} / {name}: {ticks} ticks ...", file=sys.stderr, flush=True)
                results.append(run(name, variant, ticks, scenario, log=lambda text: print(text, file=sys.stderr)))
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
    s.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of {', '.join(SCENARIOS)}")
    s.set_defaults(func=lambda a: bench_solver(a.ticks, a.json, _subset(a.solvers, SOLVERS),
                                               _subset(a.models, MODELS), _subset(a.scenarios, tuple(SCENARIOS))))
    from sitl.tools.bench_agile import add_agile_parser
    from sitl.tools.bench_paper import add_paper_parser
    from sitl.tools.bench_sitl import add_sitl_parser

    add_paper_parser(sub)
    add_agile_parser(sub)
    add_sitl_parser(sub)


def _subset(text: str, allowed) -> tuple[str, ...]:
    chosen = tuple(v for v in text.split(",") if v)
    unknown = [v for v in chosen if v not in allowed]
    if unknown:
        raise SystemExit(f"quadpilot bench: unknown {', '.join(unknown)}; choose from {', '.join(allowed)}")
    return chosen
