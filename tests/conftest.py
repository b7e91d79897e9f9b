"""The suite runs on every core (pytest-xdist, `--numprocesses auto --dist loadfile` in pyproject.toml, a
worker more than the cores: pytest_xdist_auto_num_workers; in one process, saying so, where xdist is
missing): a file's tests stay on one worker, so its module fixtures (a flight, an autopilot process) run
once. Workers start the longest files first so that they finish together. Builds (the NMPC, the EKF,
acados) are shared through the cache, one builder at a time (codegen.build_lock); SITL instances through
claims (launcher.claimed_instance); a flight or a bench run that several files judge is run once per run,
for every worker (fly_once, agile_bench)."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.launcher import claimed_instance, usable_cores

ROOT = Path(__file__).resolve().parents[1]

# Seconds per file (the suite on 3 workers, the mean of two runs on clean clones with a cold cache, the
# 2-core machine otherwise quiet: 1,094 s of tests in 366 and 386 s, f1c4014). Workers take the files in
# this table's order, then the others in collection order: longest first, but bench agile ahead of all,
# as test_world_sitl identifies from its flights (conftest's agile_bench) and would wait for them. Three
# workers start bench agile, the baselines and the campaign together; xdist hands a worker its next file
# once two of its current file's tests are left.
LONGEST_FIRST = {
    "test_bench_agile.py": 145,
    "test_baselines.py": 146,
    "test_campaign.py": 139,
    "test_sim_link.py": 119,
    "test_sitl_estimator.py": 72,
    "test_failsafe_flight.py": 51,
    "test_world_sitl.py": 49,
    "test_gcs_cli.py": 49,
    "test_mavproxy.py": 47,
    "test_mavsdk_drive.py": 43,
    "test_review.py": 41,
    "test_flight_log.py": 22,
    "test_mavsdk_fleet.py": 17,
    "test_sitl.py": 16,
    "test_offboard_pymavlink.py": 15,
    "test_mavsdk.py": 14,
    "test_gcs_protocol.py": 13,
    "test_offset_free.py": 12,
    "test_codegen.py": 10,
    "test_acados_peer.py": 9,
}


def pytest_addoption(parser: pytest.Parser, pluginmanager: pytest.PytestPluginManager) -> None:
    if not pluginmanager.has_plugin("xdist"):  # addopts name its options: accept them, run in one process
        group = parser.getgroup("xdist")
        group.addoption("--numprocesses", help="ignored: pytest-xdist is not installed")
        group.addoption("--dist", help="ignored: pytest-xdist is not installed")
        group.addoption("--no-loadscope-reorder", action="store_true", help="ignored: pytest-xdist is not installed")


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """`--numprocesses auto`: a worker more than the cores. A lockstep flight's two processes take
    turns, and the ground-station tests fly at real time, so a worker per core leaves about a quarter of
    the cores idle. On this 2-core machine, clean clones with a cold cache: 2 workers 420 and 432 s,
    3 workers 366 and 386 s, 4 workers 414 s (the flights contend)."""
    return usable_cores() + 1


def pytest_report_header(config: pytest.Config) -> str | None:
    if not config.pluginmanager.has_plugin("xdist"):
        return "pytest-xdist is not installed: one process (pip install '.[test]' runs the suite on every core)"
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # xdist's loadfile takes files in the order of their first test; sorted() keeps the order within a file.
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items[:] = sorted(items, key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture
def claim():
    """claim(start, count=1): the first free SITL instance from `start` (with count-1 more after it),
    claimed for this test so that no other worker's flight takes its ports."""
    with contextlib.ExitStack() as stack:
        yield lambda start, count=1: stack.enter_context(claimed_instance(start, count))


def _once(stem: Path, argv: list[str], timeout: float) -> subprocess.CompletedProcess:
    """`python -m sitl.cli ARGV` run once per run under `stem` (its .lock, .json): the first worker to ask
    runs it, holding the lock; the others wait on the lock and read its exit code and output."""
    done = stem.with_suffix(".json")
    with open(stem.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the worker dies
        if not done.exists():
            result = subprocess.run([sys.executable, "-m", "sitl.cli", *argv], cwd=ROOT, capture_output=True,
                                    text=True, timeout=timeout)
            done.write_text(json.dumps([result.returncode, result.stdout, result.stderr]))
    returncode, stdout, stderr = json.loads(done.read_text())
    return subprocess.CompletedProcess(argv, returncode, stdout, stderr)


@pytest.fixture(scope="session")
def shared_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory every xdist worker of this run sees (each worker's base directory is inside the run's;
    without xdist the base is the run's)."""
    base = tmp_path_factory.getbasetemp()
    shared = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "once"
    shared.mkdir(exist_ok=True)
    return shared


@pytest.fixture(scope="session")
def fly_once(shared_dir: Path):
    """fly_once(mission, *args, timeout=900) -> (log, CompletedProcess): `quadpilot fly MISSION --log LOG
    ARGS` flown once per run for every test that asks with the same arguments, whichever worker it is on
    (lockstep with a seed is deterministic: a second flight would be the same one, record for record)."""

    def fly_once(mission: Path, *args: str, timeout: float = 900) -> tuple[Path, subprocess.CompletedProcess]:
        key = hashlib.sha256(json.dumps([str(mission), *args, Path(mission).read_text()]).encode()).hexdigest()[:16]
        log = shared_dir / f"fly-{key}.mcap"
        return log, _once(shared_dir / f"fly-{key}", ["fly", str(mission), "--log", str(log), *args], timeout)

    return fly_once


# test_bench_agile's real run: nmpc-aero on the model the bench identifies and PX4's cascade, on crop_3x,
# the shortest of the bench's missions on its minimum-jerk reference (~55 s of flight; helical ~115 s)
AGILE_BENCH = ("--missions", "crop_3x", "--controllers", "nmpc-aero,px4")


@pytest.fixture(scope="session")
def agile_bench(shared_dir: Path) -> tuple[Path, subprocess.CompletedProcess]:
    """`quadpilot bench agile AGILE_BENCH --json --out DIR` run once per run: (DIR, CompletedProcess).
    test_bench_agile judges the bench; test_world_sitl identifies a model from the bench's two
    identification flights (the README's: `fly lemniscate --seed 1` and `fly helical_3x --seed 2` with
    nmpc-aero, no turbulence), which are the flights it would otherwise fly itself."""
    out = shared_dir / "bench-agile"
    return out, _once(out, ["bench", "agile", *AGILE_BENCH, "--json", "--out", str(out)], timeout=1200)
