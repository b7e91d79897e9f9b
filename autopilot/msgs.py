"""Typed messages that flow between the autopilot's modules and into the log.

Every message is a small frozen dataclass. Conventions (see DESIGN.md):
- `t` is simulation time in seconds (from HIL_SENSOR.time_usec).
- Local frame ENU, metres from home, z up; body frame FLU; quaternions [w, x, y, z] body to world.
- Vectors are tuples of floats so that messages stay immutable and serialise as flat arrays.

The field annotations are the log schema: `autopilot.logging.schema` derives the MCAP JSON schema
from them, so adding a field here is all it takes to log it.
"""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Full rigid-body state: /vehicle/truth (simulator) and /estimator/state (estimator)."""

    t: float
    position: Vec3  # m, ENU from home
    velocity: Vec3  # m/s, ENU
    quaternion: Vec4  # [w, x, y, z], body FLU to world ENU
    angular_velocity: Vec3  # rad/s, body FLU


@dataclass(frozen=True, slots=True)
class ImuSample:
    """Specific force and angular rate in body FLU."""

    t: float
    accel_m_s2: Vec3
    gyro_rad_s: Vec3


@dataclass(frozen=True, slots=True)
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


@dataclass(frozen=True, slots=True)
class MagSample:
    t: float
    field_gauss: Vec3  # body FLU


@dataclass(frozen=True, slots=True)
class BaroSample:
    t: float
    pressure_hpa: float
    altitude_m: float  # pressure altitude AMSL (ISA)


@dataclass(frozen=True, slots=True)
class ExternalPosition:
    """Motion-capture style position (VISION_POSITION_ESTIMATE); `t` is its time of validity."""

    t: float
    position: Vec3  # m, ENU from home
    std_m: Vec3  # 1 sigma per axis (NaN: not reported)
    yaw: float  # rad, ENU


@dataclass(frozen=True, slots=True)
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


@dataclass(frozen=True, slots=True)
class Innovation:
    """One measurement update: /estimator/innovation/<sensor>, and /estimator/rejected if refused."""

    t: float
    sensor: str  # gnss_pos, gnss_vel, vision_pos, baro, mag
    innovation: tuple[float, ...]  # measurement minus prediction, SI units
    variance: tuple[float, ...]  # its predicted variance (diag of H P H^T + R)
    test_ratio: float  # max over axes of innovation^2 / (gate^2 variance); > 1 rejects
    accepted: bool


@dataclass(frozen=True, slots=True)
class Reference:
    """Navigator setpoint for one instant; the NMPC samples it over its horizon."""

    t: float
    position: Vec3
    velocity: Vec3
    yaw: float  # rad, ENU (0 = east, counter-clockwise positive)


@dataclass(frozen=True, slots=True)
class ControlInput:
    """Controller output U = [F, tau] and the rotor speeds the mixer derived from it."""

    t: float
    thrust_n: float
    torque_nm: Vec3  # body FLU
    rotor_speed_rad_s: Vec4  # motor order of HIL_ACTUATOR_CONTROLS (PX4 quad X)
    controller: str


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """Normalised motor commands in [0, 1] (rotor speed / max rotor speed), PX4 quad X order."""

    t: float
    motors: Vec4
    armed: bool


@dataclass(frozen=True, slots=True)
class Power:
    """Paper eq. 8 power (N·rad/s, the paper's definition) and shaft power (W), with their integrals."""

    t: float
    power_eq8: float
    shaft_power_w: float
    energy_eq8: float
    energy_j: float


@dataclass(frozen=True, slots=True)
class SolverStatus:
    t: float
    solve_time_ms: float
    iterations: int  # QP iterations: active-set sweeps (riccati) or interior-point iterations (hpipm)
    status: str  # "ok" or the failure reason
    cost: float
    qp: str  # riccati, hpipm, qrqp, ipopt: which QP method produced the solution
    controller: str  # "nmpc", or "lqr-fallback" when this tick's solution was not used
    disturbance_n: Vec3  # estimated external force the NMPC predicted with (offset-free), ENU


@dataclass(frozen=True, slots=True)
class Prediction:
    """/nmpc/prediction: the NMPC's predicted positions over the horizon, flat [x0, y0, z0, x1, ...]."""

    t: float
    positions: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class MissionProgress:
    """/mission/current: the item being flown and the flight phase."""

    t: float
    seq: int
    total: int
    state: str  # idle, takeoff, mission, land, landed


@dataclass(frozen=True, slots=True)
class Event:
    """A notable happening (mission item reached, mode change, failed solve): /events."""

    t: float
    level: str  # info, warning, error
    text: str
