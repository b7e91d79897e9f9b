"""`quadpilot bench paper`: García & Rosero's comparison (Tables 1-2, Figs. 2-5), reproduced in SITL.

Every run is a real `quadpilot fly` (simulator and autopilot processes, lockstep, the same sensors
and seed for every controller), flown on the campaign runner (sitl/tools/campaign.py: local Ray, a
flight per core) and judged from its MCAP log with sitl.tools.summary. By default the
controllers fly on the simulator's true state (`--estimator truth`), as the paper's simulations
did: the comparison is of controllers, and estimation error (common to all of them) would blur it;
`--estimator ekf --sensors PROFILE` runs the same comparison through the EKF. The paper's numbers are
printed beside ours. Their "kW" and "kJ" are the eq. 8 figures (kT Σω³, in N·rad/s and N·rad); we
print those and the shaft power and energy in W and J.

Disturbance rejection (Fig. 5): hovering at 2 m, the simulator pushes the vehicle with a force pulse;
we report the peak deviation and the time from the end of the pulse until the error stays under
RECOVERED_M.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from autopilot import mission as m
from autopilot.geometry import DEFAULT_HOME
from autopilot.logging.reader import read_log
from sitl.ground.mission_file import bundled, save_plan
from sitl.tools import campaign, campaign_report, summary
from sitl.tools.campaign_spec import flight

TRAJECTORIES = ("square", "helical", "crop")
CONTROLLERS = ("nmpc", "nmpc-aero", "lqi", "hinf")  # the paper's; bench agile flies the others
# t (s of simulation time, the clock the log is stamped with), force (N, ENU), duration (s). The
# figures are taken at this time, checked against the logged hover, not at an assumed mission start.
PUSH = (8.0, (3.0, 0.0, 0.0), 0.5)
RECOVERED_M = 0.05
RECOVERY_WINDOW_S = 4.0  # after the push, within the hover (the landing after it is not recovery)
FLY_OPTIONS: dict = {}  # estimator and sensor fields of every flight (campaign_spec), from the command line

# The paper's Table 1 (t_ev mean, sigma in ms, RMSE m) and Table 2 (RMSE m, P "kW", E "kJ").
PAPER_TABLE1 = {("plain", "square"): (42.29, 10.94, 0.09), ("plain", "helical"): (59.47, 31.82, 0.49),
                ("plain", "crop"): (59.47, 23.97, 0.38), ("aero", "square"): (84.69, 39.55, 0.07),
                ("aero", "helical"): (86.06, 45.48, 0.49), ("aero", "crop"): (73.15, 19.40, 0.38)}
PAPER_TABLE2 = {("square", "nmpc-aero"): (0.04, 9.91, 647.52), ("square", "hinf"): (0.07, 9.76, 634.73),
                ("square", "lqi"): (0.08, 9.75, 634.31), ("helical", "nmpc-aero"): (0.22, 9.75, 490.78),
                ("helical", "hinf"): (0.95, 9.75, 487.83), ("helical", "lqi"): (0.84, 9.75, 487.64),
                ("crop", "nmpc-aero"): (0.19, 9.74, 636.73), ("crop", "hinf"): (0.36, 9.73, 632.97),
                ("crop", "lqi"): (0.40, 9.73, 633.01)}


def fly_all(rows: list[dict], out_dir: Path, names: list[str], log=print) -> list[Path]:
    """Fly campaign rows on the campaign runner; their logs as out_dir/NAME.mcap."""
    results = campaign.run_named(rows, out_dir, names, "bench paper", log)
    failed = [(row, r) for row, r in zip(rows, results) if r["outcome"] != "ok"]
    if failed:
        row, r = failed[0]
        raise RuntimeError(f"{row['mission']} with {row['controller']} failed: {r['reason']}")
    return [Path(r["log"]) for r in results]


def hover_mission(path: Path) -> Path:
    lat, lon = (int(round(v * 1e7)) for v in DEFAULT_HOME[:2])
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=2.0, x=lat, y=lon),
             m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, param1=14.0, x=lat, y=lon, z=2.0),
             m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=lat, y=lon)]
    save_plan(path, items, DEFAULT_HOME)
    return path


def disturbance_figures(log) -> dict:
    """Peak error and recovery time of the push in a hover flight's log (reader.Log)."""
    ref_t, err = summary.tracking_error(log)
    norm = np.linalg.norm(err, axis=1)
    t_push, _, duration = PUSH
    t0, t1 = t_push, t_push + duration
    if not np.all(summary.phase_at(log, np.array([t0 - 1.0, t1 + RECOVERY_WINDOW_S])) == "mission"):
        raise RuntimeError(f"{log.path}: the push at t={t0:.1f} s did not fall within the logged hover")
    window = (ref_t >= t0) & (ref_t <= t1 + RECOVERY_WINDOW_S)
    out_of_band = np.nonzero(window & (ref_t >= t1) & (norm > RECOVERED_M))[0]
    recovered_at = ref_t[out_of_band[-1]] if len(out_of_band) else t1
    return {"peak_error_m": float(norm[window].max()), "recovery_s": float(recovered_at - t1),
            "push_after_mission_start_s": float(t0 - log.array("/reference", "t")[0]),
            "t": (ref_t[window] - t0).tolist(), "error_m": norm[window].tolist()}


def run(out_dir: Path, seed: int, trajectories=TRAJECTORIES, controllers=CONTROLLERS, log=print) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    hover = hover_mission(out_dir / "hover.plan")
    push = f"{PUSH[0]}:{','.join(map(str, PUSH[1]))}:{PUSH[2]}"
    tracking = [(traj, ctrl) for traj in trajectories for ctrl in controllers]
    rows = [flight(bundled(f"{traj}.plan"), ctrl, seed, **FLY_OPTIONS) for traj, ctrl in tracking]
    rows += [flight(hover, ctrl, seed, mission="disturbance", push=[push], **FLY_OPTIONS) for ctrl in controllers]
    names = [f"{traj}-{ctrl}" for traj, ctrl in tracking] + [f"disturbance-{ctrl}" for ctrl in controllers]
    paths = fly_all(rows, out_dir, names, log)
    flights = {key: summary.summarize(path) | {"log": str(path)} for key, path in zip(tracking, paths)}
    disturbance = {ctrl: disturbance_figures(read_log(path)) for ctrl, path in zip(controllers, paths[len(tracking):])}

    table1 = []
    for ctrl, variant in (("nmpc", "plain"), ("nmpc-aero", "aero")):
        for traj in trajectories:
            if (traj, ctrl) not in flights:
                continue
            s = flights[traj, ctrl]
            paper = PAPER_TABLE1.get((variant, traj), (None,) * 3)
            table1.append({"model": variant, "trajectory": traj, "solve_ms_mean": s["solve_ms_mean"],
                           "solve_ms_std": s["solve_ms_std"], "solve_ms_p99": s["solve_ms_p99"],
                           "rmse_m": s["rmse_m"], "paper_solve_ms_mean": paper[0], "paper_solve_ms_std": paper[1],
                           "paper_rmse_m": paper[2]})
    table2 = []
    for traj in trajectories:
        for ctrl in controllers:
            s = flights[traj, ctrl]
            paper = PAPER_TABLE2.get((traj, ctrl), (None,) * 3)
            table2.append({"trajectory": traj, "controller": ctrl, "rmse_m": s["rmse_m"],
                           "power_eq8_mean": s["power_eq8_mean"], "shaft_power_w_mean": s["shaft_power_w_mean"],
                           "energy_j": s["energy_j"], "energy_eq8": s["energy_eq8"],
                           "paper_rmse_m": paper[0], "paper_power_kw": paper[1], "paper_energy_kj": paper[2]})
    dist_rows = [{"controller": c, "peak_error_m": d["peak_error_m"], "recovery_s": d["recovery_s"]}
                 for c, d in disturbance.items()]
    result = {"table1": table1, "table2": table2, "disturbance": dist_rows, "verdict": verdict(table2)}
    _write_outputs(out_dir, result, flights, disturbance, trajectories, controllers)
    return result


def verdict(table2: list[dict]) -> list[dict]:
    """Per trajectory: NMPC-aero RMSE against half the better baseline, energy against LQI's + 1%."""
    rows = []
    for traj in sorted({r["trajectory"] for r in table2}, key=TRAJECTORIES.index):
        by = {r["controller"]: r for r in table2 if r["trajectory"] == traj}
        if not {"nmpc-aero", "lqi", "hinf"} <= by.keys():
            continue
        best = min(by["lqi"]["rmse_m"], by["hinf"]["rmse_m"])
        rows.append({"trajectory": traj, "rmse_ratio_to_best_baseline": by["nmpc-aero"]["rmse_m"] / best,
                     "energy_ratio_to_lqi": by["nmpc-aero"]["energy_j"] / by["lqi"]["energy_j"],
                     "rmse_target_met": by["nmpc-aero"]["rmse_m"] <= 0.5 * best,
                     "energy_target_met": by["nmpc-aero"]["energy_j"] <= 1.01 * by["lqi"]["energy_j"]})
    return rows


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def format_tables(result: dict) -> str:
    lines = ["Table 1: NMPC solve time per tick and tracking (ours | paper, phone + CasADi)",
             f"{'model':6} {'trajectory':9} {'mean ms':>8} {'sigma':>7} {'p99':>7} {'RMSE m':>7} | "
             f"{'mean ms':>8} {'sigma':>7} {'RMSE m':>7}"]
    for r in result["table1"]:
        lines.append(f"{r['model']:6} {r['trajectory']:9} {r['solve_ms_mean']:8.3f} {r['solve_ms_std']:7.3f} "
                     f"{r['solve_ms_p99']:7.3f} {_fmt(r['rmse_m'], '7.3f')} | {_fmt(r['paper_solve_ms_mean'], '8.2f')} "
                     f"{_fmt(r['paper_solve_ms_std'], '7.2f')} {_fmt(r['paper_rmse_m'], '7.2f')}")
    lines += ["", "Table 2: tracking and energy (ours | paper; paper's 'kW'/'kJ' are eq. 8 figures / 1000)",
              f"{'trajectory':9} {'controller':10} {'RMSE m':>7} {'P eq8':>8} {'P W':>6} {'E eq8':>9} {'E J':>7} | "
              f"{'RMSE m':>7} {'P kW':>6} {'E kJ':>7}"]
    for r in result["table2"]:
        lines.append(f"{r['trajectory']:9} {r['controller']:10} {_fmt(r['rmse_m'], '7.3f')} "
                     f"{r['power_eq8_mean']:8.0f} {r['shaft_power_w_mean']:6.1f} {r['energy_eq8']:9.0f} "
                     f"{r['energy_j']:7.0f} | {_fmt(r['paper_rmse_m'], '7.2f')} {_fmt(r['paper_power_kw'], '6.2f')} "
                     f"{_fmt(r['paper_energy_kj'], '7.2f')}")
    lines += ["", "Disturbance rejection (3 N for 0.5 s while hovering)",
              f"{'controller':10} {'peak m':>7} {'recovery s':>10}"]
    for r in result["disturbance"]:
        lines.append(f"{r['controller']:10} {r['peak_error_m']:7.3f} {r['recovery_s']:10.2f}")
    lines += ["", "Targets (NMPC-aero): RMSE <= half the better baseline, energy <= LQI's + 1%"]
    for v in result["verdict"]:
        lines.append(f"{v['trajectory']:9} RMSE ratio {v['rmse_ratio_to_best_baseline']:.2f} "
                     f"({'met' if v['rmse_target_met'] else 'NOT met'}), energy ratio "
                     f"{v['energy_ratio_to_lqi']:.4f} ({'met' if v['energy_target_met'] else 'NOT met'})")
    return "\n".join(lines)


def _write_outputs(out_dir: Path, result, flights, disturbance, trajectories, controllers) -> None:
    for name in ("table1", "table2", "disturbance"):
        if result[name]:
            campaign_report.write_csv(out_dir / f"{name}.csv", result[name])
    (out_dir / "tables.md").write_text("```\n" + format_tables(result) + "\n```\n")
    (out_dir / "results.json").write_text(json.dumps(result, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for number, traj in zip((2, 3, 4), trajectories):
        fig = plt.figure(figsize=(11, 8))
        for i, ctrl in enumerate(controllers):
            log = read_log(flights[traj, ctrl]["log"])
            ref, pos = log.array("/reference", "position"), log.array("/vehicle/truth", "position")
            ax = fig.add_subplot(2, 2, i + 1, projection="3d")
            ax.plot(*ref.T, "k--", lw=1, label="reference")
            ax.plot(*pos.T, lw=1.2, label=ctrl)
            ax.set_title(f"{ctrl}: RMSE {flights[traj, ctrl]['rmse_m']:.3f} m")
            ax.set_xlabel("E (m)")
            ax.set_ylabel("N (m)")
            ax.set_zlabel("U (m)")
            ax.legend(loc="upper left", fontsize=8)
        fig.suptitle(f"Fig. {number}: {traj} trajectory, path against reference")
        fig.tight_layout()
        fig.savefig(out_dir / f"fig{number}_{traj}.png", dpi=110)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for ctrl, d in disturbance.items():
        ax.plot(d["t"], d["error_m"], label=f"{ctrl} (peak {d['peak_error_m']:.3f} m)")
    ax.axvspan(0, PUSH[2], color="0.85", label="push")
    ax.set_xlabel("time since the push began (s)")
    ax.set_ylabel("position error (m)")
    ax.set_title("Fig. 5: disturbance rejection")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "fig5_disturbance.png", dpi=110)
    plt.close(fig)


def bench_paper(out: str | None, as_json: bool, seed: int, estimator: str, sensors: str | None,
                world: str = "ideal") -> int:
    out_dir = Path(out or "logs/bench-paper")
    FLY_OPTIONS.clear()
    FLY_OPTIONS.update({"estimator": estimator, "world": world} | ({"sensors": sensors} if sensors else {}))
    print(f"bench paper: world {world}, estimator {estimator}, seed {seed}", file=sys.stderr, flush=True)
    try:
        result = run(out_dir, seed, log=lambda text: print(text, file=sys.stderr, flush=True))
    except RuntimeError as exc:  # a flight failed, or fly refused one (campaign.CampaignError)
        print(f"quadpilot bench paper: {exc}", file=sys.stderr)
        return 1
    result["world"] = world
    print(json.dumps(result, indent=2) if as_json else format_tables(result)
          + f"\n\nworld {world}; figures and tables in {out_dir}")
    return 0


def add_paper_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("paper", help="the paper's Tables 1-2 and Figs. 2-5, reproduced in SITL")
    p.add_argument("--out", help="directory for logs, figures and tables (default logs/bench-paper)")
    p.add_argument("--json", action="store_true", help="print one JSON object (table1, table2, ...)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--estimator", choices=("truth", "ekf"), default="truth",
                   help="state source for every controller (default truth, as the paper's simulations)")
    p.add_argument("--sensors", help="sensor profile for the simulator (with --estimator ekf)")
    p.add_argument("--world", choices=("ideal", "realistic"), default="ideal",
                   help="simulated world (default ideal: the truth is the controllers' model, as the paper's "
                        "simulations; realistic: see quadpilot fly --help)")
    p.set_defaults(func=lambda a: bench_paper(a.out, a.json, a.seed, a.estimator, a.sensors, a.world))
