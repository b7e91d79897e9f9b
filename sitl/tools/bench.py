"""`quadpilot bench solver`: the NMPC solvers side by side, closed loop along the paper's helix.

Each run flies the same OCP with one solver and one model variant for --ticks control ticks at
100 Hz: the real controller (autopilot.control.nmpc) against the simulator's truth dynamics
(sitl.vehicle.dynamics, 400 Hz, motor lag and drag on). Two scenarios: `helix`, from hover at the
helix's first waypoint, and `constrained`, the same but starting 3 m off in x and 1 m low, so the
rotor boxes and the velocity and tilt boxes are active for the first second. Beside ours, acados'
SQP_RTI on the same OCP (sitl/tools/acados_rti.py, the `bench` extra). All runs happen in this
process in --rounds alternating rounds (every solver once per round), so their times compare on equal
terms and a burst of load elsewhere does not land on one solver alone; a row pools its rounds.

Two times per tick, labelled: `solve` is the solver's own call (the C solve for the RTIs, the CasADi
call for IPOPT), which is what the flights log as /nmpc/status solve_time_ms; `tick` is the whole
controller call from Python (reference sampling, disturbance estimate, packing, the solve), what a
tick of the autopilot costs; their difference is the Python overhead. For ours and acados the rows
also give cpu_*: the C solve's CPU time in its thread, which waiting for a core does not inflate
(on a loaded machine the wall-time p99 and max measure the load). RMSE is over the ticks after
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
from sitl.tools.acados_rti import AcadosRtiSolver, AcadosUnavailable

CONTROL_HZ = closed_loop.CONTROL_HZ
SOLVERS = ("hpipm-rti", "acados-rti", "qrqp-rti", "ipopt")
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
    if name == "acados-rti":
        return AcadosRtiSolver(config, log=log)
    return solver.load_solver(config, codegen.build_library(config, name, log=log))


def fly(name: str, variant: str, ticks: int, scenario: str = "helix", log=lambda *_: None, make=None) -> dict:
    """One closed-loop run: per-tick arrays (`make`: a solver already built for this config)."""
    config = ocp.OcpConfig(variant=variant)
    the_solver = make if make is not None else make_solver(name, config, log)
    the_solver.reset()
    controller = NmpcController(the_solver, f"nmpc-{variant}", 1.0 / CONTROL_HZ)
    plan, start = helix_plan(LocalProjection(*DEFAULT_HOME))
    out = {"tick_ms": [], "solve_ms": [], "cpu_ms": [], "error_m": [], "ok": [], "t": [], "qp": []}
    for tick in closed_loop.fly(controller, plan, config.airframe, start + SCENARIOS[scenario], np.pi / 2, ticks):
        out["tick_ms"].append(tick.tick_ms)
        out["solve_ms"].append(tick.decision.solution.solve_time_ms)
        out["cpu_ms"].append(tick.decision.solution.solve_cpu_ms)
        out["ok"].append(tick.decision.solution.status == "ok")
        out["qp"].append(tick.decision.solution.qp)
        out["error_m"].append(np.linalg.norm(tick.x[:3] - tick.reference.position[0]))
        out["t"].append(tick.t)
    return {key: np.array(v) for key, v in out.items()}


def summarise(name: str, variant: str, scenario: str, runs: list[dict]) -> dict:
    """A row over its rounds (closed loop in lockstep: every round flies the same states; only the
    times differ)."""
    ticks_ms, solve_ms, cpu_ms = (np.concatenate([r[key] for r in runs]) for key in ("tick_ms", "solve_ms", "cpu_ms"))
    cpu = {} if np.isnan(cpu_ms).any() else {  # where the solver measures it (the C RTIs)
        "cpu_median_ms": float(np.median(cpu_ms)), "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
        "cpu_max_ms": float(cpu_ms.max())}
    first = runs[0]
    errors, tracking = first["error_m"], first["t"] >= TRANSIENT_S
    return {"solver": name, "model": variant, "scenario": scenario, "default": name == codegen.DEFAULT_SOLVER,
            "median_ms": float(np.median(solve_ms)), "p99_ms": float(np.percentile(solve_ms, 99)),
            "max_ms": float(solve_ms.max()), **cpu, "tick_median_ms": float(np.median(ticks_ms)),
            "tick_p99_ms": float(np.percentile(ticks_ms, 99)),
            "python_overhead_ms": float(np.median(ticks_ms - solve_ms)),
            "rmse_m": float(np.sqrt(np.mean(np.square(errors[tracking])))) if tracking.any() else None,
            "ticks": len(first["t"]), "rounds": len(runs), "failed_ticks": int((~first["ok"]).sum()),
            "interior_point_ticks": int(np.isin(first["qp"], ("hpipm", "acados-hpipm")).sum())}


def table(results: list[dict]) -> str:
    ref = {(r["model"], r["scenario"], r["solver"]): r for r in results}
    lines = [f"{'scenario':11} {'model':6} {'solver':10} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} "
             f"{'cpu p99':>8} {'tick ms':>8} {'py ms':>6} {'RMSE m':>8} {'vs IPOPT':>9} {'vs qrqp':>8} {'/acados':>11} "
             f"{'failed':>6}"]
    for r in results:
        ratios = []
        for other in ("ipopt", "qrqp-rti"):
            o = ref.get((r["model"], r["scenario"], other))
            ratios.append(f"{o['median_ms'] / r['median_ms']:.1f}x" if o else "-")
        a = ref.get((r["model"], r["scenario"], "acados-rti"))
        peer = f"{r['median_ms'] / a['median_ms']:.2f}/{r['p99_ms'] / a['p99_ms']:.2f}" if a else "-"
        mark = " *" if r["default"] else ""
        cpu = f"{r['cpu_p99_ms']:.3f}" if "cpu_p99_ms" in r else "-"
        rmse = "-" if r["rmse_m"] is None else f"{r['rmse_m']:.4f}"
        lines.append(f"{r['scenario']:11} {r['model']:6} {r['solver']:10} {r['median_ms']:10.3f} {r['p99_ms']:8.3f} "
                     f"{r['max_ms']:8.2f} {cpu:>8} {r['tick_median_ms']:8.3f} {r['python_overhead_ms']:6.3f} {rmse:>8} "
                     f"{ratios[0]:>9} {ratios[1]:>8} {peer:>11} {r['failed_ticks']:6d}{mark}")
    lines.append("* shipped default; median/p99/max: the solver's call (what flights log), tick: the whole "
                 "controller call, py: their difference (median); cpu p99: the C solve's thread CPU time; /acados: median and p99 over acados-rti's; "
                 f"RMSE after the first {TRANSIENT_S:g} s; 100 Hz ticks, closed loop, this process, one core")
    return "\n".join(lines)


def bench_solver(ticks: int, as_json: bool, solvers=SOLVERS, models=MODELS, scenarios=tuple(SCENARIOS),
                 rounds: int = 3, required=()) -> int:
    """`required`: solvers the user named, whose absence is an error (a default one is skipped)."""
    if ticks < 1 or rounds < 1:
        print("quadpilot bench solver: --ticks and --rounds must be positive", file=sys.stderr)
        return 2
    log = lambda text: print(text, file=sys.stderr, flush=True)  # noqa: E731
    built, chosen = {}, []
    for variant in models:  # built once, before any timing
        for name in solvers:
            try:
                built[variant, name] = make_solver(name, ocp.OcpConfig(variant=variant), log)
            except AcadosUnavailable as exc:
                if name in required:
                    print(f"quadpilot bench solver: {name}: {exc}", file=sys.stderr)
                    return 2
                log(f"bench: skipping {name}: {exc}")
                continue
            chosen.append((variant, name))
    runs = {}
    for r in range(rounds):
        for scenario in scenarios:
            for variant, name in chosen:
                log(f"bench: round {r + 1}/{rounds}: {scenario} / {variant} / {name}: {ticks} ticks ...")
                runs.setdefault((scenario, variant, name), []).append(
                    fly(name, variant, ticks, scenario, make=built[variant, name]))
    results = [summarise(name, variant, scenario, runs[scenario, variant, name])
               for scenario in scenarios for variant, name in chosen]
    print(json.dumps({"results": results}, indent=2) if as_json else table(results))
    return 0


def add_bench_parser(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="benchmarks that print figures")
    sub = bench.add_subparsers(dest="bench_command", required=True)
    s = sub.add_parser("solver", help="NMPC solvers side by side against IPOPT, closed loop along the helix")
    s.add_argument("--ticks", type=int, default=1000, help="control ticks per run (default 1000 = 10 s)")
    s.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    s.add_argument("--solvers", help=f"comma-separated subset of {', '.join(SOLVERS)} (default: all; "
                                     "acados-rti skipped, saying why, where the bench extra is missing)")
    s.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of plain, aero")
    s.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of {', '.join(SCENARIOS)}")
    s.add_argument("--rounds", type=int, default=3, help="alternating rounds per solver (default 3)")
    s.set_defaults(func=lambda a: bench_solver(
        a.ticks, a.json, _subset(a.solvers or ",".join(SOLVERS), SOLVERS), _subset(a.models, MODELS),
        _subset(a.scenarios, tuple(SCENARIOS)), a.rounds, required=_subset(a.solvers or "", SOLVERS)))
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
