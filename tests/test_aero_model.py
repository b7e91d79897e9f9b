"""The OCP's rotor-drag term, the MODEL.json it is loaded from, and `quadpilot identify`'s refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from autopilot import controllers
from autopilot.airframe import QUADX_1KG, REALISTIC
from autopilot.control import model, ocp
from sitl.vehicle import dynamics
from sitl.vehicle.dynamics import REALISTIC_EFFECTS, Dynamics

GOOD = {"hover_thrust_scale": 0.97, "rotor_drag_xy": 1.2e-4, "rotor_drag_z": 2.3e-4,
        "drag_translational": [0.005, 0.005, 0.01]}


def write(tmp_path, data, name="model.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_zero_rotor_drag_is_the_ocp_of_before():
    config = ocp.OcpConfig()
    assert config.rotor_drag == (0.0, 0.0)
    step, plain = ocp.thrust_step(config), model.rk4_step(config.airframe, "aero", config.dt, with_force=True)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, t, d = rng.standard_normal(13), rng.uniform(1, 4, 4), rng.standard_normal(3)
        # the same expression (only the mixer product's rounding differs: numbers here, symbols there)
        np.testing.assert_allclose(np.asarray(step(x, t, d)), np.asarray(plain(x, config.airframe.mixer @ t, d)),
                                   rtol=0, atol=1e-12)
    assert controllers.ocp_config("nmpc-aero").describe()["rotor_drag"] == (0.0, 0.0)


def test_rotor_drag_term_equals_the_truth_rotor_drag():
    """Level, 3 m/s east, rotors at hover: the model's drag force is the simulator's rotor drag (whose
    local airspeed equals v_b with no body rates)."""
    af = QUADX_1KG
    config = replace(ocp.OcpConfig(), rotor_drag=(REALISTIC.rotor_drag_xy, REALISTIC.rotor_drag_z),
                     airframe=replace(af, drag_translational=(0.0, 0.0, 0.0)))
    x = np.zeros(13)
    x[3:6], x[6] = (3.0, 0.0, -1.0), 1.0
    thrusts = np.full(4, af.hover_thrust_n / 4)
    f = ocp.thrust_step(config, dt=1e-6)
    accel = (np.asarray(f(x, thrusts, np.zeros(3))).ravel()[3:6] - x[3:6]) / 1e-6
    truth = Dynamics(replace(af, drag_translational=(0.0, 0.0, 0.0)),
                     replace(REALISTIC_EFFECTS, ground_effect=False), params=replace(REALISTIC, translational_lift=0.0))
    s = dynamics.initial_state(af, (0, 0, 20))
    s[dynamics.VEL] = x[3:6]
    s[dynamics.ROTOR_SPEED] = af.hover_rotor_speed_rad_s
    expected = truth.derivative(s, s[dynamics.ROTOR_SPEED] / af.rotor_speed_max_rad_s)[dynamics.VEL]
    np.testing.assert_allclose(accel, expected, atol=1e-4)
    assert accel[0] < -0.9  # the term is there: 1 N against 3 m/s


def test_model_file_sets_the_nmpc_aero_ocp(tmp_path):
    path = write(tmp_path, {"model": GOOD, "confidence_95": {}})
    aero, plain = controllers.ocp_config("nmpc-aero", str(path)), controllers.ocp_config("nmpc", str(path))
    assert aero.rotor_drag == (1.2e-4, 2.3e-4) and plain.rotor_drag == (0.0, 0.0)
    assert aero.airframe.mass_kg == pytest.approx(1.0 / 0.97) == plain.airframe.mass_kg
    assert controllers.ocp_config("nmpc-aero") == ocp.OcpConfig()


@pytest.mark.parametrize("data, field", [
    ("{not json", "not JSON"),
    ({k: v for k, v in GOOD.items() if k != "rotor_drag_z"}, "'rotor_drag_z' is missing"),
    (GOOD | {"rotor_drag_xy": -1e-4}, "'rotor_drag_xy' is negative"),
    (GOOD | {"drag_translational": [0.005, -0.1, 0.01]}, "'drag_translational' is negative"),
    (GOOD | {"drag_translational": [0.005, 0.01]}, "'drag_translational' must be three"),
    (GOOD | {"hover_thrust_scale": 0.6}, "'hover_thrust_scale' is 0.6: the model's mass would be off by more than 50%"),
    (GOOD | {"hover_thrust_scale": "1"}, "'hover_thrust_scale' must be a finite number"),
])
def test_bad_model_files_are_refused_with_one_line_naming_the_field(tmp_path, data, field):
    path = write(tmp_path, data)
    with pytest.raises(model.ModelFileError, match=field.replace("(", r"\(")):
        model.load_model_file(path)
    result = subprocess.run([sys.executable, "-m", "sitl.cli", "fly", "mission_files/square.plan", "--model", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and str(path) in result.stderr, result.stderr


def test_missing_model_file_is_refused(tmp_path):
    with pytest.raises(model.ModelFileError, match="cannot read"):
        model.load_model_file(tmp_path / "nope.json")
