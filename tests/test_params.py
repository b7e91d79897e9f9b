"""The parameter table and store: fixed set, checked values, persistence across restarts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from autopilot import commander, failsafe, failure_injection, navigator
from autopilot.control import ocp, px4
from autopilot.estimation import synthetic
from autopilot.mavlink import gcs
from autopilot.params import PARAMS, ParamError, ParamStore, nmpc_weights


def test_table_is_mavlink_ready_and_defaults_match_the_modules():
    names = [p.name for p in PARAMS]
    assert len(names) == len(set(names))
    assert all(len(n) <= 16 and n.isupper() for n in names)  # PARAM_VALUE.param_id is 16 chars
    for p in PARAMS:
        assert p.minimum <= p.default <= p.maximum, p.name
    weights = nmpc_weights(ParamStore())
    assert weights["state_weights"] == ocp.DEFAULT_STATE_WEIGHTS
    assert weights["input_weights"] == ocp.DEFAULT_INPUT_WEIGHTS


def test_table_gathers_the_owners_in_a_stable_order():
    assert PARAMS == (navigator.PARAMS + commander.PARAMS + ocp.PARAMS + navigator.ADDED_PARAMS + px4.PARAMS
                      + synthetic.PARAMS + gcs.PARAMS + failsafe.PARAMS
                      + failure_injection.PARAMS)
    # The PARAM_VALUE indices: the same names in the same order.
    assert [p.name for p in PARAMS] == [
        "MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "MPC_Z_VEL_MAX_UP", "MPC_LAND_SPEED", "MPC_ACC_HOR", "NAV_ACC_RAD",
        "QP_TRAJ_TYPE", "NAV_DLL_ACT", "COM_DL_LOSS_T", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "GF_MAX_HOR_DIST",
        "GF_MAX_VER_DIST", "QP_W_XY", "QP_W_Z", "QP_W_VXY", "QP_W_VZ", "QP_W_Q0",
        "QP_W_TILT", "QP_W_YAW", "QP_W_RATE", "QP_R_THRUST", "QP_R_TORQUE", "QP_TILT_MAX",
        "MPC_TKO_SPEED", "MPC_Z_VEL_MAX_DN", "MPC_XY_VEL_MAX", "RTL_RETURN_ALT", "MIS_DIST_1WP", "MPC_JERK_AUTO",
        *px4.PARAM_NAMES, "SENS_EN_GPSSIM", "SENS_EN_BAROSIM", "SENS_EN_MAGSIM", "MAV_SYS_ID",
        "BAT1_CAPACITY", "BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR", "COM_LOW_BAT_ACT", "GF_ACTION",
        "COM_POS_FS_DELAY", "COM_POS_FS_EPH", "EKF2_NOAID_TOUT", "FD_ACT_MOT_TOUT", "SYS_FAILURE_EN"]
    assert navigator.config_from_params(ParamStore()) == navigator.NavigatorConfig()


@pytest.mark.parametrize("name, value, match", [
    ("NO_SUCH_PARAM", 1.0, "no parameter"),
    ("MIS_TAKEOFF_ALT", 1000.0, "outside"),
    ("MIS_TAKEOFF_ALT", float("nan"), "not a number"),
    ("QP_TRAJ_TYPE", 0.5, "whole number"),
])
def test_bad_values_are_refused_and_change_nothing(name, value, match):
    store = ParamStore()
    before = store.values()
    with pytest.raises(ParamError, match=match):
        store.set(name, value)
    assert store.values() == before


def test_values_survive_a_restart_and_a_bad_file_does_not_stop_startup(tmp_path):
    path = tmp_path / "params.json"
    store = ParamStore(path=path)
    seen = []
    store.subscribe(lambda name, value: seen.append((name, value)))
    store.set("MPC_XY_CRUISE", 2.5)
    store.set("QP_TRAJ_TYPE", 1)
    assert seen == [("MPC_XY_CRUISE", 2.5), ("QP_TRAJ_TYPE", 1)]
    assert json.loads(path.read_text()) == {"MPC_XY_CRUISE": 2.5, "QP_TRAJ_TYPE": 1}
    again = ParamStore(path=path)
    assert again["MPC_XY_CRUISE"] == 2.5 and again["QP_TRAJ_TYPE"] == 1

    path.write_text('{"MPC_XY_CRUISE": 99, "NOPE": 1}')
    warnings = []
    store = ParamStore(path=path, warn=warnings.append)
    assert store["MPC_XY_CRUISE"] == 1.0  # out of range in the file: the default
    assert len(warnings) == 2
    path.write_text("{ not json")
    assert ParamStore(path=path, warn=warnings.append)["MPC_XY_CRUISE"] == 1.0


def test_a_run_override_wins_over_the_file_and_is_not_written_to_it(tmp_path):
    path = tmp_path / "params.json"
    path.write_text('{"QP_TRAJ_TYPE": 2, "MPC_XY_CRUISE": 2.5}')
    store = ParamStore(path=path, overrides={"QP_TRAJ_TYPE": 1})
    assert store["QP_TRAJ_TYPE"] == 1 and store["MPC_XY_CRUISE"] == 2.5
    store.set("MPC_XY_CRUISE", 3.0)  # a change made in flight is kept; the override is not
    assert json.loads(path.read_text()) == {"MPC_XY_CRUISE": 3.0}
    store.set("QP_TRAJ_TYPE", 0)
    assert json.loads(path.read_text()) == {"MPC_XY_CRUISE": 3.0, "QP_TRAJ_TYPE": 0}
    with pytest.raises(ParamError, match="outside"):
        ParamStore(overrides={"QP_TRAJ_TYPE": 7})


def test_fly_refuses_an_unknown_or_out_of_range_param_before_starting():
    for arg, why in (("NOPE=1", "no parameter 'NOPE'"), ("QP_TRAJ_TYPE=7", "outside"), ("QP_TRAJ_TYPE", "NAME=VALUE")):
        out = subprocess.run([sys.executable, "-m", "sitl.cli", "fly", "mission_files/square.plan", "--param", arg],
                             cwd=Path(__file__).parents[1], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and why in out.stderr, out.stderr
