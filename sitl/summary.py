"""Figures of a flight, read back from its MCAP log: what `quadpilot fly` prints and the tests assert.

Tracking error is truth against reference at the control ticks, over the time the navigator was
flying the mission proper (phase "mission": from the end of the climb to the start of the descent),
which is what the paper's RMSE measures; the whole-flight figure is reported beside it.
"""

from __future__ import annotations

import numpy as np

from autopilot.logging.reader import Log, read_log


def _truth_at(log: Log, times: np.ndarray) -> np.ndarray:
    t = log.array("/vehicle/truth", "t")
    pos = log.array("/vehicle/truth", "position")
    return np.column_stack([np.interp(times, t, pos[:, i]) for i in range(3)])


def summarize(path) -> dict:
    log = read_log(path)
    out: dict = {"log": str(path), "truncated": log.truncated}
    if "/reference" not in log.topics or "/vehicle/truth" not in log.topics:
        out["error"] = "the log has no reference or no truth: nothing was flown"
        return out
    ref_t = log.array("/reference", "t")
    ref_p = log.array("/reference", "position")
    err = np.linalg.norm(_truth_at(log, ref_t) - ref_p, axis=1)
    prog_t = log.array("/mission/current", "t")
    phases = np.array([m["state"] for m in log.topics["/mission/current"]])
    phase_at_ref = phases[np.clip(np.searchsorted(prog_t, ref_t, side="right") - 1, 0, len(phases) - 1)]
    in_mission = phase_at_ref == "mission"
    out["rmse_m"] = float(np.sqrt(np.mean(err[in_mission] ** 2))) if in_mission.any() else float("nan")
    out["max_error_m"] = float(err[in_mission].max()) if in_mission.any() else float("nan")
    out["rmse_flight_m"] = float(np.sqrt(np.mean(err ** 2)))
    out["flight_time_s"] = float(ref_t[-1] - ref_t[0])

    power_t = log.array("/power", "t")
    flying = (power_t >= ref_t[0]) & (power_t <= ref_t[-1])
    out["power_eq8_mean"] = float(log.array("/power", "power_eq8")[flying].mean())
    out["shaft_power_w_mean"] = float(log.array("/power", "shaft_power_w")[flying].mean())
    out["energy_eq8"] = float(log.array("/power", "energy_eq8")[-1])
    out["energy_j"] = float(log.array("/power", "energy_j")[-1])

    solve = log.array("/nmpc/status", "solve_time_ms")
    statuses = [m["status"] for m in log.topics["/nmpc/status"]]
    out["solve_ms_mean"] = float(solve.mean())
    out["solve_ms_p99"] = float(np.percentile(solve, 99))
    out["solve_ms_max"] = float(solve.max())
    out["solver_ticks"] = len(statuses)
    out["solver_failures"] = sum(s != "ok" for s in statuses)
    out["final_state"] = str(phases[-1])
    out["items_reached"] = sorted({int(e["text"].split()[2]) for e in log.topics.get("/events", [])
                                   if e["text"].startswith("Mission item ")})
    return out


def format_summary(s: dict) -> str:
    if "error" in s:
        return f"{s['log']}: {s['error']}"
    return "\n".join([
        f"flight time      {s['flight_time_s']:8.1f} s   ({s['solver_ticks']} control ticks)",
        f"tracking RMSE    {s['rmse_m']:8.3f} m   over the mission (max {s['max_error_m']:.3f} m; "
        f"whole flight {s['rmse_flight_m']:.3f} m)",
        f"mean power       {s['power_eq8_mean']:8.1f} N·rad/s (paper eq. 8)   {s['shaft_power_w_mean']:.1f} W shaft",
        f"energy           {s['energy_eq8']:8.0f} N·rad   {s['energy_j']:.0f} J",
        f"NMPC solve       {s['solve_ms_mean']:8.2f} ms mean   p99 {s['solve_ms_p99']:.2f} ms   "
        f"max {s['solve_ms_max']:.2f} ms   failures {s['solver_failures']}",
        f"log              {s['log']}" + ("  (truncated)" if s["truncated"] else ""),
    ])
