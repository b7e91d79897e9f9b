"""`quadpilot bench agile`: the NMPC against what users would fly instead, on fast missions.

Controllers (registry names): the NMPC with and without the aerodynamic model, PX4's cascade
(control/px4.py), the geometric SE(3) controller (control/se3.py) and the paper's LQI. Every run is a
real `quadpilot fly` (simulator and autopilot processes, lockstep, seed s) on a bundled mission,
flown on the campaign runner (local Ray, a flight per core) and judged from its MCAP log
(sitl.tools.summary). All of them fly the navigator's minimum-jerk reference (--param
QP_TRAJ_TYPE=1), whose acceleration and jerk are what the cascade and the SE(3) controller feed
forward; the paper's piecewise-linear legs have none to give them.

nmpc-aero flies the model identified in the bench's world (sitl.tools.identify): first the README's
two identification flights (lemniscate and helical_3x, no turbulence), then the fit, written to
DIR/model.json. If they cannot give one, nmpc-aero flies the paper's model and the JSON says why.

A flight that fails (the fly command errs, a mission item is missed, the vehicle flips) is a row with
its reason, and the bench goes on. The verdict compares, per mission and world where all three
completed, nmpc-aero's RMSE with the better of px4 and se3 (target: at most half) and its energy
with px4's (target: within +3%).

input_rate_rms is the RMS over the mission of the change of each rotor's flown thrust per tick,
divided by the control period (N/s): what chatter costs the motors.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from autopilot import controllers
from autopilot.geometry import tilt_of
from autopilot.logging.reader import read_log
from sitl.ground.mission_file import MissionFileError, bundled, load_mission
from sitl.tools import campaign, campaign_report, identify, summary
from sitl.tools.campaign_spec import flight

MISSIONS = ("helical", "helical_3x", "crop_3x", "lemniscate", "circle_fast")
CONTROLLERS = ("nmpc-aero", "nmpc", "px4", "se3", "lqi")
WORLDS = ("ideal", "realistic")
PARAMS = ["QP_TRAJ_TYPE=1"]  # minimum-jerk legs: a reference with acceleration and jerk
RMSE_TARGET, ENERGY_TARGET = 0.5, 1.03
# The identification flights (mission, seed): fast legs in every direction, in calm air (README)
IDENTIFICATION = (("lemniscate", 1), ("helical_3x", 2))


def available_missions() -> list[str]:
    return sorted(p.stem for p in bundled("helical.plan").parent.glob("*.plan"))


def input_rate_rms(log) -> float | None:
    """RMS over the mission of the per-tick change of the flown rotor thrusts, N/s."""
    if "/control/input" not in log.topics:
        return None
    t = log.array("/control/input", "t")
    thrusts = log.array("/control/input", "rotor_thrust_n")
    mission = summary.phase_at(log, t) == "mission"
    rate = np.diff(thrusts, axis=0) / np.diff(t)[:, None]
    sel = mission[1:] & mission[:-1]
    return float(np.sqrt(np.mean(rate[sel] ** 2))) if sel.any() else None


def _failure(figures: dict, log, n_items: int) -> str | None:
    if figures.get("rmse_m") is None:
        return figures.get("error", "no mission flown")
    if "/vehicle/truth" in log.topics:
        tilts = [tilt_of(q) for q in log.array("/vehicle/truth", "quaternion")]
        if max(tilts) > np.pi / 2:
            return "crashed: the vehicle flipped"
    missed = sorted(set(range(n_items)) - set(figures.get("items_reached", [])))
    if missed:
        return f"mission items missed: {missed}"
    return None


def identified_model(out_dir: Path, world: str | None) -> dict:
    """Fly the identification flights in `world` and fit a model: {"path", "fit"} or {"error"}."""
    world_field = {"world": world} if world else {}
    rows = [flight(bundled(f"{mission}.plan"), "nmpc-aero", seed, turbulence="none", **world_field)
            for mission, seed in IDENTIFICATION]
    names = [f"identify-{mission}-{world or 'default'}-s{seed}" for mission, seed in IDENTIFICATION]
    results = campaign.run_named(rows, out_dir, names, "bench agile: identification")
    failed = [f"{name}: {r['reason'] or 'no log'}" for name, r in zip(names, results)
              if r["outcome"] != "ok" or not r["log"]]
    if failed:
        return {"error": "identification flight failed: " + "; ".join(failed)}
    try:
        fit = identify.identify([r["log"] for r in results])
    except identify.FIT_ERRORS as exc:
        return {"error": f"identification: {exc}"}
    path = out_dir / "model.json"
    identify.save(fit, path)
    return {"path": str(path.resolve()), "fit": fit["model"] | {"translational_lift": fit["translational_lift"]}}


def run_row(mission: str, controller: str, seed: int, world: str | None, result: dict) -> tuple[dict, dict | None]:
    """A table row from a campaign result (sitl.tools.campaign) and the flight's log, and what the plots
    draw of the flight (None if it has no log). The log is read once, without its raw MAVLink frames
    (most of its records, and no figure here needs them)."""
    row = {"mission": mission, "world": world or "default", "controller": controller, "seed": seed,
           "completed": False, "failure": None, "rmse_m": None, "max_error_m": None, "energy_j": None,
           "power_eq8_mean": None, "input_rate_rms": None, "solve_ms_median": None, "log": result["log"]}
    if result["outcome"] != "ok" or not result["log"]:
        return row | {"failure": result["reason"] or "no log"}, None
    log = read_log(result["log"], lambda topic: not topic.startswith(summary.MAVLINK_PREFIX))
    figures = summary.figures(log)
    solve = log.array("/nmpc/status", "solve_time_ms") if "/nmpc/status" in log.topics else np.array([])
    row |= {k: figures.get(k) for k in ("rmse_m", "max_error_m", "energy_j", "power_eq8_mean")}
    row |= {"input_rate_rms": input_rate_rms(log),
            "solve_ms_median": float(np.median(solve)) if len(solve) else None}
    failure = _failure(figures, log, len(load_mission(bundled(f"{mission}.plan")).items))
    return row | {"completed": failure is None, "failure": failure}, _trace(log) if row["rmse_m"] is not None else None


def _trace(log) -> dict:
    """The flight as the plots draw it: top-view paths, and the error and reference speed in the mission."""
    t, err = summary.tracking_error(log)
    mission = summary.phase_at(log, t) == "mission"
    return {"reference_xy": log.array("/reference", "position")[:, :2],
            "truth_xy": log.array("/vehicle/truth", "position")[:, :2],
            "speed": np.linalg.norm(log.array("/reference", "velocity"), axis=1)[mission],
            "error": np.linalg.norm(err, axis=1)[mission]}


def verdict(rows: list[dict]) -> list[dict]:
    out = []
    for mission, world in dict.fromkeys((r["mission"], r["world"]) for r in rows):
        def mean(ctrl, key):
            vals = [r[key] for r in rows if (r["mission"], r["world"], r["controller"]) == (mission, world, ctrl)]
            return float(np.mean(vals)) if vals and all(r is not None for r in vals) else None
        done = {c: all(r["completed"] for r in rows if (r["mission"], r["world"], r["controller"]) ==
                       (mission, world, c)) and mean(c, "rmse_m") is not None for c in ("nmpc-aero", "px4", "se3")}
        if not all(done.values()):
            out.append({"mission": mission, "world": world, "compared": False,
                        "reason": "not completed by " + ", ".join(c for c, ok in done.items() if not ok)})
            continue
        best = min(mean("px4", "rmse_m"), mean("se3", "rmse_m"))
        rmse_ratio = mean("nmpc-aero", "rmse_m") / best
        energy_ratio = mean("nmpc-aero", "energy_j") / mean("px4", "energy_j")
        out.append({"mission": mission, "world": world, "compared": True,
                    "rmse_ratio_to_best_baseline": rmse_ratio, "energy_ratio_to_px4": energy_ratio,
                    "rmse_target_met": rmse_ratio <= RMSE_TARGET, "energy_target_met": energy_ratio <= ENERGY_TARGET})
    return out


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def format_table(result: dict) -> str:
    lines = [f"{'mission':12} {'world':9} {'controller':10} {'seed':>4} {'RMSE m':>7} {'max m':>6} {'E J':>7} "
             f"{'P eq8':>6} {'dT N/s':>7} {'solve ms':>8}  result"]
    for r in result["rows"]:
        lines.append(f"{r['mission']:12} {r['world']:9} {r['controller']:10} {r['seed']:4d} {_fmt(r['rmse_m'], '7.3f')} "
                     f"{_fmt(r['max_error_m'], '6.3f')} {_fmt(r['energy_j'], '7.0f')} {_fmt(r['power_eq8_mean'], '6.0f')} "
                     f"{_fmt(r['input_rate_rms'], '7.2f')} {_fmt(r['solve_ms_median'], '8.3f')}  "
                     f"{'ok' if r['completed'] else r['failure']}")
    model = result.get("identified_model")
    if model:
        lines += ["", f"nmpc-aero flew the model identified in this world ({model['path']})" if "path" in model
                  else f"nmpc-aero flew the paper's model: {model['error']}"]
    lines += ["", f"Targets (nmpc-aero): RMSE <= {RMSE_TARGET} x min(px4, se3), energy <= px4's x {ENERGY_TARGET}"]
    for v in result["verdict"]:
        if not v["compared"]:
            lines.append(f"{v['mission']:12} {v['world']:9} not compared: {v['reason']}")
            continue
        lines.append(f"{v['mission']:12} {v['world']:9} RMSE ratio {v['rmse_ratio_to_best_baseline']:.2f} "
                     f"({'met' if v['rmse_target_met'] else 'NOT met'}), energy ratio {v['energy_ratio_to_px4']:.4f} "
                     f"({'met' if v['energy_target_met'] else 'NOT met'})")
    return "\n".join(lines)


def write_outputs(out_dir: Path, result: dict, traces: list[dict | None]) -> None:
    """The table (Markdown, CSV, JSON) and the plots; traces[i] is what run_row drew of row i."""
    rows = result["rows"]
    campaign_report.write_csv(out_dir / "table.csv", rows)
    (out_dir / "table.md").write_text("```\n" + format_table(result) + "\n```\n")
    (out_dir / "results.json").write_text(json.dumps(result, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flown = [(r, trace) for r, trace in zip(rows, traces) if trace is not None]
    for mission, world in dict.fromkeys((r["mission"], r["world"]) for r, _ in flown):
        fig, ax = plt.subplots(figsize=(7, 6))
        reference_drawn = False
        for r, trace in flown:
            if (r["mission"], r["world"], r["seed"]) != (mission, world, min(x["seed"] for x, _ in flown)):
                continue
            if not reference_drawn:
                ax.plot(*trace["reference_xy"].T, "k--", lw=1, label="reference")
                reference_drawn = True
            ax.plot(*trace["truth_xy"].T, lw=1, label=f"{r['controller']} ({r['rmse_m']:.3f} m)")
        ax.set_aspect("equal")
        ax.set_xlabel("E (m)")
        ax.set_ylabel("N (m)")
        ax.set_title(f"{mission} ({world}): path against reference, top view")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / f"overlay_{mission}_{world}.png", dpi=110)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 5))
    bins = np.arange(0.0, 12.5, 0.5)
    for ctrl in dict.fromkeys(r["controller"] for r, _ in flown):
        mine = [trace for r, trace in flown if r["controller"] == ctrl]
        speed, error = np.concatenate([t["speed"] for t in mine]), np.concatenate([t["error"] for t in mine])
        which = np.digitize(speed, bins)
        centres = [(bins[i - 1] + 0.25, np.sqrt(np.mean(error[which == i] ** 2))) for i in np.unique(which)]
        ax.plot(*zip(*centres), "o-", label=ctrl)
    ax.set_xlabel("reference speed (m/s)")
    ax.set_ylabel("RMS position error (m)")
    ax.set_title("tracking error against speed, all missions")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "error_vs_speed.png", dpi=110)
    plt.close(fig)


def bench_agile(missions: str, controller_names: str, world: str | None, seeds: int, out: str | None,
                as_json: bool) -> int:
    chosen_missions = [m for m in missions.split(",") if m]
    chosen_controllers = [c for c in controller_names.split(",") if c]
    known = available_missions()
    for kind, chosen, valid in (("mission", chosen_missions, known), ("controller", chosen_controllers,
                                                                        sorted(controllers.CONTROLLERS))):
        unknown = [c for c in chosen if c not in valid]
        if unknown or not chosen:
            print(f"quadpilot bench agile: unknown {kind} {', '.join(unknown) or '(none given)'}; "
                  f"choose from {', '.join(valid)}", file=sys.stderr)
            return 2
    if seeds < 1:
        print("quadpilot bench agile: --seeds must be at least 1", file=sys.stderr)
        return 2
    try:
        for m in chosen_missions:
            load_mission(bundled(f"{m}.plan"))
    except MissionFileError as exc:
        print(f"quadpilot bench agile: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(out or "logs/bench-agile")
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = [(mission, ctrl, seed) for mission in chosen_missions for seed in range(seeds) for ctrl in chosen_controllers]
    try:
        model = identified_model(out_dir, world) if "nmpc-aero" in chosen_controllers else None
        if model and "error" in model:
            print(f"bench agile: nmpc-aero flies the paper's model: {model['error']}", file=sys.stderr)
        world_field = {"world": world} if world else {}
        with_model = {"model": model["path"]} if model and "path" in model else {}
        flights = [flight(bundled(f"{mission}.plan"), ctrl, seed, param=PARAMS, **world_field,
                          **(with_model if ctrl == "nmpc-aero" else {}))
                   for mission, ctrl, seed in runs]
        names = [f"{mission}-{ctrl}-{world or 'default'}-s{seed}" for mission, ctrl, seed in runs]
        results = campaign.run_named(flights, out_dir, names, "bench agile")
    except campaign.CampaignError as exc:  # nothing flew: no Ray, or a row fly refuses
        print(f"quadpilot bench agile: {exc}", file=sys.stderr)
        return 2
    rows, traces = [], []
    for k, ((mission, ctrl, seed), result) in enumerate(zip(runs, results), 1):
        print(f"bench agile: reading log {k}/{len(runs)} ({mission} with {ctrl}, seed {seed})", file=sys.stderr)
        row, trace = run_row(mission, ctrl, seed, world, result)
        rows.append(row)
        traces.append(trace)
    for row in rows:
        if not row["completed"]:
            print(f"bench agile: {row['mission']} with {row['controller']}: {row['failure']}", file=sys.stderr)
    result = {"rows": rows, "verdict": verdict(rows)} | ({"identified_model": model} if model else {})
    write_outputs(out_dir, result, traces)
    print(json.dumps(result, indent=2) if as_json else format_table(result) + f"\n\ntables and plots in {out_dir}")
    return 0


def add_agile_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("agile", help="NMPC against PX4's cascade, SE(3) and LQI on fast missions")
    p.add_argument("--json", action="store_true", help="print one JSON object {rows, verdict}")
    p.add_argument("--out", help="directory for logs, tables and plots (default logs/bench-agile)")
    p.add_argument("--world", choices=WORLDS, help="simulated world, passed to every `fly` (default: fly's)")
    p.add_argument("--seeds", type=int, default=1, help="turbulence seeds 0..N-1 (default 1)")
    p.add_argument("--missions", default=",".join(MISSIONS), help="comma-separated bundled missions")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated registry names")
    p.set_defaults(func=lambda a: bench_agile(a.missions, a.controllers, a.world, a.seeds, a.out, a.json))
