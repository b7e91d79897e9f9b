"""Declared parameters: one table, fixed at start-up, each entry owned by a module; and their store.

The MAVLink parameter protocol needs a stable set: the same count and the same index for a name for
the whole life of the process, so the table is a tuple and a value is changed, never added.
Names follow PX4 where PX4 has the parameter (clients such as MAVSDK set MIS_TAKEOFF_ALT by name
before a takeoff) and are at most 16 characters, the length of PARAM_VALUE.param_id.

Values persist in a JSON file ({"NAME": value, ...}) written atomically on every change, so a
restarted autopilot flies as it was tuned. Only values that differ from the default are written.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

FLOAT, INT = "float", "int"


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    minimum: float
    maximum: float
    kind: str  # FLOAT or INT (INT values are whole numbers; sent as MAV_PARAM_TYPE_INT32)
    unit: str
    owner: str  # the module that reads it
    description: str
    choices: tuple[str, ...] = ()  # for INT enums: the name of each value 0..n-1


# Defaults equal the constants the modules used before they had parameters, so a run with the
# defaults flies exactly as before (the lockstep repeatability tests depend on it).
PARAMS: tuple[ParamSpec, ...] = (
    # navigator: how a mission becomes a reference
    ParamSpec("MIS_TAKEOFF_ALT", 2.0, 0.3, 100.0, FLOAT, "m", "navigator",
              "takeoff altitude above home when a takeoff gives none"),
    ParamSpec("MPC_XY_CRUISE", 1.0, 0.1, 10.0, FLOAT, "m/s", "navigator",
              "horizontal speed until a DO_CHANGE_SPEED says otherwise, and of RTL"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 1.0, 0.1, 5.0, FLOAT, "m/s", "navigator", "climb speed of takeoffs"),
    ParamSpec("MPC_LAND_SPEED", 0.5, 0.1, 2.0, FLOAT, "m/s", "navigator", "descent speed of landings"),
    ParamSpec("MPC_ACC_HOR", 2.0, 0.2, 10.0, FLOAT, "m/s^2", "navigator",
              "acceleration limit of the minimum-jerk reference"),
    ParamSpec("NAV_ACC_RAD", 0.5, 0.05, 20.0, FLOAT, "m", "commander",
              "acceptance radius of a waypoint whose param2 is not set"),
    ParamSpec("QP_TRAJ_TYPE", 0, 0, 1, INT, "", "navigator",
              "reference between waypoints: 0 piecewise-linear (the paper's), 1 minimum-jerk per leg",
              choices=("linear", "minimum_jerk")),
    # commander: failsafes
    ParamSpec("NAV_DLL_ACT", 0, 0, 3, INT, "", "commander",
              "action when the ground station is silent for COM_DL_LOSS_T in flight: "
              "0 none, 1 hold, 2 return to launch, 3 land", choices=("none", "hold", "rtl", "land")),
    ParamSpec("COM_DL_LOSS_T", 10.0, 1.0, 300.0, FLOAT, "s", "commander",
              "ground-station silence (wall clock) that counts as a lost data link"),
    # control/nmpc: diagonal weights of paper eq. 9 (H on the state error, R on the input error)
    ParamSpec("QP_W_XY", 300.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on horizontal position error"),
    ParamSpec("QP_W_Z", 400.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on vertical position error"),
    ParamSpec("QP_W_VXY", 20.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on horizontal velocity error"),
    ParamSpec("QP_W_VZ", 30.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on vertical velocity error"),
    ParamSpec("QP_W_Q0", 0.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on the quaternion's w error"),
    ParamSpec("QP_W_TILT", 2.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on the quaternion's x, y error"),
    ParamSpec("QP_W_YAW", 60.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on the quaternion's z error"),
    ParamSpec("QP_W_RATE", 2.0, 0.0, 1e5, FLOAT, "", "nmpc", "weight on body rate error"),
    ParamSpec("QP_R_THRUST", 1.0, 1e-6, 1e5, FLOAT, "", "nmpc", "weight on thrust error from hover"),
    ParamSpec("QP_R_TORQUE", 200.0, 1e-6, 1e5, FLOAT, "", "nmpc", "weight on each torque"),
)
NMPC_PARAMS = tuple(p.name for p in PARAMS if p.owner == "nmpc")


class ParamError(ValueError):
    """A parameter that does not exist, or a value it cannot take."""


class ParamStore:
    """Current values of a fixed parameter table, optionally persisted to `path`.

    A file that cannot be read, or that holds a value out of range, is reported through `warn` and
    the default kept: a bad file must not stop the autopilot from starting.
    """

    def __init__(self, specs: tuple[ParamSpec, ...] = PARAMS, path: str | os.PathLike | None = None,
                 warn: Callable[[str], None] = print):
        self.specs = specs
        self._index = {s.name: i for i, s in enumerate(specs)}
        self._values = {s.name: s.default for s in specs}
        self.path = Path(path) if path is not None else None
        self._listeners: list[Callable[[str, float], None]] = []
        if self.path is not None and self.path.exists():
            self._load(warn)

    # -- reading --
    def __len__(self) -> int:
        return len(self.specs)

    def __getitem__(self, name: str) -> float:
        return self._values[self.spec(name).name]

    def spec(self, name: str) -> ParamSpec:
        i = self._index.get(name)
        if i is None:
            raise ParamError(f"no parameter {name!r}")
        return self.specs[i]

    def index(self, name: str) -> int:
        self.spec(name)
        return self._index[name]

    def values(self) -> dict[str, float]:
        return dict(self._values)

    # -- writing --
    def check(self, name: str, value: float) -> float:
        """`value` as `name` would store it; ParamError if it cannot take it."""
        s = self.spec(name)
        value = float(value)
        if not math.isfinite(value):
            raise ParamError(f"{name}: {value} is not a number")
        if s.kind == INT:
            if value != round(value):
                raise ParamError(f"{name}: {value:g} is not a whole number")
            value = int(round(value))
        if not s.minimum <= value <= s.maximum:
            raise ParamError(f"{name}: {value:g} is outside {s.minimum:g}..{s.maximum:g}")
        return value

    def set(self, name: str, value: float) -> float:
        value = self.check(name, value)
        if value == self._values[name]:
            return value  # clients resend PARAM_SET until they see the value: stay idempotent
        self._values[name] = value
        self._save()
        for listener in self._listeners:
            listener(name, value)
        return value

    def subscribe(self, listener: Callable[[str, float], None]) -> None:
        """listener(name, value) after every change."""
        self._listeners.append(listener)

    # -- persistence --
    def _load(self, warn) -> None:
        try:
            stored = json.loads(self.path.read_text())
            if not isinstance(stored, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:
            warn(f"params: ignoring {self.path}: {exc}")
            return
        for name, value in stored.items():
            try:
                self._values[name] = self.check(name, value)
            except (ParamError, TypeError, ValueError) as exc:
                warn(f"params: {self.path}: {exc}; keeping the default")

    def _save(self) -> None:
        if self.path is None:
            return
        changed = {s.name: self._values[s.name] for s in self.specs if self._values[s.name] != s.default}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".params-", dir=self.path.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(changed, f, indent=1, sort_keys=True)
        os.replace(tmp, self.path)  # atomic: a crash leaves the old file or the new, never half of one


def nmpc_weights(store: ParamStore) -> dict[str, tuple[float, ...]]:
    """The NMPC's diagonal weights (paper eq. 9) from the QP_W_* / QP_R_* parameters, as the
    solver's keyword arguments: H over [p(3), v(3), q(4), omega(3)], R over [F, tau(3)]."""
    p = store
    state = ((p["QP_W_XY"],) * 2 + (p["QP_W_Z"],) + (p["QP_W_VXY"],) * 2 + (p["QP_W_VZ"],)
             + (p["QP_W_Q0"],) + (p["QP_W_TILT"],) * 2 + (p["QP_W_YAW"],) + (p["QP_W_RATE"],) * 3)
    inputs = (p["QP_R_THRUST"],) + (p["QP_R_TORQUE"],) * 3
    return {"state_weights": tuple(float(v) for v in state), "input_weights": tuple(float(v) for v in inputs)}
