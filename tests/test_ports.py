"""The per-instance port table that the simulator, the autopilot, the launcher and the tests share."""

from __future__ import annotations

import pytest

from autopilot.mavlink.ports import HOST, ports


def test_instance_offsets_every_port_from_px4s_numbers():
    p = ports(3)
    assert (p.sim, p.gcs_bind, p.qgc, p.api) == (4563, 18573, 14553, 14543)
    assert p.sim_address == (HOST, 4563) and p.gcs_bind_address == (HOST, 18573)
    assert p.gcs_targets == ((HOST, 14553), (HOST, 14543))
    assert len(set(p.all)) == 4


def test_a_negative_instance_is_refused():
    with pytest.raises(ValueError):
        ports(-1)
