"""The campaign runner: flights (rows of sitl.tools.campaign_spec) as Ray tasks, one real SITL each.

`run_flights(rows, out_dir)` is the library entry (`quadpilot campaign`, `bench paper` and `bench
agile` call it): it returns one result row per input row, in order. Each task flies its row with
sitl.launcher.fly_mission (simulator and autopilot processes, lockstep) on the first free instance
from INSTANCE_BASE + its slot's stride, so flights side by side on one node never share ports.

Failures: a worker that dies (killed, out of memory, its node lost) or a flight that overruns
timeout_s of wall time (the runner cancels the task, which kills its worker and with it the flight's
processes) is flown again, up to `retries` times, then recorded as failed with the reason. A flight
that fails on its own (a child process crashes, the ground station gives up) is recorded failed at
once: in lockstep it would fail the same way again.

Every result is appended to OUT/results.jsonl as it arrives; with resume=True the rows whose id
(content hash: fields, seed, mission bytes, code version) is there already are not flown again.
Logs travel back through Ray into OUT/logs/ (so workers on other machines need no shared disk),
or with log_dir set, workers write them there directly (a path every node shares).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from sitl.tools import campaign_spec

INSTANCE_BASE = 200  # above the instances people start by hand (quadpilot sitl / fly take the first free from 0)
INSTANCE_STRIDE = 4  # a slot's instances: room for a few left by flights still shutting down
JOURNAL = "results.jsonl"
GCS_GRACE_S = 30.0  # the ground station's own timeout, past timeout_s: a backstop should a cancel not land
FIGURES = ("rmse_m", "max_error_m", "rmse_flight_m", "max_error_flight_m", "flight_time_s", "path_length_m",
           "energy_j", "energy_eq8", "power_eq8_mean", "shaft_power_w_mean", "solve_ms_mean", "solve_ms_p95",
           "solve_ms_p99", "solve_ms_max", "deadline_misses", "solver_failures", "fallback_events",
           "estimator_mission_position_rmse_m", "final_state", "truncated")
# What differs between two runs of the same rows: wall-clock times and where they ran.
WALL_CLOCK_FIELDS = ("wall_s", "solve_ms_mean", "solve_ms_p95", "solve_ms_p99", "solve_ms_max", "deadline_misses",
                     "attempts", "node")


class CampaignError(RuntimeError):
    pass


def fly_one(row: dict, mission_bytes: bytes, timeout_s: float, instance_start: int, log_dir: str | None,
            keep_log: bool) -> dict:
    """One flight, in a Ray worker: the result row's figures, plus the log's bytes when it travels back."""
    from sitl import launcher
    from sitl.cli import fly_child_args
    from sitl.ground.mission_file import MissionFileError

    with tempfile.TemporaryDirectory(prefix="quadpilot-flight-") as tmp:
        mission = Path(tmp) / Path(row["mission_file"]).name
        mission.write_bytes(mission_bytes)
        local_log = Path(log_dir or tmp) / f"{row['id']}.mcap"
        local_log.parent.mkdir(parents=True, exist_ok=True)
        args = campaign_spec._fly_parser().parse_args(campaign_spec.fly_argv(row, str(mission)))
        out = {"outcome": "ok", "reason": "", "node": os.uname().nodename}
        with open(local_log.with_suffix(".txt"), "w") as transcript:
            try:
                figures = launcher.fly_mission(str(mission), str(local_log), args.controller, args.speed,
                                               args.seed, timeout_s + GCS_GRACE_S, *fly_child_args(args),
                                               instance_start=instance_start, out=transcript)
            except (launcher.FlyError, MissionFileError) as exc:
                figures = {"wall_s": None}
                out |= {"outcome": "failed", "reason": str(exc)}
                if local_log.exists():  # what was flown before it failed
                    figures = launcher.summary.summarize(local_log) | figures
        if "error" in figures and out["outcome"] == "ok":
            out |= {"outcome": "failed", "reason": figures["error"]}
        out |= {k: figures.get(k) for k in FIGURES} | {"wall_s": figures.get("wall_s")}
        if keep_log and not log_dir and local_log.exists():
            out["log_bytes"] = local_log.read_bytes()
            out["transcript"] = local_log.with_suffix(".txt").read_text()
        return out


def run_flights(rows: list[dict], out_dir: str | Path, *, workers: int | None = None, address: str | None = None,
                retries: int = 2, timeout_s: float = 600.0, keep_logs: bool = True, log_dir: str | None = None,
                resume: bool = False, progress=None, label: str = "campaign") -> list[dict]:
    """Fly `rows` on Ray and return their result rows in the same order (see the module docstring).
    `progress(text, final)` receives the progress line; default: a bar on stderr."""
    try:
        import ray
    except ImportError:
        raise CampaignError("Ray is not installed (the campaign extra): pip install 'quadpilot[campaign]'") from None

    fly = campaign_spec._fly_parser()
    for row in rows:  # a row fly would refuse fails here, before anything flies
        try:
            fly.parse_args(campaign_spec.fly_argv(row))
        except campaign_spec._ArgumentError as exc:
            raise CampaignError(f"{row['mission']} with {row['controller']}: fly refuses {exc}") from None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    journal = out_dir / JOURNAL
    done = read_journal(journal) if resume else {}
    if not resume:
        journal.write_text("")
    results = {r["id"]: done[r["id"]] for r in rows if r["id"] in done}
    todo = [r for r in rows if r["id"] not in results]
    progress = progress or ProgressBar(label)
    if todo:
        _init_ray(ray, workers, address)
        concurrency = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        task = ray.remote(num_cpus=1, max_retries=0)(fly_one)
        logs = out_dir / "logs"
        with open(journal, "a") as sink:
            for result in _schedule(ray, task, todo, concurrency, retries, timeout_s, keep_logs, log_dir,
                                    progress, len(results)):
                if "log_bytes" in result:
                    logs.mkdir(exist_ok=True)
                    (logs / f"{result['id']}.mcap").write_bytes(result.pop("log_bytes"))
                    (logs / f"{result['id']}.txt").write_text(result.pop("transcript"))
                    result["log"] = f"logs/{result['id']}.mcap"
                elif keep_logs and log_dir and result["outcome"] == "ok":
                    result["log"] = str(Path(log_dir) / f"{result['id']}.mcap")
                else:
                    result["log"] = None
                results[result["id"]] = result
                sink.write(json.dumps(result) + "\n")
                sink.flush()
    else:
        progress(f"{label}: all {len(rows)} flights have results in {journal}; nothing to fly", True)
    return [results[r["id"]] for r in rows]


def run_named(rows: list[dict], out_dir: Path, names: list[str], label: str, log=None) -> list[dict]:
    """run_flights for a bench (local Ray, a flight per core, a progress bar): each flight's log moved
    to out_dir/NAME.mcap, its result's "log" that path (None where the flight left none)."""
    results = run_flights(rows, out_dir, progress=ProgressBar(label, log))
    for result, name in zip(results, names):
        if result["log"]:
            path = out_dir / f"{name}.mcap"
            (out_dir / result["log"]).replace(path)
            result["log"] = str(path)
    return results


def _schedule(ray, task, todo, concurrency, retries, timeout_s, keep_logs, log_dir, progress, already):
    """Keep `concurrency` flights in the air; yield each finished flight's result row."""
    pending = list(reversed(todo))  # popped from the end: rows in order
    attempts = {r["id"]: 0 for r in todo}
    free_slots = list(reversed(range(concurrency)))
    running: dict = {}  # ref -> (row, slot, started)
    cancelled: set = set()  # refs the runner cancelled for overrunning timeout_s
    failed = retried = finished = 0
    start = time.monotonic()
    mission_refs = {}
    total = len(todo)
    while pending or running:
        while pending and free_slots:
            row, slot = pending.pop(), free_slots.pop()
            path = row["mission_file"]
            if path not in mission_refs:
                mission_refs[path] = ray.put(Path(path).read_bytes())
            attempts[row["id"]] += 1
            ref = task.remote(row, mission_refs[path], timeout_s, INSTANCE_BASE + slot * INSTANCE_STRIDE, log_dir,
                              keep_logs)
            running[ref] = (row, slot, time.monotonic())
        ready, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
        now = time.monotonic()
        for ref in ready:
            row, slot, _ = running.pop(ref)
            free_slots.append(slot)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:  # a bug in the task, not a lost worker: no retry
                result = {"outcome": "failed", "reason": f"task error: {str(exc).strip().splitlines()[-1]}"}
            except ray.exceptions.RayError as exc:  # the worker died, or we cancelled it for overrunning
                reason = (f"timed out after {timeout_s:g} s" if ref in cancelled
                          else f"worker lost: {type(exc).__name__}")
                if attempts[row["id"]] <= retries:
                    retried += 1
                    pending.append(row)
                    continue
                result = {"outcome": "failed", "reason": f"{reason} (after {attempts[row['id']]} attempts)"}
            finished += 1
            failed += result["outcome"] != "ok"
            yield row | {"attempts": attempts[row["id"]]} | result
        for ref, (_, _, started) in running.items():
            if now - started > timeout_s and ref not in cancelled:
                ray.cancel(ref, force=True)  # kills the worker; its flight's processes die with it
                cancelled.add(ref)
        eta = (now - start) / finished * (total - finished) if finished else None
        progress(_progress_line(already + finished, already + total, len(running), failed, retried, eta),
                 not pending and not running)


def _progress_line(done, total, running, failed, retried, eta_s) -> str:
    width = 24
    filled = int(width * done / total) if total else width
    eta = "ETA --" if eta_s is None else f"ETA {int(eta_s // 60)}m{int(eta_s % 60):02d}s"
    return (f"[{'#' * filled}{'.' * (width - filled)}] {done}/{total} done, {running} running, {failed} failed"
            + (f", {retried} retried" if retried else "") + f", {eta}")


class ProgressBar:
    """One line on stderr, redrawn in place on a terminal; elsewhere (CI logs, `write` given) a line
    per change of the counts."""

    def __init__(self, label: str, write=None, stream=sys.stderr):
        self.label, self.stream, self.last = label, stream, None
        self.tty = write is None and stream.isatty()
        self.write = write or (lambda text: print(text, file=stream, flush=True))

    def __call__(self, text: str, final: bool) -> None:
        counts = text.split(", ETA")[0]
        if self.tty:
            self.stream.write(f"\r{self.label}: {text}\033[K" + ("\n" if final else ""))
            self.stream.flush()
        elif counts != self.last or final:
            self.write(f"{self.label}: {text}")
        self.last = counts


def read_journal(path: Path) -> dict[str, dict]:
    """Results by id; a line cut short by a crash is skipped (that flight flies again)."""
    results = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            results[row["id"]] = row
    return results


def _init_ray(ray, workers: int | None, address: str | None) -> None:
    if ray.is_initialized():
        return
    # Local by default: a private Ray with `workers` CPUs; or a running cluster ("auto", ray://host:port).
    options = dict(log_to_driver=False, configure_logging=True, logging_level="warning")
    if address:
        ray.init(address=address, **options)
    else:
        ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, **options)


def campaign(spec_path: str, out: str | None, address: str | None, workers: int | None, resume: bool,
             log_dir: str | None, no_logs: bool) -> int:
    """`quadpilot campaign`: exit 0 when every flight flew, 1 when one failed, 2 for a bad spec or --out."""
    from sitl.tools import campaign_report

    try:
        spec = campaign_spec.load(spec_path)
    except campaign_spec.SpecError as exc:
        print(f"quadpilot campaign: {exc}", file=sys.stderr)
        return 2
    if workers is not None and workers < 1:
        print("quadpilot campaign: --workers must be 1 or more", file=sys.stderr)
        return 2
    out_dir = Path(out or f"logs/campaign-{spec.name}")
    if not resume and read_journal(out_dir / JOURNAL):
        print(f"quadpilot campaign: {out_dir} already holds results ({JOURNAL}); --resume continues that "
              "campaign, or choose another --out", file=sys.stderr)
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "spec.toml").write_bytes(Path(spec_path).read_bytes())
    print(f"quadpilot campaign: {spec.name}: {len(spec.rows)} flights, seed {spec.seed}, results in {out_dir}",
          file=sys.stderr, flush=True)
    try:
        results = run_flights(spec.rows, out_dir, workers=workers, address=address, retries=spec.retries,
                              timeout_s=spec.timeout_s, keep_logs=spec.keep_logs and not no_logs,
                              log_dir=log_dir, resume=resume, label=spec.name)
    except CampaignError as exc:  # nothing flew: no Ray, or a row fly refuses
        print(f"quadpilot campaign: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        journal = read_journal(out_dir / JOURNAL)
        results = [journal[r["id"]] for r in spec.rows if r["id"] in journal]
        print(f"\nquadpilot campaign: interrupted after {len(results)} of {len(spec.rows)} flights; "
              f"the report covers those, --resume flies the rest", file=sys.stderr)
        if results:
            campaign_report.write(results, out_dir, f"Campaign {spec.name} (seed {spec.seed}), partial: "
                                  f"{len(results)} of {len(spec.rows)} flights", spec.conditions, spec.sampled)
        return 130
    summary = campaign_report.write(results, out_dir, f"Campaign {spec.name} (seed {spec.seed})",
                                    spec.conditions, spec.sampled)
    print(campaign_report.format_summary(summary, spec.conditions))
    failed = sum(r["outcome"] != "ok" for r in results)
    print(f"\n{len(results)} flights, {failed} failed; report {out_dir / 'index.html'}, rows {out_dir / 'flights.parquet'}")
    return 1 if failed else 0


def add_campaign_parser(subparsers) -> None:
    p = subparsers.add_parser("campaign", help="many seeded SITL flights from a spec, on Ray, with statistics",
                              description="Exit codes: 0 every flight flew, 1 a flight failed, 2 bad spec or --out. "
                                          "Specs: mission_files/campaigns/README.md")
    p.add_argument("spec", help="campaign spec, TOML (e.g. mission_files/campaigns/smoke.toml)")
    p.add_argument("--out", help="results directory (default logs/campaign-<name>)")
    p.add_argument("--address", help="a running Ray cluster: 'auto' (this node's, from `ray start`) or "
                                     "ray://HOST:PORT; default a private local Ray")
    p.add_argument("--workers", type=int, help="flights at once (default: the cores here, or the cluster's CPUs)")
    p.add_argument("--resume", action="store_true", help="keep the results in --out and fly only the rest")
    p.add_argument("--log-dir", help="workers write flight logs here (a path every node shares) instead of "
                                     "returning them through Ray into OUT/logs")
    p.add_argument("--no-logs", action="store_true", help="keep no flight logs, only the result rows")
    p.set_defaults(func=lambda a: campaign(a.spec, a.out, a.address, a.workers, a.resume, a.log_dir, a.no_logs))
