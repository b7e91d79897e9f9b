"""`quadpilot bench agile`: its bad input, its figures and its verdict without flying (fast lane), and
one real run of two flights on the campaign runner (sitl), after its two identification flights."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from autopilot.logging.reader import Log
from sitl.tools import bench_agile


@pytest.mark.parametrize("args, valid", [(["--missions", "helical,nope"], "helical"),
                                         (["--missions", "helical", "--controllers", "px4,pid"], "se3")])
def test_an_unknown_mission_or_controller_exits_2_with_the_valid_choices(args, valid):
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "bench", "agile", *args], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2
    assert "unknown" in out.stderr and "choose from" in out.stderr and valid in out.stderr


def test_input_rate_is_the_rms_change_of_rotor_thrust_per_second_over_the_mission():
    ticks = [{"t": 0.01 * k, "rotor_thrust_n": [2.45 + (0.01 if k % 2 else 0.0)] * 4} for k in range(100)]
    phases = [{"t": 0.0, "state": "takeoff"}, {"t": 0.2, "state": "mission"}, {"t": 0.8, "state": "land"}]
    log = Log("synthetic", {"/control/input": ticks, "/mission/current": phases})
    # 0.01 N up or down every 0.01 s: 1 N/s on every rotor
    assert bench_agile.input_rate_rms(log) == pytest.approx(1.0, rel=1e-9)


def row(controller, rmse, energy, completed=True, mission="helical"):
    return {"mission": mission, "world": "realistic", "controller": controller, "seed": 0, "completed": completed,
            "failure": None if completed else "fly exited 1: timeout", "rmse_m": rmse, "energy_j": energy}


def test_verdict_compares_with_the_better_baseline_and_px4s_energy():
    rows = [row("nmpc-aero", 0.01, 1030.0), row("px4", 0.05, 1000.0), row("se3", 0.02, 1010.0)]
    (v,) = bench_agile.verdict(rows)
    assert v["rmse_ratio_to_best_baseline"] == pytest.approx(0.5) and v["rmse_target_met"]
    assert v["energy_ratio_to_px4"] == pytest.approx(1.03) and v["energy_target_met"]
    (v,) = bench_agile.verdict([row("nmpc-aero", 0.011, 1031.0), *rows[1:]])
    assert not v["rmse_target_met"] and not v["energy_target_met"]


def test_a_mission_a_controller_did_not_complete_is_not_compared_and_says_why():
    rows = [row("nmpc-aero", 0.01, 1000.0), row("px4", None, None, completed=False), row("se3", 0.02, 1010.0)]
    (v,) = bench_agile.verdict(rows)
    assert not v["compared"] and "px4" in v["reason"]
    assert "not compared" in bench_agile.format_table({"rows": [r | {"max_error_m": None, "power_eq8_mean": None,
                                                                     "input_rate_rms": None, "solve_ms_median": None}
                                                                for r in rows], "verdict": [v]})


@pytest.mark.sitl
def test_bench_agile_flies_on_the_campaign_runner_and_judges_from_the_logs(agile_bench):
    import json

    from autopilot.logging.reader import read_log

    # conftest's agile_bench: `bench agile --missions crop_3x --controllers nmpc-aero,px4 --json --out DIR`,
    # run once (test_world_sitl identifies from its identification flights)
    out_dir, out = agile_bench
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert [(r["controller"], r["completed"]) for r in result["rows"]] == [("nmpc-aero", True), ("px4", True)]
    # nmpc-aero flew the model the bench identified in this world (the realistic world's rotor drag)
    model = result["identified_model"]
    assert json.loads(Path(model["path"]).read_text())["model"]["rotor_drag_xy"] > 0
    logs = [read_log(r["log"], ()) for r in result["rows"]]  # metadata and attachments: no message is needed
    assert [log.metadata["quadpilot"].get("model") for log in logs] == [model["path"], ""]
    for r, log in zip(result["rows"], logs):
        assert 0.0 < r["rmse_m"] < 0.5 and r["energy_j"] > 1000 and r["input_rate_rms"] > 0
        params = json.loads(next(a for a in log.attachments if a.name == "parameters.json").data)["params"]
        assert params["QP_TRAJ_TYPE"] == 1  # the minimum-jerk reference reached every flight
    assert result["verdict"][0]["compared"] is False  # se3 was not flown: no verdict on half a comparison
    for name in ("table.md", "table.csv", "overlay_crop_3x_default.png", "error_vs_speed.png"):
        assert (out_dir / name).stat().st_size > 0
