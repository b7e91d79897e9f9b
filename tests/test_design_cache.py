"""The linear designs' cache (autopilot/control/design_cache.py): a design read back is the computed
one to the bit, a different input is designed anew, and a bad entry is designed again, never raised."""

from __future__ import annotations

import sys

import numpy as np

from autopilot.control import design_cache, linear, lqr, ocp

MODULES = [sys.modules[__name__]]


def counted(result):
    calls = []

    def compute():
        calls.append(1)
        return result

    return compute, calls


def test_a_design_is_computed_once_and_read_back_exactly(tmp_path):
    gain = np.random.default_rng(1).normal(size=(4, 12))
    compute, calls = counted({"gain": gain, "gamma": np.float64(0.1) + 1e-17})
    inputs = {"a": np.eye(3), "b": np.ones((3, 2))}
    first = design_cache.cached("t", inputs, compute, MODULES, tmp_path)
    second = design_cache.cached("t", inputs, compute, MODULES, tmp_path)
    assert len(calls) == 1
    assert second["gain"].tobytes() == gain.tobytes() and second["gamma"] == first["gamma"]


def test_other_inputs_or_tag_are_designed_anew(tmp_path):
    compute, calls = counted({"gain": np.zeros(2)})
    design_cache.cached("t", {"a": np.eye(2)}, compute, MODULES, tmp_path)
    design_cache.cached("t", {"a": np.eye(2) * (1 + 1e-15)}, compute, MODULES, tmp_path)  # one ulp moves the key
    design_cache.cached("u", {"a": np.eye(2)}, compute, MODULES, tmp_path)
    assert len(calls) == 3


def test_a_corrupt_or_truncated_entry_is_designed_again(tmp_path):
    inputs = {"a": np.eye(2)}
    compute, calls = counted({"gain": np.arange(3.0)})
    design_cache.cached("t", inputs, compute, MODULES, tmp_path)
    (entry,) = (tmp_path / "designs").glob("t-*.npz")
    good = entry.read_bytes()
    for bad in (b"garbage" * 10, good[: len(good) // 2], b""):
        entry.write_bytes(bad)
        assert design_cache.cached("t", inputs, compute, MODULES, tmp_path)["gain"].tolist() == [0.0, 1.0, 2.0]
        assert entry.read_bytes() == good  # written whole again
    assert len(calls) == 4
    assert not list((tmp_path / "designs").glob(".*"))  # no temporary file left behind


def test_an_unwritable_cache_still_designs(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    compute, calls = counted({"gain": np.ones(2)})
    assert design_cache.cached("t", {"a": np.eye(2)}, compute, MODULES, blocked)["gain"].tolist() == [1.0, 1.0]
    assert len(calls) == 1


def test_the_controllers_gains_are_the_same_designed_or_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADPILOT_CACHE_DIR", str(tmp_path))
    config = ocp.OcpConfig(variant="plain")
    designed = (lqr.HoverLqr(config, 0.01).gain, linear.design_lqi(config, 0.01), *linear.design_hinf(config))
    assert len(list((tmp_path / "designs").glob("*.npz"))) == 3
    cached = (lqr.HoverLqr(config, 0.01).gain, linear.design_lqi(config, 0.01), *linear.design_hinf(config))
    for a, b in zip(designed, cached):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert isinstance(cached[3], float)
