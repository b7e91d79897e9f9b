"""The suite runs on every core (pytest-xdist, `--numprocesses auto --dist loadfile` in pyproject.toml; in
one process, saying so, where xdist is missing): a file's tests stay on one worker, so its module fixtures
(a flight, an autopilot process) run once. Workers start the longest files first so that they finish
together. Builds (the NMPC, the EKF, acados) are shared through the cache, one builder at a time
(codegen.build_lock); SITL instances through claims (launcher.claimed_instance)."""

from __future__ import annotations

import contextlib

import pytest

from sitl.launcher import claimed_instance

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
