"""The parameter table: every module's declared parameters, gathered in one fixed order.

The MAVLink parameter protocol needs a stable set: the same count and the same index for a name for
the whole life of the process, so the table is a tuple and a value is changed, never added. Each
owner declares its own (navigator.PARAMS, commander.PARAMS, control/ocp.PARAMS, control/px4.PARAMS,
estimation/synthetic.PARAMS, mavlink/gcs.PARAMS, failsafe.PARAMS, failure_injection.PARAMS) with defaults taken
from the constants they replace, so a run with the defaults flies exactly as one without parameters
(the lockstep repeatability tests depend on it). Indices follow the owners in the order below.
"""

from __future__ import annotations

import os
from typing import Callable

from autopilot import commander, failsafe, failure_injection, navigator, param_store
from autopilot.control import ocp, px4
from autopilot.mavlink import gcs
from autopilot.control.ocp import nmpc_weights  # noqa: F401  (the NMPC's weights from a store)
from autopilot.estimation import synthetic
from autopilot.param_store import FLOAT, INT, ParamError, ParamSpec  # noqa: F401  (this module's API)

# The order is fixed for the life of the process (the MAVLink rule); later tables are appended.
PARAMS: tuple[ParamSpec, ...] = (navigator.PARAMS + commander.PARAMS + ocp.PARAMS + navigator.ADDED_PARAMS
                                 + px4.PARAMS + synthetic.PARAMS + gcs.PARAMS + failsafe.PARAMS
                                 + failure_injection.PARAMS)
NMPC_PARAMS = tuple(p.name for p in ocp.PARAMS)
CONTROLLER_PARAMS = NMPC_PARAMS + px4.PARAM_NAMES  # a change rebuilds the controller at the next takeoff


class ParamStore(param_store.ParamStore):
    """A store of the whole table: the one the autopilot keeps and its parameter protocol serves."""

    def __init__(self, specs: tuple[ParamSpec, ...] = PARAMS, path: str | os.PathLike | None = None,
                 warn: Callable[[str], None] = print, overrides: dict[str, float] | None = None):
        super().__init__(specs, path, warn, overrides)
