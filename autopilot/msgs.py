"""Typed messages that flow between the autopilot's modules and into the log.

Every message is a small frozen dataclass. Conventions (see DESIGN.md):
- `t` is simulation time in seconds (from HIL_SENSOR.time_usec).
- Local frame ENU, metres from home, z up; body frame FLU; quaternions [w, x, y, z] body to world.
- Vectors are tuples of floats so that messages stay immutable and serialise as flat arrays.

The field annotations are the log schema: `autopilot.logging.schema` derives the MCAP JSON schema
from them, so adding a field here is all it takes to log it.
"""

from __future__ import annotations

import dataclasses
from typing import dataclass_transform

import numpy as np

from autopilot.mission import MissionItem

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]


@dataclass_transform(frozen_default=True)
def frozen(cls):
    """@dataclass(frozen=True, slots=True) with a faster __init__ of the same signature: it sets each
    slot through its descriptor, where dataclass's frozen __init__ calls object.__setattr__ per field
    (0.5 against 0.9 us for eight fields; a lockstep step builds some sixty fields, a control tick
    another sixty). Everything else (eq, repr, hash, replace, pickling, fields) is dataclass's. For the
    messages below and the control tick's other records (the solver's Solution, the Decision, the Mix)."""
    cls = dataclasses.dataclass(frozen=True, slots=True)(cls)
    env, params, body = {}, [], []
    for f in dataclasses.fields(cls):
        if f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: a field of a @frozen class takes a default, not a factory")
        if f.default is dataclasses.MISSING:
            params.append(f.name)
        else:
            env[f"_default_{f.name}"] = f.default
            params.append(f"{f.name}=_default_{f.name}")
        env[f"_set_{f.name}"] = cls.__dict__[f.name].__set__
        body.append(f"    _set_{f.name}(self, {f.name})\n")
    # as dataclasses makes its own __init__: source from the class's field names, compiled once
    exec(f"def __init__(self, {', '.join(params)}):\n{''.join(body)}", env)
    env["__init__"].__qualname__ = f"{cls.__qualname__}.__init__"
    cls.__init__ = env["__init__"]
    return cls


@frozen
class VehicleState:
    """Full rigid-body state: /vehicle/truth (simulator) and /estimator/state (estimator)."""

    t: float
    position: Vec3  # m, ENU from home
    velocity: Vec3  # m/s, ENU
    quaternion: Vec4  # [w, x, y, z], body FLU to world ENU
    angular_velocity: Vec3  # rad/s, body FLU


@frozen
class ImuSample:
    """Specific force and angular rate in body FLU."""

    t: float
    accel_m_s2: Vec3
    gyro_rad_s: Vec3


@frozen
class GnssFix:
    """A GNSS fix; `t` is its time of validity (the receiver's epoch), earlier than its arrival."""

    t: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    velocity: Vec3  # m/s, ENU
    fix_type: int
    eph_m: float = float("nan")  # horizontal position accuracy, 1 sigma (NaN: not reported)
    epv_m: float = float("nan")  # vertical


@frozen
class MagSample:
    t: float
    field_gauss: Vec3  # body FLU


@frozen
class BaroSample:
    t: float
    pressure_hpa: float
    altitude_m: float  # pressure altitude AMSL (ISA)


@frozen
class ExternalPosition:
    """Motion-capture style position (VISION_POSITION_ESTIMATE); `t` is its time of validity."""

    t: float
    position: Vec3  # m, ENU from home
    std_m: Vec3  # 1 sigma per axis (NaN: not reported)
    yaw: float  # rad, ENU


@frozen
class EstimatorStatus:
    """/estimator/status: the filter's health, a few times a second."""

    t: float
    converged: bool  # the pre-arm check passes
    dead_reckoning: bool  # no position aiding for a while: inertial only
    covariance_diagonal: tuple[float, ...]  # error state [dp3 dv3 dth3 dba3 dbg3 dbb], SI units
    position_std_m: Vec3
    velocity_std_m_s: Vec3
    attitude_std_deg: Vec3  # world-frame roll, pitch, yaw error
    accel_bias_m_s2: Vec3  # body FLU
    gyro_bias_rad_s: Vec3  # body FLU
    baro_bias_m: float  # baro height minus estimated height
    aiding_age_s: float  # since the last accepted position fix


@frozen
class Innovation:
    """One measurement update: /estimator/innovation/<sensor>, and /estimator/rejected if refused."""

    t: float
    sensor: str  # gnss_pos, gnss_vel, vision_pos, baro, mag
    innovation: tuple[float, ...]  # measurement minus prediction, SI units
    variance: tuple[float, ...]  # its predicted variance (diag of H P H^T + R)
    test_ratio: float  # max over axes of innovation^2 / (gate^2 variance); > 1 rejects
    accepted: bool


@frozen
class Reference:
    """/reference: the navigator's setpoint for now (the first sample of /reference/horizon)."""

    t: float
    position: Vec3
    velocity: Vec3
    yaw: float  # rad, ENU (0 = east, counter-clockwise positive)
    acceleration: Vec3 = (0.0, 0.0, 0.0)  # m/s^2, ENU
    jerk: Vec3 = (0.0, 0.0, 0.0)  # m/s^3, ENU


@frozen
class ReferenceHorizon:
    """/reference/horizon: the setpoints at t + k dt, k = 0..steps, that every controller tracks.

    Published at the control rate while a trajectory is being flown; `active` False (arrays empty)
    says there is none (on the ground), as PX4 leaves a setpoint unset. Arrays, read-only, rows per
    sample; this is the one message that is not logged (it is /reference plus what follows it)."""

    t: float
    dt: float  # s between samples
    active: bool
    position: np.ndarray  # (steps+1, 3) m, ENU
    velocity: np.ndarray  # (steps+1, 3) m/s
    acceleration: np.ndarray  # (steps+1, 3) m/s^2
    jerk: np.ndarray  # (steps+1, 3) m/s^3
    yaw: np.ndarray  # (steps+1,) rad, ENU


@frozen
class OffboardSetpoint:
    """/offboard/setpoint: a ground station's offboard setpoint (SET_POSITION_TARGET_LOCAL_NED or
    _GLOBAL_INT), checked and converted at the link; NaN where its type mask leaves a field unset."""

    t: float  # when it arrived (sim time)
    position: Vec3  # m, ENU from home
    velocity: Vec3  # m/s, ENU
    acceleration: Vec3  # m/s^2, ENU
    yaw: float  # rad, ENU
    yaw_rate: float  # rad/s, counter-clockwise positive


@frozen
class PlanPath:
    """/navigator/path: the trajectory a new plan flies, for display (corners and item positions)."""

    t: float
    corners: tuple[float, ...]  # flat [x0, y0, z0, x1, ...], m ENU
    items: tuple[float, ...]  # flat, where each mission item is reached


@frozen
class ActivePlan:
    """/navigator/plan: the plan (a navigator.Plan) the commander just started flying, or None.
    An immutable object handed from the commander to the navigator node; not logged (see PlanPath)."""

    t: float
    plan: object


@frozen
class VehicleStatus:
    """/vehicle/status: arming and flight state after the commander's update (logged on change)."""

    t: float
    armed: bool
    flying: bool
    state: str  # idle, takeoff, mission, hold, land, landed, offboard, orbit
    mode: str  # PX4 mode name: READY, TAKEOFF, HOLD, MISSION, RTL, LAND, OFFBOARD, ORBIT


@frozen
class RotorSetpoint:
    """/control/setpoint: the thrust a controller asks of each rotor (N, PX4 quad-X order);
    `active` False when no controller flies (on the ground: the mixer idles or stops the motors)."""

    t: float
    active: bool
    thrust_n: Vec4
    controller: str


@frozen
class LandDetected:
    """/vehicle/land_detected (land_detector.py), as PX4's vehicle_land_detected: each stage implies
    the one before."""

    t: float
    supported: bool  # descending, not climbing (estimate), and the ground carries weight the rotors do not
    ground_contact: bool  # supported, and the estimated vertical speed is small
    maybe_landed: bool  # ground contact with low thrust and no rotation
    landed: bool  # maybe landed for the dwell time: touchdown


@frozen
class ControlInput:
    """/control/input: what the mixer made of a setpoint. `thrust_n`/`torque_nm` are U = M t of the
    commanded rotor thrusts (paper eq. 2); speeds, thrusts and `saturated` are after the rotor limits."""

    t: float
    thrust_n: float
    torque_nm: Vec3  # body FLU
    rotor_speed_rad_s: Vec4  # motor order of HIL_ACTUATOR_CONTROLS (PX4 quad X)
    controller: str
    rotor_thrust_n: Vec4  # N per rotor, what the rotors give at those speeds
    rotor_thrust_setpoint_n: Vec4  # N per rotor, what the controller asked for
    saturated: tuple[bool, bool, bool, bool]  # the rotor was held at a limit


@frozen
class ActuatorCommand:
    """Normalised motor commands in [0, 1] (rotor speed / max rotor speed), PX4 quad X order."""

    t: float
    motors: Vec4
    armed: bool


@frozen
class Power:
    """Paper eq. 8 power (N·rad/s, the paper's definition) and shaft power (W), with their integrals."""

    t: float
    power_eq8: float
    shaft_power_w: float
    energy_eq8: float
    energy_j: float


@frozen
class SolverStatus:
    t: float
    solve_time_ms: float
    iterations: int  # QP iterations: active-set sweeps (riccati) or interior-point iterations (hpipm)
    status: str  # "ok" or the failure reason
    cost: float
    qp: str  # riccati, hpipm, qrqp, ipopt: which QP method produced the solution
    controller: str  # "nmpc", or "lqr-fallback" when this tick's solution was not used
    disturbance_n: Vec3  # estimated external force the NMPC predicted with (offset-free), ENU


@frozen
class Prediction:
    """/nmpc/prediction: the NMPC's predicted positions over the horizon, flat [x0, y0, z0, x1, ...]."""

    t: float
    positions: tuple[float, ...]


@frozen
class MissionProgress:
    """/mission/current: the item being flown and the flight phase."""

    t: float
    seq: int
    total: int
    state: str  # idle, takeoff, mission, land, landed


@frozen
class MissionItemReached:
    """/mission/reached: a mission item reached (within its acceptance radius), once per pass."""

    t: float
    seq: int


@frozen
class MissionUploaded:
    """/mission/uploaded: a mission, geofence or rally list a ground station uploaded (or cleared) and the
    autopilot accepted."""

    t: float
    items: tuple[MissionItem, ...]
    mission_type: int = 0  # MAV_MISSION_TYPE: 0 mission, 1 fence, 2 rally


@frozen
class Event:
    """A notable happening (mission item reached, mode change, failed solve): /events."""

    t: float
    level: str  # info, warning, error
    text: str
