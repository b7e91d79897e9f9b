"""The per-instance port table that the simulator, the autopilot, the launcher and the tests share."""

from __future__ import annotations

import subprocess
import sys

import pytest

from autopilot.mavlink.ports import HOST, ports
from sitl.launcher import claimed_instance


def test_instance_offsets_every_port_from_px4s_numbers():
    p = ports(3)
    assert (p.sim, p.gcs_bind, p.qgc, p.api) == (4563, 18573, 14553, 14543)
    assert p.sim_address == (HOST, 4563) and p.gcs_bind_address == (HOST, 18573)
    assert p.gcs_targets == ((HOST, 14553), (HOST, 14543))
    assert len(set(p.all)) == 4


def test_a_negative_instance_is_refused():
    with pytest.raises(ValueError):
        ports(-1)


def _claim_in_another_process(start: int) -> int:
    """The instance a separate process claims from `start` while this one holds its claims."""
    code = f"from sitl.launcher import claimed_instance\nwith claimed_instance({start}) as i:\n    print(i)"
    return int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def test_a_claimed_instance_is_never_taken_by_another_process_nor_through_px4s_overlap():
    # pytest workers and campaign workers pick at once, before their children bind anything
    with claimed_instance(400) as first:
        assert _claim_in_another_process(first) == first + 1
        # PX4's table: instance i+10's API port is instance i's QGC port, which nothing need bind
        assert ports(first + 10).api == ports(first).qgc
        assert _claim_in_another_process(first + 10) == first + 11
        with claimed_instance(first) as second:  # this process's own claims count too
            assert second == first + 1
    assert _claim_in_another_process(first) == first  # released with the block
