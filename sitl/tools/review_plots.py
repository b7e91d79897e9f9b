"""The PNG plots of `quadpilot review`, one function per figure, each drawing one or more flights.

The first flight is drawn in full colour with its reference; a second (--compare) is overlaid
dashed, against its own reference only where the figure is about error (errors are per flight).
Figures take a `Flight` (a read Log and its label) and return the file name written into `out`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display, and no GUI toolkit needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from autopilot.logging.reader import Log  # noqa: E402
from sitl.tools import summary  # noqa: E402

STYLES = [{"color": None, "linestyle": "-"}, {"linestyle": "--"}]
AXES = "xyz"
DPI = 90


@dataclass
class Flight:
    label: str
    log: Log


def _has(log: Log, *topics: str) -> bool:
    return all(log.topics.get(t) for t in topics)


def _save(fig, out: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(out / name, dpi=DPI)
    plt.close(fig)
    return name


def airframe(log: Log) -> dict:
    try:
        return json.loads(log.metadata.get("quadpilot", {}).get("ocp", "{}")).get("airframe", {})
    except ValueError:
        return {}


def euler_deg(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (ZYX, deg) of [w, x, y, z] quaternions (n, 4), body FLU to world ENU."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.degrees(np.column_stack([roll, pitch, yaw]))


def path(flights: list[Flight], out: Path) -> str | None:
    """XY path and altitude against the reference."""
    if not _has(flights[0].log, "/vehicle/truth", "/reference"):
        return None
    fig, (ax_xy, ax_z) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.4]})
    for i, f in enumerate(flights):
        if not _has(f.log, "/vehicle/truth", "/reference"):
            continue
        p = f.log.array("/vehicle/truth", "position")
        t = f.log.array("/vehicle/truth", "t")
        r = f.log.array("/reference", "position")
        rt = f.log.array("/reference", "t")
        if i == 0:
            ax_xy.plot(r[:, 0], r[:, 1], color="0.6", linestyle=":", label="reference")
            ax_z.plot(rt, r[:, 2], color="0.6", linestyle=":", label="reference")
        ax_xy.plot(p[:, 0], p[:, 1], linestyle=STYLES[i]["linestyle"], label=f.label)
        ax_z.plot(t, p[:, 2], linestyle=STYLES[i]["linestyle"], label=f.label)
    ax_xy.set(xlabel="east x [m]", ylabel="north y [m]", title="XY path")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_z.set(xlabel="t [s]", ylabel="up z [m]", title="altitude")
    for ax in (ax_xy, ax_z):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, out, "path.png")


def _tracking(flights: list[Flight], out: Path, field: str, unit: str, name: str) -> str | None:
    if not _has(flights[0].log, "/vehicle/truth", "/reference"):
        return None
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    for i, f in enumerate(flights):
        if not _has(f.log, "/vehicle/truth", "/reference"):
            continue
        t = f.log.array("/vehicle/truth", "t")
        v = f.log.array("/vehicle/truth", field)
        rt = f.log.array("/reference", "t")
        r = f.log.array("/reference", field)
        err = np.column_stack([np.interp(rt, t, v[:, k]) for k in range(3)]) - r
        ls = STYLES[i]["linestyle"]
        for k in range(3):
            if i == 0:
                axes[k].plot(rt, r[:, k], color="0.6", linestyle=":", label="reference")
            axes[k].plot(t, v[:, k], linestyle=ls, label=f.label)
            axes[k].set_ylabel(f"{field[0]}{AXES[k]} [{unit}]")
        for k in range(3):
            axes[3].plot(rt, err[:, k], linestyle=ls, label=f"{f.label} {AXES[k]}")
    axes[3].set(ylabel=f"error [{unit}]", xlabel="t [s]")
    axes[0].set_title(f"{field} against reference (truth − reference below)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    return _save(fig, out, name)


def position(flights: list[Flight], out: Path) -> str | None:
    return _tracking(flights, out, "position", "m", "position.png")


def velocity(flights: list[Flight], out: Path) -> str | None:
    return _tracking(flights, out, "velocity", "m/s", "velocity.png")


def attitude(flights: list[Flight], out: Path) -> str | None:
    """Roll, pitch, yaw and body rates."""
    if not _has(flights[0].log, "/vehicle/truth"):
        return None
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for i, f in enumerate(flights):
        if not _has(f.log, "/vehicle/truth"):
            continue
        t = f.log.array("/vehicle/truth", "t")
        e = euler_deg(f.log.array("/vehicle/truth", "quaternion"))
        w = f.log.array("/vehicle/truth", "angular_velocity")
        ls = STYLES[i]["linestyle"]
        for k, name in enumerate(("roll", "pitch", "yaw")):
            axes[0].plot(t, e[:, k], linestyle=ls, label=f"{f.label} {name}")
        for k, name in enumerate(("p (x)", "q (y)", "r (z)")):
            axes[1].plot(t, w[:, k], linestyle=ls, label=f"{f.label} {name}")
    axes[0].set(ylabel="attitude [deg]", title="attitude (ZYX Euler, ENU/FLU) and body rates")
    axes[1].set(ylabel="body rate [rad/s]", xlabel="t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    return _save(fig, out, "attitude.png")


def inputs(flights: list[Flight], out: Path) -> str | None:
    """Thrust, torques and rotor speeds, with the rotor limits and saturated samples marked."""
    if not _has(flights[0].log, "/control/input"):
        return None
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for i, f in enumerate(flights):
        if not _has(f.log, "/control/input"):
            continue
        t = f.log.array("/control/input", "t")
        ls = STYLES[i]["linestyle"]
        axes[0].plot(t, f.log.array("/control/input", "thrust_n"), linestyle=ls, label=f"{f.label} thrust")
        tau = f.log.array("/control/input", "torque_nm")
        for k in range(3):
            axes[1].plot(t, tau[:, k], linestyle=ls, label=f"{f.label} τ{AXES[k]}")
        w = f.log.array("/control/input", "rotor_speed_rad_s")
        for k in range(4):
            axes[2].plot(t, w[:, k], linestyle=ls, linewidth=0.8, label=f"{f.label} rotor {k + 1}")
        af = airframe(f.log)
        lo, hi = af.get("rotor_speed_min_rad_s"), af.get("rotor_speed_max_rad_s")
        if hi is not None:
            if i == 0:
                for lim in (lo, hi):
                    axes[2].axhline(lim, color="red", linewidth=0.8, linestyle=":")
                kt = af.get("k_thrust")
                if kt:
                    axes[0].axhline(4 * kt * hi ** 2, color="red", linewidth=0.8, linestyle=":",
                                    label="max thrust")
            # Saturated while flying: on the ground every rotor sits at its lower limit by design.
            flying = _flying_mask(f.log, t)
            sat = ((w >= hi * (1 - 1e-3)) | (w <= lo + 1e-3 * hi)) & flying[:, None]
            rows, cols = np.nonzero(sat)
            if len(rows):
                axes[2].plot(t[rows], w[rows, cols], "rx", markersize=4, label=f"{f.label} saturated")
    axes[0].set(ylabel="thrust [N]", title="controller inputs (limits dotted red, saturation ×)")
    axes[1].set(ylabel="torque [N·m]")
    axes[2].set(ylabel="rotor speed [rad/s]", xlabel="t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    return _save(fig, out, "inputs.png")


def _flying_mask(log: Log, t: np.ndarray) -> np.ndarray:
    if not _has(log, "/reference"):
        return np.zeros(len(t), bool)
    rt = log.array("/reference", "t")
    return (t >= rt[0]) & (t <= rt[-1])


def power(flights: list[Flight], out: Path) -> str | None:
    """Power (both definitions) and cumulative energy."""
    if not _has(flights[0].log, "/power"):
        return None
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    twins = [ax.twinx() for ax in axes]
    for i, f in enumerate(flights):
        if not _has(f.log, "/power"):
            continue
        t = f.log.array("/power", "t")
        ls = STYLES[i]["linestyle"]
        axes[0].plot(t, f.log.array("/power", "power_eq8"), "C0", linestyle=ls, label=f"{f.label} eq. 8")
        twins[0].plot(t, f.log.array("/power", "shaft_power_w"), "C1", linestyle=ls, alpha=0.7,
                      label=f"{f.label} shaft")
        axes[1].plot(t, f.log.array("/power", "energy_eq8"), "C0", linestyle=ls, label=f"{f.label} eq. 8")
        twins[1].plot(t, f.log.array("/power", "energy_j"), "C1", linestyle=ls, alpha=0.7,
                      label=f"{f.label} shaft")
    axes[0].set(ylabel="P eq. 8 [N·rad/s]", title="power (paper eq. 8, left; shaft power, right)")
    twins[0].set_ylabel("shaft power [W]")
    axes[1].set(ylabel="energy eq. 8 [N·rad]", xlabel="t [s]", title="cumulative energy")
    twins[1].set_ylabel("shaft energy [J]")
    for ax, tw in zip(axes, twins):
        ax.grid(True, alpha=0.3)
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = tw.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    return _save(fig, out, "power.png")


def solver(flights: list[Flight], out: Path) -> str | None:
    """Solve time series and histogram against the control period."""
    if not _has(flights[0].log, "/nmpc/status"):
        return None
    fig, (ax_t, ax_h) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    deadline = summary.control_period_s(flights[0].log) * 1e3
    for i, f in enumerate(flights):
        if not _has(f.log, "/nmpc/status"):
            continue
        t = f.log.array("/nmpc/status", "t")
        s = f.log.array("/nmpc/status", "solve_time_ms")
        ok = np.array([m["status"] == "ok" for m in f.log.topics["/nmpc/status"]])
        ls = STYLES[i]["linestyle"]
        ax_t.plot(t, s, linestyle=ls, linewidth=0.7, label=f.label)
        if (~ok).any():
            ax_t.plot(t[~ok], s[~ok], "rx", label=f"{f.label} failed (last input held)")
        finite = s[np.isfinite(s)]
        ax_h.hist(finite, bins=60, histtype="step" if i else "stepfilled", alpha=0.8, label=f.label)
    for ax in (ax_t,):
        ax.axhline(deadline, color="red", linestyle=":", label=f"control period {deadline:g} ms")
    ax_h.axvline(deadline, color="red", linestyle=":", label=f"control period {deadline:g} ms")
    ax_t.set(xlabel="t [s]", ylabel="solve time [ms]", title="NMPC solve time")
    ax_h.set(xlabel="solve time [ms]", ylabel="ticks", title="histogram", yscale="log")
    for ax in (ax_t, ax_h):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, out, "solver.png")


def estimator(flights: list[Flight], out: Path) -> str | None:
    """Estimator minus truth: position, velocity, attitude angle."""
    if not _has(flights[0].log, "/estimator/state", "/vehicle/truth"):
        return None
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for i, f in enumerate(flights):
        if not _has(f.log, "/estimator/state", "/vehicle/truth"):
            continue
        et = f.log.array("/estimator/state", "t")
        tt = f.log.array("/vehicle/truth", "t")
        ls = STYLES[i]["linestyle"]
        for row, field in enumerate(("position", "velocity")):
            e, v = f.log.array("/estimator/state", field), f.log.array("/vehicle/truth", field)
            for k in range(3):
                axes[row].plot(et, e[:, k] - np.interp(et, tt, v[:, k]), linestyle=ls,
                               label=f"{f.label} {AXES[k]}")
        qe, qt = f.log.array("/estimator/state", "quaternion"), f.log.array("/vehicle/truth", "quaternion")
        qt = np.column_stack([np.interp(et, tt, qt[:, k]) for k in range(4)])
        qt /= np.linalg.norm(qt, axis=1, keepdims=True)
        angle = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(qe * qt, axis=1)), 0, 1)))
        axes[2].plot(et, angle, linestyle=ls, label=f.label)
    axes[0].set(ylabel="position [m]", title="estimator − truth")
    axes[1].set(ylabel="velocity [m/s]")
    axes[2].set(ylabel="attitude error [deg]", xlabel="t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    return _save(fig, out, "estimator.png")


FIGURES = [
    ("XY path and altitude", path),
    ("Position against reference, with error", position),
    ("Velocity against reference, with error", velocity),
    ("Attitude and body rates", attitude),
    ("Thrust, torques and rotor speeds", inputs),
    ("Power and cumulative energy", power),
    ("NMPC solve time", solver),
    ("Estimator minus truth", estimator),
]
