"""Closed loop on the realistic world: identification flights (bench agile's, flown once for both
files), `quadpilot identify`, and the helix at three times the paper's speed flown by plain `nmpc` and
by `nmpc-aero` with the identified model, each figure read back from the MCAP logs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from autopilot import mission as m
from autopilot.airframe import REALISTIC
from autopilot.controllers import DEFAULT_CONTROLLER
from autopilot.geometry import DEFAULT_HOME
from autopilot.logging.reader import read_log
from sitl.ground.mission_file import save_plan
from sitl.tools import bench_agile, summary
from sitl.vehicle.aero import MotorSpread
from sitl.vehicle.world import SPREAD_STREAM
from tests.test_sitl import ROOT, fly

pytestmark = pytest.mark.sitl
MISSIONS = ROOT / "mission_files"
ID_FLIGHTS = (("lemniscate", 1), ("helical_3x", 2))  # (mission, seed), flown in still air


def identify(*args):
    return subprocess.run([sys.executable, "-m", "sitl.cli", "identify", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def identified(agile_bench, tmp_path_factory):
    # The identification flights are bench agile's (conftest's agile_bench, run once for both files):
    # `fly MISSION --turbulence none --seed S` with fly's default controller, as this file would fly them
    assert bench_agile.IDENTIFICATION == ID_FLIGHTS and DEFAULT_CONTROLLER == "nmpc-aero"
    bench_dir, bench = agile_bench
    assert bench.returncode == 0, bench.stderr[-2000:]
    logs = [bench_dir / f"identify-{name}-default-s{seed}.mcap" for name, seed in ID_FLIGHTS]
    for log, (name, seed) in zip(logs, ID_FLIGHTS):
        meta = read_log(log, ()).metadata["quadpilot"]
        assert meta["mission_file"].endswith(f"{name}.plan") and meta["seed"] == str(seed), meta
        assert meta["turbulence"] == "none" and meta["controller"] == "nmpc-aero", meta
    out = tmp_path_factory.mktemp("identify") / "model.json"
    result = identify(*logs, "--out", out)
    assert result.returncode == 0, result.stderr
    return out, json.loads(out.read_text())


def test_identify_recovers_the_simulators_rotor_drag_and_hover_thrust(identified):
    _, fit = identified
    model = fit["model"]
    assert model["rotor_drag_xy"] == pytest.approx(REALISTIC.rotor_drag_xy, rel=0.1)
    assert model["rotor_drag_z"] == pytest.approx(REALISTIC.rotor_drag_z, rel=0.1)
    # the truth's mean thrust coefficient over the two flights' motor spreads
    truth = np.mean([np.mean(MotorSpread.draw(np.random.default_rng([seed, SPREAD_STREAM])).thrust_scale)
                     for _, seed in ID_FLIGHTS])
    assert model["hover_thrust_scale"] == pytest.approx(truth, rel=0.1)
    assert fit["confidence_95"]["rotor_drag_xy"] < 0.1 * model["rotor_drag_xy"]
    assert 0 < fit["residual_rms_m_s2"] < 1.0


def test_identify_refuses_a_hover(tmp_path):
    lat, lon = (int(round(v * 1e7)) for v in DEFAULT_HOME[:2])
    items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=2.0, x=lat, y=lon),
             m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, param1=4.0, x=lat, y=lon, z=2.0),
             m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=lat, y=lon)]
    save_plan(tmp_path / "hover.plan", items, DEFAULT_HOME)
    assert fly(tmp_path / "hover.plan", tmp_path / "hover.mcap").returncode == 0
    result = identify(tmp_path / "hover.mcap", "--out", tmp_path / "model.json")
    assert result.returncode == 1 and "too little excitation" in result.stderr, result.stderr
    assert not (tmp_path / "model.json").exists()


def test_helical_3x_lands_and_the_identified_model_beats_plain_nmpc(identified, tmp_path):
    model, _ = identified
    rmse = {}
    for controller, extra in (("nmpc", ()), ("nmpc-aero", ("--model", str(model)))):
        log = tmp_path / f"{controller}.mcap"
        result = fly(MISSIONS / "helical_3x.plan", log, "--controller", controller, *extra, timeout=900)
        assert result.returncode == 0, result.stderr[-2000:]
        s = summary.summarize(log)
        assert s["final_state"] == "landed" and s["run"]["world"] == "realistic"
        rmse[controller] = s["rmse_m"]
    assert rmse["nmpc-aero"] < rmse["nmpc"], rmse
