"""A parameter's declaration (ParamSpec) and the store of a fixed set of them (no table here).

Each module declares the parameters it reads next to the defaults they replace (navigator.PARAMS,
commander.PARAMS, control/ocp.PARAMS); autopilot/params.py gathers them into the one table. This
module imports nothing of the autopilot, so the owners can declare without an import cycle.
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


class ParamError(ValueError):
    """A parameter that does not exist, or a value it cannot take."""


class ParamStore:
    """Current values of a fixed parameter table, optionally persisted to `path`.

    A file that cannot be read, or that holds a value out of range, is reported through `warn` and
    the default kept: a bad file must not stop the autopilot from starting.

    `overrides` (name -> value, checked: ParamError) are this run's values, over the file's: what
    `--param NAME=VALUE` gives. They are not written to the file (a change made later is), so a flight
    with an override leaves the kept parameters as they were.
    """

    def __init__(self, specs: tuple[ParamSpec, ...], path: str | os.PathLike | None = None,
                 warn: Callable[[str], None] = print, overrides: dict[str, float] | None = None):
        self.specs = specs
        self._index = {s.name: i for i, s in enumerate(specs)}
        self._values = {s.name: s.default for s in specs}
        self.path = Path(path) if path is not None else None
        self._listeners: list[Callable[[str, float], None]] = []
        if self.path is not None and self.path.exists():
            self._load(warn)
        overrides = {name: self.check(name, value) for name, value in (overrides or {}).items()}
        self._values |= overrides
        # what the file holds: values that differ from these are written
        self._baseline = {s.name: s.default for s in specs} | overrides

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
        changed = {s.name: self._values[s.name] for s in self.specs if self._values[s.name] != self._baseline[s.name]}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        replace_file(self.path, json.dumps(changed, indent=1, sort_keys=True).encode())


def replace_file(path: Path, data: bytes) -> None:
    """Write `path` whole or not at all (a crash leaves the old file or the new, never half of one),
    readable by its owner only (mkstemp's 0600): the parameter file and the signing key."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
