"""Figures of a flight, read back from its MCAP log: what `quadpilot fly` prints, what
`quadpilot review` tabulates and writes to summary.json, and what the tests assert.

Tracking error is truth against reference at the control ticks, over the time the navigator was
flying the mission proper (phase "mission": from the end of the climb to the start of the descent),
which is what the paper's RMSE measures; the whole-flight figure is reported beside it. Power means
are over the flight (first to last reference); energies are the integrals at the end of the log.
A figure whose topic is missing (a log cut short early) is None, null in JSON.
"""

from __future__ import annotations

import json
import math

import numpy as np

from autopilot.logging.reader import Log, read_log

DEFAULT_CONTROL_RATE_HZ = 50.0
MAVLINK_PREFIX = "/mavlink/"


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _interp(t_src: np.ndarray, values: np.ndarray, times: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(times, t_src, values[:, i]) for i in range(values.shape[1])])


def control_period_s(log: Log) -> float:
    meta = log.metadata.get("quadpilot", {})
    try:
        return 1.0 / float(meta.get("control_rate_hz", DEFAULT_CONTROL_RATE_HZ))
    except (ValueError, ZeroDivisionError):
        return 1.0 / DEFAULT_CONTROL_RATE_HZ


def phase_at(log: Log, times: np.ndarray) -> np.ndarray:
    """The /mission/current state in force at each of `times`."""
    prog = log.topics.get("/mission/current", [])
    if not prog:
        return np.full(len(times), "", dtype=object)
    prog_t = log.array("/mission/current", "t")
    phases = np.array([m["state"] for m in prog])
    return phases[np.clip(np.searchsorted(prog_t, times, side="right") - 1, 0, len(phases) - 1)]


def tracking_error(log: Log) -> tuple[np.ndarray, np.ndarray]:
    """Reference times (n,) and truth minus reference position (n, 3) at them."""
    ref_t = log.array("/reference", "t")
    truth_t = log.array("/vehicle/truth", "t")
    err = _interp(truth_t, log.array("/vehicle/truth", "position"), ref_t) - log.array("/reference", "position")
    return ref_t, err


def _tracking(log: Log, out: dict) -> None:
    ref_t, err = tracking_error(log)
    norm = np.linalg.norm(err, axis=1)
    mission = phase_at(log, ref_t) == "mission"
    sel = err[mission]
    for i, axis in enumerate("xyz"):
        out[f"rmse_{axis}_m"] = _f(np.sqrt(np.mean(sel[:, i] ** 2))) if mission.any() else None
    out["rmse_m"] = _f(np.sqrt(np.mean(norm[mission] ** 2))) if mission.any() else None
    out["max_error_m"] = _f(norm[mission].max()) if mission.any() else None
    out["rmse_flight_m"] = _f(np.sqrt(np.mean(norm ** 2)))
    out["max_error_flight_m"] = _f(norm.max())
    out["flight_time_s"] = _f(ref_t[-1] - ref_t[0])
    truth_t = log.array("/vehicle/truth", "t")
    flying = (truth_t >= ref_t[0]) & (truth_t <= ref_t[-1])
    pos = log.array("/vehicle/truth", "position")[flying]
    out["path_length_m"] = _f(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if len(pos) > 1 else 0.0


def _power(log: Log, out: dict, window: tuple[float, float] | None) -> None:
    t = log.array("/power", "t")
    sel = (t >= window[0]) & (t <= window[1]) if window else np.ones(len(t), bool)
    if not sel.any():
        sel = np.ones(len(t), bool)
    for name in ("power_eq8", "shaft_power_w"):
        p = log.array("/power", name)[sel]
        out[f"{name}_mean"] = _f(np.nanmean(p))
        out[f"{name}_max"] = _f(np.nanmax(p))
    out["energy_eq8"] = _f(log.array("/power", "energy_eq8")[-1])
    out["energy_j"] = _f(log.array("/power", "energy_j")[-1])


def _solver(log: Log, out: dict) -> None:
    solve = log.array("/nmpc/status", "solve_time_ms")
    t = log.array("/nmpc/status", "t")
    statuses = [m["status"] for m in log.topics["/nmpc/status"]]
    deadline = control_period_s(log) * 1e3
    finite = solve[np.isfinite(solve)]
    for key, value in (("mean", np.mean), ("std", np.std), ("p95", lambda a: np.percentile(a, 95)),
                       ("p99", lambda a: np.percentile(a, 99)), ("max", np.max)):
        out[f"solve_ms_{key}"] = _f(value(finite)) if len(finite) else None
    out["deadline_ms"] = deadline
    out["deadline_misses"] = int(np.sum(finite > deadline))
    out["solver_ticks"] = len(statuses)
    out["solver_failures"] = sum(s != "ok" for s in statuses)
    # A fallback event is a run of consecutive ticks not flown on the NMPC's solution: those whose
    # `controller` says a fallback flew them, or, in logs without that field, failed solves.
    msgs = log.topics["/nmpc/status"]
    fell = [m.get("controller", "nmpc") != "nmpc" if "controller" in m else m["status"] != "ok" for m in msgs]
    fallbacks = []
    for i, f in enumerate(fell):
        if f and (i == 0 or not fell[i - 1]):
            fallbacks.append({"t": float(t[i]), "status": statuses[i],
                              "controller": msgs[i].get("controller", "hold last input")})
    out["fallback_events"] = len(fallbacks)
    out["fallbacks"] = fallbacks


def _estimator(log: Log, out: dict) -> None:
    est_t = log.array("/estimator/state", "t")
    truth_t = log.array("/vehicle/truth", "t")
    dp = log.array("/estimator/state", "position") - _interp(truth_t, log.array("/vehicle/truth", "position"), est_t)
    dv = log.array("/estimator/state", "velocity") - _interp(truth_t, log.array("/vehicle/truth", "velocity"), est_t)
    q_est = log.array("/estimator/state", "quaternion")
    q_true = _interp(truth_t, log.array("/vehicle/truth", "quaternion"), est_t)
    q_true /= np.linalg.norm(q_true, axis=1, keepdims=True)
    dot = np.clip(np.abs(np.sum(q_est * q_true, axis=1)), 0.0, 1.0)
    out["estimator_position_rmse_m"] = _f(np.sqrt(np.mean(np.sum(dp ** 2, axis=1))))
    out["estimator_position_max_m"] = _f(np.linalg.norm(dp, axis=1).max())
    out["estimator_velocity_rmse_m_s"] = _f(np.sqrt(np.mean(np.sum(dv ** 2, axis=1))))
    att = np.degrees(2 * np.arccos(dot))
    out["estimator_attitude_max_deg"] = _f(att.max())
    # Over the mission proper, as tracking RMSE is: the figures the estimator's targets are about.
    mission = phase_at(log, est_t) == "mission"
    err = np.linalg.norm(dp, axis=1)
    out["estimator_mission_position_rmse_m"] = _f(np.sqrt(np.mean(err[mission] ** 2))) if mission.any() else None
    out["estimator_mission_position_max_m"] = _f(err[mission].max()) if mission.any() else None
    out["estimator_mission_attitude_rmse_deg"] = _f(np.sqrt(np.mean(att[mission] ** 2))) if mission.any() else None
    out["estimator_mission_attitude_max_deg"] = _f(att[mission].max()) if mission.any() else None
    out["estimator"] = log.metadata.get("quadpilot", {}).get("estimator")
    rejected = log.topics.get("/estimator/rejected", [])
    out["estimator_rejected"] = {s: sum(r["sensor"] == s for r in rejected) for s in sorted({r["sensor"] for r in rejected})}


def mavlink_stats(log: Log) -> dict:
    """Per link: message counts by type and direction, bad datagrams, and received frames lost
    (gaps in each sender's 8-bit sequence; a sender that restarts may count as one gap)."""
    stats = {}
    for topic, frames in sorted(log.topics.items()):
        if not topic.startswith(MAVLINK_PREFIX):
            continue
        link = {"rx": {}, "tx": {}, "rx_total": 0, "tx_total": 0, "rx_lost": 0, "bad_datagrams": 0}
        last_seq: dict[tuple[int, int], int] = {}
        for f in frames:
            d = f["direction"]
            link[d][f["name"]] = link[d].get(f["name"], 0) + 1
            link[f"{d}_total"] += 1
            if d != "rx":
                continue
            if f["msgid"] < 0:
                link["bad_datagrams"] += 1
                continue
            src = (f["sysid"], f["compid"])
            prev = last_seq.get(src)
            if prev is not None:
                link["rx_lost"] += (f["seq"] - prev - 1) % 256
            last_seq[src] = f["seq"]
        link["rx"] = dict(sorted(link["rx"].items()))
        link["tx"] = dict(sorted(link["tx"].items()))
        stats[topic[len(MAVLINK_PREFIX):]] = link
    return stats


def figures(log: Log) -> dict:
    """Every figure of the flight in `log` (see the module docstring)."""
    out: dict = {"log": log.path, "truncated": log.truncated}
    if log.truncated:
        out["truncation"] = log.error
    if "/vehicle/truth" in log.topics:
        t = log.array("/vehicle/truth", "t")
        out["duration_s"] = _f(t[-1] - t[0])
    if "/reference" not in log.topics or "/vehicle/truth" not in log.topics:
        out["error"] = "the log has no reference or no truth: nothing was flown"
        return out
    _tracking(log, out)
    ref_t = log.array("/reference", "t")
    out["control_ticks"] = int(len(ref_t))  # one /reference per tick flown, whatever the controller
    if "/power" in log.topics:
        _power(log, out, (ref_t[0], ref_t[-1]))
    if "/nmpc/status" in log.topics:
        _solver(log, out)
    if "/estimator/state" in log.topics:
        _estimator(log, out)
    progress = log.topics.get("/mission/current", [])
    out["final_state"] = progress[-1]["state"] if progress else None
    out["items_reached"] = sorted({int(r["seq"]) for r in log.topics.get("/mission/reached", [])})
    out["mavlink"] = mavlink_stats(log)
    meta = log.metadata.get("quadpilot", {})
    out["run"] = {k: meta[k] for k in ("controller", "mission_file", "seed", "git_revision", "quadpilot_version",
                                       "world", "wind", "turbulence", "model")
                  if k in meta}
    return out


def summarize(path) -> dict:
    return figures(read_log(path))


def to_json(s: dict) -> str:
    return json.dumps(s, indent=2, sort_keys=False)


def num(v, fmt: str = ".3f") -> str:
    """A figure for a table: formatted, or "n/a" where it could not be computed."""
    return "n/a" if v is None else format(v, fmt)


def format_summary(s: dict) -> str:
    """The few lines `quadpilot fly` prints."""
    if "error" in s:
        return f"{s['log']}: {s['error']}"
    return "\n".join([
        f"flight time      {num(s['flight_time_s'], '8.1f')} s   ({s.get('control_ticks', 0)} control ticks)",
        f"tracking RMSE    {num(s['rmse_m'], '8.3f')} m   over the mission (max {num(s['max_error_m'])} m; "
        f"whole flight {num(s['rmse_flight_m'])} m)",
        f"mean power       {num(s.get('power_eq8_mean'), '8.1f')} N·rad/s (paper eq. 8)   "
        f"{num(s.get('shaft_power_w_mean'), '.1f')} W shaft",
        f"energy           {num(s.get('energy_eq8'), '8.0f')} N·rad   {num(s.get('energy_j'), '.0f')} J",
        f"NMPC solve       {num(s.get('solve_ms_mean'), '8.2f')} ms mean   p99 {num(s.get('solve_ms_p99'), '.2f')} ms   "
        f"max {num(s.get('solve_ms_max'), '.2f')} ms   failures {s.get('solver_failures', 'n/a')}",
        *_estimator_line(s),
        *_world_line(s),
        f"log              {s['log']}" + ("  (truncated)" if s["truncated"] else ""),
    ])


def _world_line(s: dict) -> list[str]:
    run = s.get("run", {})
    if "world" not in run:
        return []
    return [f"world            {run['world']} (wind {run.get('wind', '0,0,0')} m/s, turbulence {run.get('turbulence')}, "
            f"seed {run.get('seed')}); model {run.get('model') or 'the airframe'}"]


def _estimator_line(s: dict) -> list[str]:
    if s.get("estimator") == "truth":
        return ["estimator        truth (the simulator's state; no estimation error)"]
    if "estimator_mission_position_rmse_m" not in s:
        return []
    rejected = s.get("estimator_rejected") or {}
    return [f"estimator error  {num(s['estimator_mission_position_rmse_m'], '8.3f')} m position RMSE over the mission "
            f"(max {num(s['estimator_mission_position_max_m'])} m), attitude "
            f"{num(s['estimator_mission_attitude_rmse_deg'], '.2f')} deg RMSE (max "
            f"{num(s['estimator_mission_attitude_max_deg'], '.2f')} deg); rejected "
            + (", ".join(f"{k} {v}" for k, v in rejected.items()) if rejected else "none")]
