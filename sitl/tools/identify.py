"""`quadpilot identify LOG... --out MODEL.json`: the NMPC's aero model fitted to logged flights.

Least squares on the body-frame force balance, one row per axis per control tick in the air
(height above GROUND_EFFECT_HEIGHT_M, armed and flying), from the log's estimator state (velocity v,
attitude), IMU specific force a (less the EKF's accelerometer bias) and the rotor speeds the mixer commanded,
passed through the airframe's first-order motor lag (exactly, each command held for its tick) to give
the rotor speeds w_i and thrusts t_i = kT w_i^2 the vehicle flew, with v_b = R^T v, W = sum_i w_i:

    m a_x = -k_d W v_bx - c_x v_bx |v_bx|
    m a_y = -k_d W v_by - c_y v_by |v_by|
    m a_z =  s sum_i t_i - k_z W v_bz - c_z v_bz |v_bz| + k_h 4 (v_bx^2 + v_by^2),  c_z the airframe's

for the hover-thrust scale s (the thrust a newton of command really gives: mass and kT error
together), rotor drag k_d, k_z (Faessler et al., RA-L 2018), the paper's eq. 4 quadratic drag c and
translational lift k_h (fitted so it does not bias the others; the OCP does not use it). c_z is held
at the airframe's: at the vertical body speeds flown (a few m/s) it is a twentieth of k_z W and the
two are nearly collinear (fitted together, k_z takes what is c_z's). Each comes
with its 95% confidence half-width (1.96 standard errors, from the residual variance and the normal
matrix) and the fit's residual RMS. The air is taken as still: fly identification flights with
`--turbulence none` (gusts are an unmeasured input and bias drag low). A log whose regressors are too
alike (hover, slow straight legs) is refused: the normalised regressor matrix's condition number
must be under MAX_CONDITION and the body speed must reach MIN_SPEED_M_S.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from autopilot.airframe import QUADX_1KG
from autopilot.geometry import quat_to_rot
from autopilot.logging.reader import read_log

GROUND_EFFECT_HEIGHT_M = 1.0
MIN_SPEED_M_S = 1.5
MAX_CONDITION = 200.0
Z95 = 1.96
UNKNOWNS = ("hover_thrust_scale", "rotor_drag_xy", "rotor_drag_z", "drag_x", "drag_y", "translational_lift")
TOPICS = ("/control/input", "/estimator/state", "/sensors/imu", "/estimator/status", "/vehicle/status")


class IdentifyError(RuntimeError):
    pass


# What fitting logs that cannot give a model raises: too little excitation (IdentifyError), a missing
# or unreadable file, a log without the topics or fields the fit needs.
FIT_ERRORS = (IdentifyError, OSError, KeyError, ValueError)


def _interp(t, ts, values):
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        return np.interp(t, ts, values)
    return np.column_stack([np.interp(t, ts, values[:, i]) for i in range(values.shape[1])])


def _motor_lag(t, commands, time_constant):
    """Rotor speeds at the ticks t from the commands (n, 4), each held until the next tick."""
    out = np.empty_like(commands)
    w = commands[0]
    for k in range(len(t)):
        if k:
            w = commands[k - 1] + (w - commands[k - 1]) * np.exp(-(t[k] - t[k - 1]) / time_constant)
        out[k] = w
    return out


def regression_rows(path, airframe=QUADX_1KG) -> tuple[np.ndarray, np.ndarray, float]:
    """(A, b, peak body speed) of one log: A theta = b, theta in UNKNOWNS order, rows x, y, z per tick."""
    log = read_log(path, TOPICS)
    for topic in TOPICS[:3]:
        if not log.topics.get(topic):
            raise IdentifyError(f"{path}: no {topic} messages: not a flight log")
    t = log.array("/control/input", "t")
    speeds = _motor_lag(t, log.array("/control/input", "rotor_speed_rad_s"), airframe.motor_time_constant_s)
    thrusts = airframe.k_thrust * speeds ** 2
    st = log.array("/estimator/state", "t")
    pos = _interp(t, st, log.array("/estimator/state", "position"))
    vel = _interp(t, st, log.array("/estimator/state", "velocity"))
    quat = _interp(t, st, log.array("/estimator/state", "quaternion"))
    it = log.array("/sensors/imu", "t")
    accel = _interp(t, it, log.array("/sensors/imu", "accel_m_s2"))
    if log.topics.get("/estimator/status"):
        bt = log.array("/estimator/status", "t")
        accel = accel - _interp(t, bt, log.array("/estimator/status", "accel_bias_m_s2"))
    flying = pos[:, 2] > GROUND_EFFECT_HEIGHT_M
    if log.topics.get("/vehicle/status"):
        vt = log.array("/vehicle/status", "t")
        flags = np.array([m["flying"] for m in log.topics["/vehicle/status"]], dtype=float)
        flying &= np.interp(t, vt, flags) > 0.5
    t, speeds, thrusts = t[flying], speeds[flying], thrusts[flying]
    vel, quat, accel = vel[flying], quat[flying], accel[flying]
    if len(t) < 100:
        raise IdentifyError(f"{path}: only {len(t)} control ticks above {GROUND_EFFECT_HEIGHT_M:g} m: too short to fit")
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    vb = np.einsum("nji,nj->ni", np.array([quat_to_rot(q) for q in quat]), vel)  # R^T v
    W = speeds.sum(axis=1)
    m = airframe.mass_kg
    n = len(t)
    A = np.zeros((3 * n, len(UNKNOWNS)))
    A[0::3, 1], A[0::3, 3] = -W * vb[:, 0], -vb[:, 0] * np.abs(vb[:, 0])
    A[1::3, 1], A[1::3, 4] = -W * vb[:, 1], -vb[:, 1] * np.abs(vb[:, 1])
    A[2::3, 0], A[2::3, 2] = thrusts.sum(axis=1), -W * vb[:, 2]
    A[2::3, 5] = 4.0 * (vb[:, 0] ** 2 + vb[:, 1] ** 2)
    force = m * accel
    force[:, 2] += airframe.drag_translational[2] * vb[:, 2] * np.abs(vb[:, 2])  # the held c_z term
    b = force.ravel()
    return A, b, float(np.linalg.norm(vb, axis=1).max())


def identify(paths, airframe=QUADX_1KG) -> dict:
    """The fit of the logs at `paths` (module docstring); IdentifyError when they cannot give one."""
    rows = [regression_rows(p, airframe) for p in paths]
    A = np.vstack([r[0] for r in rows])
    b = np.concatenate([r[1] for r in rows])
    peak = max(r[2] for r in rows)
    if peak < MIN_SPEED_M_S:
        raise IdentifyError(f"too little excitation: the body speed never reaches {MIN_SPEED_M_S:g} m/s "
                            f"(peak {peak:.2f} m/s); drag cannot be told from noise")
    scale = np.linalg.norm(A, axis=0)
    if (scale == 0).any():
        raise IdentifyError("too little excitation: a regressor is zero throughout")
    cond = float(np.linalg.cond(A / scale))
    if cond > MAX_CONDITION:
        raise IdentifyError(f"too little excitation: the regressors are nearly dependent (condition number "
                            f"{cond:.0f} > {MAX_CONDITION:g}); fly faster and in more directions")
    theta, *_ = np.linalg.lstsq(A, b, rcond=None)
    residual = b - A @ theta
    dof = max(len(b) - len(theta), 1)
    sigma2 = float(residual @ residual) / dof
    cov = sigma2 * np.linalg.inv(A.T @ A)
    half = Z95 * np.sqrt(np.diag(cov))
    fit = dict(zip(UNKNOWNS, theta.tolist()))
    return {
        "model": {"hover_thrust_scale": fit["hover_thrust_scale"], "rotor_drag_xy": fit["rotor_drag_xy"],
                  "rotor_drag_z": fit["rotor_drag_z"],
                  "drag_translational": [fit["drag_x"], fit["drag_y"], float(airframe.drag_translational[2])]},
        "translational_lift": fit["translational_lift"],
        "confidence_95": dict(zip(UNKNOWNS, half.tolist())),
        "residual_rms_m_s2": float(np.sqrt(np.mean(residual ** 2))) / airframe.mass_kg,
        "condition_number": cond, "peak_body_speed_m_s": peak, "samples": int(len(b) // 3),
        "logs": [str(p) for p in paths],
    }


def save(result: dict, path) -> None:
    """The fit as MODEL.json, what `--model` reads."""
    Path(path).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")


def format_fit(result: dict) -> str:
    half = result["confidence_95"]
    model = result["model"]
    values = {"hover_thrust_scale": model["hover_thrust_scale"], "rotor_drag_xy": model["rotor_drag_xy"],
              "rotor_drag_z": model["rotor_drag_z"], "drag_x": model["drag_translational"][0],
              "drag_y": model["drag_translational"][1], "translational_lift": result["translational_lift"]}
    lines = [f"{name:20s} {values[name]:12.4g}  +- {half[name]:.2g} (95%)" for name in UNKNOWNS]
    lines.insert(5, f"{'drag_z':20s} {model['drag_translational'][2]:12.4g}  (held at the airframe's)")
    lines.append(f"residual RMS         {result['residual_rms_m_s2']:12.3f} m/s^2 over {result['samples']} ticks "
                 f"(condition number {result['condition_number']:.0f})")
    return "\n".join(lines)


def main(args) -> int:
    try:
        result = identify(args.logs)
    except FIT_ERRORS as exc:
        print(f"quadpilot identify: {exc}", file=sys.stderr)
        return 1
    print(format_fit(result))
    if args.out:
        save(result, args.out)
        print(f"wrote {args.out} (fly it with --model {args.out})")
    return 0


def add_identify_parser(subparsers) -> None:
    p = subparsers.add_parser("identify", help="fit the NMPC's aero model (MODEL.json) to flight logs",
                              description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", help="MCAP flight logs (fly them with --turbulence none)")
    p.add_argument("--out", help="MODEL.json to write")
    p.set_defaults(func=main)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="quadpilot")
    add_identify_parser(parser.add_subparsers(dest="command", required=True))
    a = parser.parse_args()
    sys.exit(a.func(a))
