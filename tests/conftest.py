"""The suite runs on every core (pytest-xdist, `--numprocesses auto --dist loadfile` in pyproject.toml; in
one process, saying so, where xdist is missing): a file's tests stay on one worker, so its module fixtures
(a flight, an autopilot process) run once. Workers start the longest files first so that they finish
together. Builds (the NMPC, the EKF, acados) are shared through the cache, one builder at a time
(codegen.build_lock); SITL instances through claims (launcher.claimed_instance)."""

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

from sitl.launcher import claimed_instance

ROOT = Path(__file__).resolve().parents[1]

# Seconds per file from `pytest --junitxml` (the suite on 2 workers, the 2-core machine at load 3-8), longest
# first. Only the order matters: a file missing here goes after these, in collection order.
LONGEST_FIRST = {
    "test_bench_agile.py": 456,
    "test_campaign.py": 377,
    "test_sim_link.py": 286,
    "test_baselines.py": 264,
    "test_sitl_estimator.py": 212,
    "test_world_sitl.py": 92,
    "test_sitl.py": 82,
    "test_failsafe_flight.py": 69,
    "test_mavproxy.py": 55,
    "test_gcs_cli.py": 50,
    "test_review.py": 49,
    "test_offset_free.py": 48,
    "test_mavsdk_drive.py": 48,
    "test_mavsdk_fleet.py": 41,
}


def pytest_addoption(parser: pytest.Parser, pluginmanager: pytest.PytestPluginManager) -> None:
    if not pluginmanager.has_plugin("xdist"):  # addopts name its options: accept them, run in one process
        group = parser.getgroup("xdist")
        group.addoption("--numprocesses", help="ignored: pytest-xdist is not installed")
        group.addoption("--dist", help="ignored: pytest-xdist is not installed")
        group.addoption("--no-loadscope-reorder", action="store_true", help="ignored: pytest-xdist is not installed")


def pytest_report_header(config: pytest.Config) -> str | None:
    if not config.pluginmanager.has_plugin("xdist"):
        return "pytest-xdist is not installed: one process (pip install '.[test]' runs the suite on every core)"
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # xdist's loadfile takes files in the order of their first test; sorted() keeps the order within a file.
    items[:] = sorted(items, key=lambda item: -LONGEST_FIRST.get(item.path.name, 0))


@pytest.fixture
def claim():
    """claim(start, count=1): the first free SITL instance from `start` (with count-1 more after it),
    claimed for this test so that no other worker's flight takes its ports."""
    with contextlib.ExitStack() as stack:
        yield lambda start, count=1: stack.enter_context(claimed_instance(start, count))


@pytest.fixture(scope="session")
def fly_once(tmp_path_factory: pytest.TempPathFactory):
    """fly_once(mission, *args, timeout=900) -> (log, CompletedProcess): `quadpilot fly MISSION --log LOG
    ARGS` flown once per run for every test that asks with the same arguments, whichever worker it is on
    (lockstep with a seed is deterministic: a second flight would be the same one, record for record).
    The first to ask flies it, holding a lock; the others wait on the lock and read its log and output."""
    # xdist's workers each have a base directory inside the run's; without xdist the base is the run's
    base = tmp_path_factory.getbasetemp()
    shared = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "fly-once"
    shared.mkdir(exist_ok=True)

    def fly_once(mission: Path, *args: str, timeout: float = 900) -> tuple[Path, subprocess.CompletedProcess]:
        argv = [str(mission), *args]
        key = hashlib.sha256(json.dumps([argv, Path(mission).read_text()]).encode()).hexdigest()[:16]
        log, done = shared / f"{key}.mcap", shared / f"{key}.json"
        with open(shared / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the worker dies
            if not done.exists():
                result = subprocess.run([sys.executable, "-m", "sitl.cli", "fly", str(mission), "--log", str(log),
                                         *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
                done.write_text(json.dumps([result.returncode, result.stdout, result.stderr]))
        returncode, stdout, stderr = json.loads(done.read_text())
        return log, subprocess.CompletedProcess(["fly", *argv], returncode, stdout, stderr)

    return fly_once
