"""The paper's baselines (autopilot/control/linear.py): stable designs, and they fly in SITL."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.control import linear, ocp
from autopilot.logging.reader import Log, read_log
from sitl.tools import summary
from sitl.tools.bench_paper import PUSH, disturbance_figures, format_tables, verdict
from tests.test_sitl import ROOT, fly

CONFIG = ocp.OcpConfig(variant="plain")
PERIOD = 0.01


def test_lqi_closes_a_stable_loop_on_the_design_model():
    a, b, _ = linear.hover_model(CONFIG, PERIOD)
    aa, bb = linear.augment_discrete(a, b, PERIOD)
    gain = linear.design_lqi(CONFIG, PERIOD)
    assert np.abs(np.linalg.eigvals(aa - bb @ gain)).max() < 1.0


def test_hinf_closes_a_stable_loop_on_the_design_model():
    gain, gamma = linear.design_hinf(CONFIG)
    assert np.isfinite(gamma) and gamma > 0
    a, b, _ = linear.hover_model(CONFIG, PERIOD)  # applied at the control rate: stable there too
    aa, bb = linear.augment_discrete(a, b, PERIOD)
    assert np.abs(np.linalg.eigvals(aa - bb @ gain)).max() < 1.0
    lqi_gain = linear.design_lqi(CONFIG, PERIOD)
    assert np.abs(gain).max() > np.abs(lqi_gain).max()  # it guards the worst case: a stiffer loop


def test_heading_frame_error_is_invariant_to_yaw():
    """The hover model is designed at yaw 0; the error state must look the same at any heading."""
    ref = np.zeros(ocp.NX)
    x = np.zeros(ocp.NX)
    errors = []
    for yaw in (0.0, 1.0, -2.5):
        c, s = np.cos(yaw / 2), np.sin(yaw / 2)
        ref[6:10] = (c, 0, 0, s)
        body_offset = np.array([0.3, -0.1, 0.2])  # metres ahead, left, up in the reference heading
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        x[0:3] = rot @ body_offset
        x[6:10] = ref[6:10]
        errors.append(linear.heading_frame_error(x, ref))
    for e in errors[1:]:
        np.testing.assert_allclose(e, errors[0], atol=1e-12)


@pytest.mark.sitl
@pytest.mark.parametrize("controller", ["lqi", "hinf"])
def test_baseline_flies_the_square(tmp_path, controller):
    result = fly(ROOT / "mission_files" / "square.plan", tmp_path / f"{controller}.mcap", "--controller", controller,
                 "--world", "ideal")  # the baseline's figure in its design model's world
    assert result.returncode == 0, result.stderr[-2000:]
    log = read_log(tmp_path / f"{controller}.mcap")  # once, for the figures and the topics
    s = summary.figures(log)
    assert s["final_state"] == "landed"
    assert s["rmse_m"] < 0.05
    assert "/nmpc/status" not in log.topics  # nothing was solved


def test_paper_tables_and_verdict_format():
    table2 = [{"trajectory": "square", "controller": c, "rmse_m": r, "power_eq8_mean": 6800.0,
               "shaft_power_w_mean": 136.0, "energy_j": e, "energy_eq8": e * 50, "paper_rmse_m": None,
               "paper_power_kw": None, "paper_energy_kj": None}
              for c, r, e in (("nmpc-aero", 0.004, 8710.0), ("lqi", 0.013, 8712.0), ("hinf", 0.009, 8715.0))]
    v = verdict(table2)
    assert v == [{"trajectory": "square", "rmse_ratio_to_best_baseline": pytest.approx(0.004 / 0.009),
                  "energy_ratio_to_lqi": pytest.approx(8710 / 8712), "rmse_target_met": True,
                  "energy_target_met": True}]
    text = format_tables({"table1": [], "table2": table2, "disturbance": [], "verdict": v})
    assert "square" in text and "met" in text


def test_disturbance_figures_are_taken_where_the_push_really_was():
    t = np.arange(0.5, 16.0, 0.01)  # the mission started at 0.5 s of simulation time, not at 0
    t0, t1 = PUSH[0], PUSH[0] + PUSH[2]
    bump = np.where(t < t0, 0.0, np.where(t < t1, 0.3 * (t - t0) / (t1 - t0), 0.3 * np.exp(-(t - t1) / 0.2)))
    ref = [{"t": float(ti), "position": [0.0, 0.0, 2.0]} for ti in t]
    truth = [{"t": float(ti), "position": [float(b), 0.0, 2.0]} for ti, b in zip(t, bump)]
    phases = [{"t": 0.5, "state": "takeoff"}, {"t": 2.5, "state": "mission"}, {"t": 15.0, "state": "land"}]
    log = Log("synthetic", {"/reference": ref, "/vehicle/truth": truth, "/mission/current": phases})
    d = disturbance_figures(log)
    # exp(-dt / 0.2) * 0.3 < 0.05 after 0.36 s: the recovery from the push's real end
    assert d["peak_error_m"] == pytest.approx(0.3, abs=0.01)
    assert d["recovery_s"] == pytest.approx(0.2 * np.log(0.3 / 0.05), abs=0.02)
    assert d["push_after_mission_start_s"] == pytest.approx(t0 - 0.5)
    late = Log("late", {"/reference": ref, "/vehicle/truth": truth,
                        "/mission/current": [{"t": 0.5, "state": "takeoff"}, {"t": 9.0, "state": "mission"}]})
    with pytest.raises(RuntimeError, match="did not fall within the logged hover"):
        disturbance_figures(late)


# The README's headline figures (on the true state, seed 0): the square's RMSE 0.002 m, and on the helix
# the NMPC at 0.11 of the better of LQI's and H-infinity's RMSE. Guarded within a factor of 2.
README_SQUARE_TRUTH_RMSE_M = 0.002
README_HELIX_RATIO = 0.11


@pytest.mark.sitl
def test_headline_square_rmse_on_the_true_state_is_within_2x_of_the_readme(tmp_path):
    log = tmp_path / "square.mcap"
    result = fly(ROOT / "mission_files" / "square.plan", log, "--world", "ideal", "--estimator", "truth",
                 "--sensors", "ideal", timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    assert summary.summarize(log)["rmse_m"] <= 2 * README_SQUARE_TRUTH_RMSE_M


@pytest.mark.sitl
def test_headline_nmpc_beats_lqi_and_hinf_on_the_helix_by_the_readmes_ratio(tmp_path):
    rmse = {}
    for controller in ("nmpc-aero", "lqi", "hinf"):
        log = tmp_path / f"{controller}.mcap"
        result = fly(ROOT / "mission_files" / "helical.plan", log, "--controller", controller, "--world", "ideal",
                     "--estimator", "truth", "--sensors", "ideal", timeout=900)
        assert result.returncode == 0, result.stderr[-2000:]
        rmse[controller] = summary.summarize(log)["rmse_m"]
    assert rmse["nmpc-aero"] <= 2 * README_HELIX_RATIO * min(rmse["lqi"], rmse["hinf"]), rmse
