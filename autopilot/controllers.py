"""Every controller the autopilot can fly, in one table: `fly`, `autopilot`, the benches and the CLI
choices all read it.

An entry says which model variant the controller is designed on (the OCP's, ocp.py: its linear
design and, for an NMPC, the generated solver) and how to build it from a `Build`: the OCP config,
the control period, the NMPC weights (parameters QP_W_*, QP_R_*) and the run's options. A new
controller is a module in autopilot/control/ that keeps the contract of control/contract.py, and
one line here.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

from autopilot.control import codegen, model, ocp
from autopilot.control.contract import Controller
from autopilot.control.linear import LinearController
from autopilot.control.nmpc import NmpcController
from autopilot.control.px4 import Px4Cascade
from autopilot.control.se3 import Se3Controller
from autopilot.control.solver import load_solver


@dataclass(frozen=True)
class Build:
    """What a controller may be built from."""

    ocp_config: ocp.OcpConfig
    period_s: float
    state_weights: tuple[float, ...]
    input_weights: tuple[float, ...]
    library: codegen.Library | None  # the generated NMPC solver; None for a controller without one
    disturbance_estimate: bool = True
    energy_weight: float = 0.0
    deadline_ms: float | None = None  # a later solution is not used (real-time runs); None in lockstep
    params: dict = field(default_factory=dict)  # the parameter table's values (a controller's gains by name)


@dataclass(frozen=True)
class ControllerSpec:
    model: str  # the model variant (model.VARIANTS) it is designed on
    solver: bool  # it needs the generated NMPC solver (codegen.build_library)
    build: Callable[[str, Build], Controller]  # (its name, what to build from)
    description: str


def _nmpc(name: str, b: Build) -> Controller:
    solver = load_solver(b.ocp_config, b.library, state_weights=b.state_weights, input_weights=b.input_weights,
                         energy_weight=b.energy_weight)
    return NmpcController(solver, name, b.period_s, b.disturbance_estimate, b.deadline_ms)


def _linear(name: str, b: Build) -> Controller:
    return LinearController(b.ocp_config, name, b.period_s, b.state_weights, b.input_weights)


CONTROLLERS: dict[str, ControllerSpec] = {
    "nmpc": ControllerSpec("plain", True, _nmpc, "the paper's NMPC on the rigid-body model (eqs. 1-3)"),
    "nmpc-aero": ControllerSpec("aero", True, _nmpc, "the paper's NMPC with drag and gyroscopic torque (eqs. 1-6)"),
    "lqi": ControllerSpec("plain", False, _linear, "the paper's LQI baseline, hover-linearised"),
    "hinf": ControllerSpec("plain", False, _linear, "the paper's H-infinity baseline, hover-linearised"),
    "px4": ControllerSpec("plain", False, lambda n, b: Px4Cascade(b.ocp_config, n, b.period_s, b.params),
                          "PX4's position/attitude/rate cascade with PX4's default gains (MPC_*, MC_*)"),
    "se3": ControllerSpec("plain", False, lambda n, b: Se3Controller(b.ocp_config, n, b.period_s),
                          "geometric SE(3) tracking with flatness feedforward (Lee 2010, Mellinger 2011)"),
}
DEFAULT_CONTROLLER = "nmpc-aero"


def spec(name: str) -> ControllerSpec:
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose from {sorted(CONTROLLERS)}") from None


def ocp_config(name: str, model_path: str | None = None) -> ocp.OcpConfig:
    """The OCP description a controller is designed on; with an identified model (MODEL.json,
    model.load_model_file) its mass, eq. 4 drag and, for the aero variant, rotor drag are the fit's."""
    variant = spec(name).model
    if model_path is None:
        return ocp.OcpConfig(variant=variant)
    fit = model.load_model_file(model_path)
    base = ocp.OcpConfig(variant=variant)
    return replace(base, airframe=fit.airframe(base.airframe),
                   rotor_drag=(fit.rotor_drag_xy, fit.rotor_drag_z) if variant == "aero" else (0.0, 0.0))


def build_library(name: str, solver: str = codegen.DEFAULT_SOLVER, log=codegen.progress,
                  model_path: str | None = None) -> codegen.Library | None:
    """Generate and compile the controller's solver if it has one (cached on disk)."""
    return codegen.build_library(ocp_config(name, model_path), solver, log=log) if spec(name).solver else None
