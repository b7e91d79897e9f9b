"""Mission -> time-parameterised reference trajectory (pure math: no I/O, no MAVLink).

When a mission starts, `Plan.from_mission` turns the stored `MissionItem`s into a chain of straight
segments flown at constant velocity (a piecewise-linear reference, as García & Rosero, JAMRIS 2022),
each with a constant yaw, one handler per mission command (HANDLERS, at the end of this module).
The navigator then samples the plan over the controller's horizon every control tick (`Plan.horizon`):
vectorised (`Plan.sample`, one `np.searchsorted` per call), and cheaper still when the whole horizon
lies on one constant-velocity segment, as most ticks' do.

Frames and units (DESIGN.md): ENU metres from home, z up; yaw in rad ENU (0 = east, CCW positive);
time in seconds of simulation time.

Rules:
- GLOBAL / GLOBAL_INT items carry AMSL altitude (home_alt_amsl is subtracted); GLOBAL_RELATIVE_ALT(_INT)
  items carry altitude relative to home. Horizontal position from `LocalProjection.to_enu`.
  A nav item whose lat/lon are both 0 (or NaN) means "here" (keep the current horizontal position).
- NAV_TAKEOFF climbs vertically at climb speed to its altitude (config.takeoff_altitude_m if z <= 0
  or NaN), then, if lat/lon are given, flies there at the current speed. If the first nav item is
  not a takeoff and the start is on the ground (z < 0.5 m), an implicit vertical takeoff to that
  item's altitude is inserted, tagged with that item's seq.
- NAV_WAYPOINT: straight segment at the current speed; param1 > 0 adds a zero-velocity hold of that
  many seconds; param4 (deg, 0 = north, clockwise) sets the yaw from the start of the segment.
- NAV_LOITER_TIME: fly to its position like a waypoint, then hold there param1 seconds.
- DO_CHANGE_SPEED: param2 > 0 sets the horizontal speed of subsequent segments; no time of its own.
- DO_JUMP: jump to item param1, param2 more times (unrolled when the plan is built, so `visits`
  lists an item once per pass; `item_times` keeps each item's first visit).
- Leading waypoints where a vehicle on the ground already is (within acceptance radius, below
  GROUND_Z_M) are reached at once. That is what seq 0 of an ArduPilot-style upload is (its home row,
  which MAVProxy's `wp load` sends as an ordinary waypoint): it neither drags the vehicle down nor
  costs time.
- `start_seq` starts the plan at that item (resume after HOLD, DO_SET_MISSION_CURRENT); speed
  changes before it still apply.
- `config.trajectory` "minimum_jerk" replaces each constant-velocity leg with a rest-to-rest
  minimum-jerk (quintic) leg through the same points, as slow as needed to keep both the peak speed
  (1.875 L/T) within the leg's speed and the peak acceleration (5.77 L/T^2) within max_accel_m_s2.
- `config.trajectory` "minimum_snap" replaces each run of consecutive waypoint legs (between holds,
  takeoff and landing) with one minimum-snap spline through the same waypoints (Mellinger & Kumar,
  ICRA 2011: 7th-order pieces, at rest at both ends of the run, continuous to the 6th derivative at
  every waypoint, which makes it the minimum of the integrated squared snap). Time allocation: each
  leg starts at length / speed, is stretched where its own peak speed, acceleration (max_accel_m_s2)
  or jerk (max_jerk_m_s3) is over, and the run is then scaled as a whole into all three; later
  segments and item times move with it. Position, velocity, acceleration and jerk come from the
  polynomials.
- NAV_LAND: fly to its lat/lon at the current altitude (if given and > 5 cm away), then descend at
  land speed to z = -land_sink_m. NAV_RETURN_TO_LAUNCH: fly above home at the current altitude at
  config.cruise_speed_m_s, then descend the same way. Every segment of both is phase "land", and
  the plan ends there: items after the first land/RTL are not flown.
- NAV_LOITER_UNLIM: fly there and hold for ever (items after it wait); NAV_LOITER_TURNS: param1 turns
  of a param3-radius circle (a 36-gon a turn; > 0 clockwise) round the item; NAV_LOITER_TO_ALT: there
  at the current altitude, then up or down to the item's. NAV_DELAY / CONDITION_DELAY hold param1 s;
  CONDITION_YAW turns in place. DO_SET_ROI_LOCATION makes every segment face the ROI until
  DO_SET_ROI_NONE. DO_JUMP with -1 repeats until MAX_VISITS passes (hours). DO_LAND_START and the
  camera/gimbal items take no time.
- Every segment is as slow as MPC_XY_VEL_MAX and MPC_Z_VEL_MAX_UP/DN need (config.max_*), whatever
  its speed; RTL first climbs to config.rtl_altitude_m if lower; a first waypoint farther from home
  than config.first_wp_max_dist_m refuses the mission (MIS_DIST_1WP).
- Without a land item the plan ends holding at the last point reached.

Besides missions, the commander flies two other reference sources with the same sampling interface
(`_Sampled`): `OffboardPlan` (the latest offboard setpoint, held or extrapolated over the horizon)
and `OrbitPlan` (DO_ORBIT, an exact circle with its centripetal acceleration).
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, replace

import numpy as np

from autopilot import mission as m
from autopilot.msgs import PlanPath, Reference, ReferenceHorizon, Vec3
from autopilot.param_store import FLOAT, INT, ParamSpec

GROUND_Z_M = 0.5  # below this the start counts as "on the ground" (implicit takeoff)
ROI_MIN_DISTANCE_M = 0.1  # closer to the ROI than this, the yaw is kept
LOITER_SEGMENTS_PER_TURN = 36
DEFAULT_YAW_RATE_DEG_S = 30.0  # CONDITION_YAW without a rate
YAW_STEP_RAD = math.radians(5.0)  # a CONDITION_YAW turn is held in steps this small
LAND_HORIZONTAL_TOLERANCE_M = 0.05


@dataclass(frozen=True)
class NavigatorConfig:
    takeoff_altitude_m: float = 2.0  # used when NAV_TAKEOFF has z <= 0 / NaN, or for an implicit takeoff
    climb_speed_m_s: float = 1.0
    land_speed_m_s: float = 0.5
    cruise_speed_m_s: float = 1.0  # until a DO_CHANGE_SPEED says otherwise
    land_sink_m: float = 0.3  # the landing reference goes this far below ground so the vehicle settles
    trajectory: str = "linear"  # or "minimum_jerk"
    max_accel_m_s2: float = 2.0  # minimum-jerk legs and minimum-snap runs
    acceptance_radius_m: float = 0.5  # for "already there" at the start
    max_jerk_m_s3: float = 4.0  # minimum-snap runs only (PX4's MPC_JERK_AUTO default)
    max_xy_speed_m_s: float = 5.0  # no mode flies faster horizontally (the NMPC's velocity box is 5 m/s)
    max_up_m_s: float = 3.0  # nor climbs faster
    max_down_m_s: float = 1.0  # nor descends faster
    rtl_altitude_m: float = 0.0  # RTL climbs to this first if lower (0: returns at the current altitude)
    first_wp_max_dist_m: float = 900.0  # a mission whose first waypoint is farther from home is refused (0: off)


TRAJECTORIES = ("linear", "minimum_jerk", "minimum_snap")
# The settings as parameters (PX4's names), defaults from NavigatorConfig's. A PARAM_SET acts on the
# next plan: the commander builds each plan's config with config_from_params.
_DEFAULT = NavigatorConfig()
PARAMS = (
    ParamSpec("MIS_TAKEOFF_ALT", _DEFAULT.takeoff_altitude_m, 0.3, 100.0, FLOAT, "m", "navigator",
              "takeoff altitude above home when a takeoff gives none"),
    ParamSpec("MPC_XY_CRUISE", _DEFAULT.cruise_speed_m_s, 0.1, 10.0, FLOAT, "m/s", "navigator",
              "horizontal speed until a DO_CHANGE_SPEED says otherwise, and of RTL"),
    ParamSpec("MPC_Z_VEL_MAX_UP", _DEFAULT.max_up_m_s, 0.1, 5.0, FLOAT, "m/s", "navigator",
              "fastest climb of any mode"),
    ParamSpec("MPC_LAND_SPEED", _DEFAULT.land_speed_m_s, 0.1, 2.0, FLOAT, "m/s", "navigator",
              "descent speed of landings"),
    ParamSpec("MPC_ACC_HOR", _DEFAULT.max_accel_m_s2, 0.2, 10.0, FLOAT, "m/s^2", "navigator",
              "acceleration limit of the minimum-jerk reference"),
    # The commander reads it too: a waypoint is reached within this distance.
    ParamSpec("NAV_ACC_RAD", _DEFAULT.acceptance_radius_m, 0.05, 20.0, FLOAT, "m", "navigator",
              "acceptance radius of a waypoint whose param2 is not set"),
    ParamSpec("QP_TRAJ_TYPE", TRAJECTORIES.index(_DEFAULT.trajectory), 0, len(TRAJECTORIES) - 1, INT, "",
              "navigator", "reference between waypoints: 0 piecewise-linear (the paper's), 1 minimum-jerk per leg, "
              "2 minimum-snap through the waypoints", choices=TRAJECTORIES),
)
# Declared after the first table was served: the parameter table appends these (params.py), so the
# indices clients have seen stay.
ADDED_PARAMS = (
    ParamSpec("MPC_TKO_SPEED", _DEFAULT.climb_speed_m_s, 0.1, 5.0, FLOAT, "m/s", "navigator",
              "climb speed of takeoffs (at most MPC_Z_VEL_MAX_UP)"),
    ParamSpec("MPC_Z_VEL_MAX_DN", _DEFAULT.max_down_m_s, 0.1, 5.0, FLOAT, "m/s", "navigator",
              "fastest descent of any mode"),
    ParamSpec("MPC_XY_VEL_MAX", _DEFAULT.max_xy_speed_m_s, 0.1, 20.0, FLOAT, "m/s", "navigator",
              "fastest horizontal speed of any mode (cruise, DO_CHANGE_SPEED, goto, orbit, offboard)"),
    ParamSpec("RTL_RETURN_ALT", _DEFAULT.rtl_altitude_m, 0.0, 100.0, FLOAT, "m", "navigator",
              "RTL climbs to this altitude above home before returning, if lower"),
    ParamSpec("MIS_DIST_1WP", _DEFAULT.first_wp_max_dist_m, 0.0, 10000.0, FLOAT, "m", "navigator",
              "a mission whose first waypoint is farther from home is refused (0: no limit)"),
    ParamSpec("MPC_JERK_AUTO", _DEFAULT.max_jerk_m_s3, 0.5, 500.0, FLOAT, "m/s^3", "navigator",
              "jerk limit of the minimum-snap reference"),
)


def config_from_params(params, cruise_speed_m_s: float | None = None) -> NavigatorConfig:
    """The config the parameters give; `cruise_speed_m_s` (a DO_CHANGE_SPEED command) overrides MPC_XY_CRUISE."""
    p = params
    cruise = cruise_speed_m_s if cruise_speed_m_s is not None else p["MPC_XY_CRUISE"]
    up, down, xy = p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"], p["MPC_XY_VEL_MAX"]
    return NavigatorConfig(takeoff_altitude_m=p["MIS_TAKEOFF_ALT"], climb_speed_m_s=min(p["MPC_TKO_SPEED"], up),
                           land_speed_m_s=min(p["MPC_LAND_SPEED"], down), cruise_speed_m_s=min(cruise, xy),
                           trajectory=TRAJECTORIES[int(p["QP_TRAJ_TYPE"])],
                           max_accel_m_s2=p["MPC_ACC_HOR"], acceptance_radius_m=p["NAV_ACC_RAD"],
                           max_jerk_m_s3=p["MPC_JERK_AUTO"],
                           max_xy_speed_m_s=xy, max_up_m_s=up, max_down_m_s=down,
                           rtl_altitude_m=p["RTL_RETURN_ALT"], first_wp_max_dist_m=p["MIS_DIST_1WP"])


# Peak speed and acceleration of the rest-to-rest quintic s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,
# as multiples of L/T and L/T^2.
MIN_JERK_PEAK_SPEED = 1.875
MIN_JERK_PEAK_ACCEL = 10.0 / math.sqrt(3.0)
MAX_VISITS = 20_000  # unrolled DO_JUMP passes; beyond this the mission is refused


@dataclass(frozen=True, slots=True)
class Segment:
    """Constant-velocity straight piece of the reference, from p0 at t0 to p1 at t1 (ENU, s)."""

    t0: float
    t1: float
    p0: Vec3
    p1: Vec3
    yaw: float  # rad ENU, constant over the segment
    seq: int  # the mission item this segment flies toward
    phase: str  # "takeoff" | "mission" | "land"
    smooth: bool = False  # minimum-jerk profile along p0 -> p1 instead of constant velocity
    poly: tuple[float, ...] | None = None  # minimum-snap piece: 3 x 8 coefficients in tau = (t - t0) / duration

    @property
    def duration(self) -> float:
        return self.t1 - self.t0

    @property
    def velocity(self) -> Vec3:
        dt = self.t1 - self.t0
        if dt <= 0.0:
            return (0.0, 0.0, 0.0)
        return tuple((b - a) / dt for a, b in zip(self.p0, self.p1))  # type: ignore[return-value]


def reference_at(horizon: ReferenceHorizon, k: int = 0) -> Reference:
    """Sample k of a horizon as the /reference message."""
    return Reference(horizon.t + k * horizon.dt, tuple(horizon.position[k].tolist()),
                     tuple(horizon.velocity[k].tolist()), float(horizon.yaw[k]),
                     tuple(horizon.acceleration[k].tolist()), tuple(horizon.jerk[k].tolist()))


NO_REFERENCE = ReferenceHorizon(math.nan, math.nan, False, *(np.zeros((0, 3)),) * 4, np.zeros(0))


def mavlink_yaw_to_enu(yaw_deg: float) -> float:
    """MAVLink yaw (deg, 0 = north, clockwise) -> ENU yaw (rad, 0 = east, CCW), wrapped to [-pi, pi)."""
    yaw = math.pi / 2 - math.radians(yaw_deg)
    return (yaw + math.pi) % (2 * math.pi) - math.pi


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


class _Builder:
    """Accumulates segments while walking the mission."""

    def __init__(self, position, yaw: float, t: float, smooth: bool = False, max_accel: float = math.inf,
                 config: NavigatorConfig = NavigatorConfig()):
        self.p = np.asarray(position, dtype=float).reshape(3).copy()
        self.yaw = float(yaw)
        self.t = float(t)
        self.smooth, self.max_accel = smooth, max_accel
        self.limits = (config.max_xy_speed_m_s, config.max_up_m_s, config.max_down_m_s)
        self.roi = None  # (east, north) to face while flying (DO_SET_ROI_LOCATION), or None
        self.segments: list[Segment] = []

    def go(self, target, speed: float, seq: int, phase: str) -> None:
        target = np.asarray(target, dtype=float)
        d = target - self.p
        length = float(np.linalg.norm(d))
        # As slow as the MPC_*_VEL_MAX limits need, whatever the segment's speed.
        xy, up, down = self.limits
        peak = MIN_JERK_PEAK_SPEED if self.smooth else 1.0
        slowest = max(length / speed, math.hypot(d[0], d[1]) / xy, d[2] / up, -d[2] / down)
        if length <= 0.0:
            dt = 0.0
        elif self.smooth:
            dt = max(peak * slowest, math.sqrt(MIN_JERK_PEAK_ACCEL * length / self.max_accel))
        else:
            dt = slowest
        self._add(target, dt, seq, phase, self.smooth)

    def hold(self, seconds: float, seq: int, phase: str) -> None:
        if seconds > 0.0:
            self._add(self.p, seconds, seq, phase)

    def _add(self, target, dt: float, seq: int, phase: str, smooth: bool = False) -> None:
        if self.roi is not None:  # DO_SET_ROI_LOCATION: face it from where the segment goes
            dx, dy = self.roi[0] - target[0], self.roi[1] - target[1]
            if math.hypot(dx, dy) > ROI_MIN_DISTANCE_M:
                self.yaw = math.atan2(dy, dx)
        t1 = self.t + dt
        self.segments.append(Segment(self.t, t1, tuple(float(v) for v in self.p),
                                     tuple(float(v) for v in target), self.yaw, seq, phase, smooth))
        self.p = np.array(target, dtype=float)
        self.t = t1


class _Sampled:
    """What every reference source gives the navigator node: samples over the controller's horizon.
    Subclasses define sample(times) -> (pos, vel, yaw) and derivatives(times) -> (acc, jerk)."""

    def horizon(self, t: float, steps: int, dt: float) -> ReferenceHorizon:
        """The reference at t + k dt, k = 0..steps: what the navigator publishes each control tick."""
        times = t + dt * np.arange(steps + 1)
        pos, vel, yaw = self.sample(times)
        acc, jerk = self.derivatives(times)
        for a in (pos, vel, yaw, acc, jerk):
            a.setflags(write=False)  # not .flags.writeable: that makes a flags object first (~2x the cost)
        return ReferenceHorizon(float(t), float(dt), True, pos, vel, acc, jerk, yaw)

    def reference(self, t: float) -> Reference:
        return reference_at(self.horizon(t, 0, 0.0))


class Plan(_Sampled):
    """The whole flight as a time-parameterised reference, built once when a mission starts."""

    def __init__(self, segments, item_times: dict[int, float], start_time: float, start_position,
                 start_yaw: float, visits: tuple[tuple[int, float], ...] | None = None):
        self.start_time = float(start_time)
        start_position = tuple(float(v) for v in np.asarray(start_position, dtype=float).reshape(3))
        if not segments:  # nothing to fly: hold at the start
            segments = [Segment(self.start_time, self.start_time, start_position, start_position,
                                float(start_yaw), -1, "mission")]
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.item_times: dict[int, float] = dict(item_times)
        # (seq, arrival time) in flying order; an item appears once per DO_JUMP pass.
        self.visits: tuple[tuple[int, float], ...] = tuple(
            visits if visits is not None else sorted(item_times.items(), key=lambda kv: kv[1]))
        self.end_time: float = self.segments[-1].t1
        self.final_position: Vec3 = self.segments[-1].p1
        self.final_yaw: float = self.segments[-1].yaw
        # Flat arrays for the hot path.
        self._t0 = np.array([s.t0 for s in self.segments])
        self._t0_list = self._t0.tolist()  # for bisect: 0.2 us a scalar look-up, searchsorted 6 us
        self._p0 = np.array([s.p0 for s in self.segments])
        self._v = np.array([s.velocity for s in self.segments])
        self._yaw = np.array([s.yaw for s in self.segments])
        self._smooth = np.array([s.smooth for s in self.segments])
        self._any_smooth = bool(self._smooth.any())
        self._dp = np.array([s.p1 for s in self.segments]) - self._p0
        self._dur = np.array([s.duration for s in self.segments])
        self._poly = np.array([s.poly is not None for s in self.segments])
        self._any_poly = bool(self._poly.any())
        self._coef = np.array([np.reshape(s.poly, (3, SNAP_ORDER + 1)) if s.poly is not None
                               else np.zeros((3, SNAP_ORDER + 1)) for s in self.segments])
        # Constant-velocity segments (neither minimum-jerk nor minimum-snap), for horizon()'s one-segment case.
        self._linear = [not s.smooth and s.poly is None for s in self.segments]
        self._rows_key: tuple[int, int] | None = None  # (segment, steps) of horizon()'s cached rows
        self._rows: tuple = ()  # and the segment's start point, velocity and start time
        self._offsets_key: tuple[int, float] | None = None  # (steps, dt) of horizon()'s sample offsets
        self._offsets: tuple = ()

    # ---- building -------------------------------------------------------------------------------

    @staticmethod
    def from_mission(items, projection, home_alt_amsl: float, start_position, start_yaw: float,
                     start_time: float, config: NavigatorConfig = NavigatorConfig(),
                     start_seq: int = 0) -> "Plan":
        items = list(items)
        if config.trajectory not in TRAJECTORIES:
            raise ValueError(f"unknown trajectory {config.trajectory!r}; choose from {TRAJECTORIES}")
        b = _Builder(start_position, start_yaw, start_time, smooth=config.trajectory == "minimum_jerk",
                     max_accel=config.max_accel_m_s2, config=config)
        w = _Walk(projection, home_alt_amsl, config, b)
        for item in items[:start_seq]:  # a resumed mission keeps the speed it had reached
            if item.command == m.DO_CHANGE_SPEED:
                _do_change_speed(w, item)

        w.pc = max(0, int(start_seq))
        while w.pc < len(items) and w.already_there(items[w.pc]):
            w.visit(items[w.pc].seq)
            w.pc += 1

        first_nav = next((it for it in items[w.pc:] if it.command in m.NAV_COMMANDS), None)
        if start_seq == 0:
            w.check_first_distance(items)
        if (first_nav is not None and first_nav.command != m.NAV_TAKEOFF and b.p[2] < GROUND_Z_M):
            alt = w.altitude(first_nav) if first_nav.command in _AT_ALTITUDE else math.nan
            alt = max(w.takeoff_altitude(alt), b.p[2])
            b.go((b.p[0], b.p[1], alt), config.climb_speed_m_s, first_nav.seq, "takeoff")

        while w.pc < len(items) and not w.ended:
            if len(w.visits) >= MAX_VISITS:
                if w.forever:
                    break  # hours of flight: the plan ends holding there
                raise m.MissionError(m.INVALID_PARAM2, items[w.pc].seq,
                                     f"DO_JUMP loops unroll to more than {MAX_VISITS} items")
            item = items[w.pc]
            w.pc += 1
            handler = HANDLERS.get(item.command)
            if handler is None:
                raise m.MissionError(m.UNSUPPORTED, item.seq, f"command {item.command} is not supported")
            handler(w, item)
            w.visit(item.seq)
        if w.loiter_forever:
            b.hold(math.inf, items[w.pc - 1].seq, "mission")
        if config.trajectory == "minimum_snap":
            segments, when = _minimum_snap(b.segments, config)
            return Plan(segments, {seq: when(t) for seq, t in w.item_times.items()}, start_time, start_position,
                        start_yaw, [(seq, when(t)) for seq, t in w.visits])
        return Plan(b.segments, w.item_times, start_time, start_position, start_yaw, w.visits)

    # ---- sampling (hot path) --------------------------------------------------------------------

    def horizon(self, t: float, steps: int, dt: float) -> ReferenceHorizon:
        """As _Sampled.horizon. Most ticks' horizons lie on one constant-velocity segment while it is
        flown: those take sample()'s arithmetic for that segment without its per-sample indexing (the
        same figures to the bit), and the segment's constant rows (velocity, yaw, zero acceleration
        and jerk: read-only, so shared) from the last such tick; the others the general path."""
        if self._offsets_key != (steps, dt):  # dt * np.arange(steps + 1), as a column, and its last value
            offsets = dt * np.arange(steps + 1)
            self._offsets_key, self._offsets = (steps, dt), (offsets[:, None], float(offsets[0]), float(offsets[-1]))
        offsets, first_offset, last_offset = self._offsets
        times = t + offsets
        first, last = t + first_offset, t + last_offset  # times[0] and times[-1]: the same sums in floats
        k = bisect.bisect_right(self._t0_list, first) - 1
        if not (dt >= 0.0 and self.start_time <= first and last < self.end_time and k >= 0 and self._linear[k]
                and (k + 1 == len(self._t0_list) or last < self._t0_list[k + 1])):
            return super().horizon(t, steps, dt)
        if self._rows_key != (k, steps):
            n = steps + 1
            vel, yaw, zeros = np.tile(self._v[k], (n, 1)), np.full(n, self._yaw[k]), np.zeros((n, 3))
            for a in (vel, yaw, zeros):
                a.flags.writeable = False
            self._rows_key, self._rows = (k, steps), (vel, yaw, zeros, self._p0[k], self._v[k], self._t0_list[k])
        vel, yaw, zeros, p0, v, t0 = self._rows
        pos = p0 + v * (times - t0)
        pos.setflags(write=False)
        return ReferenceHorizon(float(t), float(dt), True, pos, vel, zeros, zeros, yaw)

    def sample(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (n, 3), velocities (n, 3) and yaw (n,) at `times` (s), ENU.

        Right-continuous at corners (a time on a boundary gets the next segment's velocity). Before
        the start the reference is the start point, after the end the final point, both with zero
        velocity."""
        t = np.asarray(times, dtype=float)
        tc = np.minimum(np.maximum(t, self.start_time), self.end_time)
        i = np.searchsorted(self._t0, tc, side="right") - 1
        dt = tc - self._t0[i]
        vel = self._v[i]
        pos = self._p0[i] + vel * dt[:, None]
        if self._any_smooth:
            # Minimum-jerk legs: position along the leg by s(tau), velocity by s'(tau)/T.
            smooth = self._smooth[i]
            dur = self._dur[i]
            tau = np.where(dur > 0.0, dt / np.where(dur > 0.0, dur, 1.0), 0.0)
            s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
            ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2
            pos = np.where(smooth[:, None], self._p0[i] + self._dp[i] * s[:, None], pos)
            vel = np.where(smooth[:, None], vel * ds[:, None], vel)
        if self._any_poly:
            p_, v_, _, _ = self._poly_derivatives(i, dt)
            poly = self._poly[i][:, None]
            pos, vel = np.where(poly, p_, pos), np.where(poly, v_, vel)
        moving = (t >= self.start_time) & (t < self.end_time)
        vel = vel * moving[:, None]
        return pos, vel, self._yaw[i]

    def _poly_derivatives(self, i, dt):
        """Position and its first three time derivatives (n, 3) of the minimum-snap pieces i at dt."""
        dur = np.where(self._dur[i] > 0.0, self._dur[i], 1.0)
        tau = dt / dur
        out = []
        for m in range(4):
            c = self._coef[i][:, :, m:] * _FALLING[m][m:]  # (n, 3, 8 - m): d^m/dtau^m
            value = np.zeros(c.shape[:2])
            for k in range(c.shape[2] - 1, -1, -1):
                value = value * tau[:, None] + c[:, :, k]
            out.append(value / dur[:, None] ** m)
        return out

    def derivatives(self, times) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations and jerks (n, 3) at `times`: zero on constant-velocity segments (the corners'
        impulses are not represented); on minimum-jerk legs L/T^2 and L/T^3 times the second and
        third derivatives of s(tau)."""
        t = np.asarray(times, dtype=float)
        acc, jerk = np.zeros((len(t), 3)), np.zeros((len(t), 3))
        if self._any_poly:
            tc = np.minimum(np.maximum(t, self.start_time), self.end_time)
            i = np.searchsorted(self._t0, tc, side="right") - 1
            _, _, a, j = self._poly_derivatives(i, tc - self._t0[i])
            live = (self._poly[i] & (t >= self.start_time) & (t < self.end_time))[:, None]
            return np.where(live, a, 0.0), np.where(live, j, 0.0)
        if not self._any_smooth:
            return acc, jerk
        tc = np.minimum(np.maximum(t, self.start_time), self.end_time)
        i = np.searchsorted(self._t0, tc, side="right") - 1
        dur = self._dur[i]
        live = self._smooth[i] & (dur > 0.0) & (t >= self.start_time) & (t < self.end_time)
        safe = np.where(dur > 0.0, dur, 1.0)
        tau = (tc - self._t0[i]) / safe
        dds = (60.0 * tau - 180.0 * tau ** 2 + 120.0 * tau ** 3) / safe ** 2
        ddds = (60.0 - 360.0 * tau + 360.0 * tau ** 2) / safe ** 3
        acc = np.where(live[:, None], self._dp[i] * dds[:, None], 0.0)
        jerk = np.where(live[:, None], self._dp[i] * ddds[:, None], 0.0)
        return acc, jerk

    def path(self, t: float) -> PlanPath:
        """Corners of the flown polyline and the positions where items are reached, for display."""
        corners = [s.p0 for s in self.segments] + [self.final_position]
        corners = [p for i, p in enumerate(corners) if i == 0 or tuple(p) != tuple(corners[i - 1])]
        items = [self.reference(t_item).position for _, t_item in sorted(self.item_times.items())]
        return PlanPath(float(t), tuple(float(v) for p in corners for v in p),
                        tuple(float(v) for p in items for v in p))

    # ---- progress -------------------------------------------------------------------------------

    def _segment_at(self, t: float) -> Segment:
        tc = min(max(float(t), self.start_time), self.end_time)
        return self.segments[bisect.bisect_right(self._t0_list, tc) - 1]

    def phase(self, t: float) -> str:
        """"takeoff" | "mission" | "land" of the segment flown at t (clamped to the plan's span)."""
        return self._segment_at(t).phase

    def current_seq(self, t: float) -> int:
        """Seq of the mission item being flown toward at t (the next one from its arrival time on)."""
        return self._segment_at(t).seq

    def __repr__(self) -> str:
        return (f"Plan({len(self.segments)} segments, t {self.start_time:.3f}..{self.end_time:.3f} s, "
                f"items {sorted(self.item_times)})")


# ---- minimum snap -----------------------------------------------------------------------------------

SNAP_ORDER = 7  # degree of each piece
SNAP_CHECK_POINTS = 64  # samples per piece for the peak speed, acceleration and jerk
SNAP_ALLOCATION_PASSES = 2  # more chase the coupling between legs (a stretched leg reshapes its neighbours)
# _FALLING[m][k] = k! / (k - m)!: the m-th derivative of tau^k is _FALLING[m][k] tau^(k - m)
_FALLING = np.array([[math.perm(k, m) for k in range(SNAP_ORDER + 1)] for m in range(SNAP_ORDER)], dtype=float)


def minimum_snap_coefficients(points, durations) -> np.ndarray:
    """(n, 3, 8) coefficients in tau = (t - t_i) / T_i of the minimum-snap spline through points (n + 1, 3)
    with piece durations T (n,): at rest (v = a = j = 0) at both ends, C6 at every inner point. That
    makes the 8n conditions a square linear system whose solution minimises the integrated squared snap."""
    P, T = np.asarray(points, dtype=float), np.asarray(durations, dtype=float)
    n, size = len(T), SNAP_ORDER + 1
    A, b = np.zeros((size * n, size * n)), np.zeros((size * n, 3))
    row = 0

    def put(piece, m, tau_one, scale=1.0):
        """Add scale * (d^m/dt^m of the piece at tau = 1, or at tau = 0) to the current row."""
        cols = slice(piece * size, (piece + 1) * size)
        values = _FALLING[m] if tau_one else np.eye(size)[m] * _FALLING[m][m]
        A[row, cols] += scale * values / T[piece] ** m

    for i in range(n):
        put(i, 0, False)
        b[row] = P[i]
        row += 1
        put(i, 0, True)
        b[row] = P[i + 1]
        row += 1
    for m in range(1, 4):
        put(0, m, False)
        row += 1
        put(n - 1, m, True)
        row += 1
    for i in range(n - 1):
        for m in range(1, SNAP_ORDER):
            put(i, m, True)
            put(i + 1, m, False, -1.0)
            row += 1
    # sparse: a dense solve of the 8n x 8n system takes most of a second for a 64-leg mission.
    # Imported here: scipy.sparse is half a second of every autopilot's start-up, for smooth plans only.
    import scipy.sparse
    import scipy.sparse.linalg

    coef = scipy.sparse.linalg.splu(scipy.sparse.csc_matrix(A)).solve(b)
    return coef.reshape(n, size, 3).transpose(0, 2, 1)


def _peaks(coef, durations) -> np.ndarray:
    """(n, 3): each piece's peak speed, acceleration and jerk (norms)."""
    tau = np.linspace(0.0, 1.0, SNAP_CHECK_POINTS)
    out = np.zeros((len(durations), 3))
    for m in (1, 2, 3):
        powers = np.array([tau ** max(k - m, 0) * (k >= m) for k in range(SNAP_ORDER + 1)])  # (8, samples)
        values = np.einsum("nck,ks->ncs", coef * _FALLING[m], powers) / np.asarray(durations)[:, None, None] ** m
        out[:, m - 1] = np.linalg.norm(values, axis=1).max(axis=1)
    return out


def _allocate(points, speeds, config: NavigatorConfig):
    """Durations and coefficients of a minimum-snap run within the speed, acceleration and jerk limits."""
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    T = lengths / speeds
    limits = np.column_stack([speeds, np.full_like(speeds, config.max_accel_m_s2),
                              np.full_like(speeds, config.max_jerk_m_s3)])
    roots = np.array([1.0, 2.0, 3.0])  # speed, acceleration and jerk scale as 1/T, 1/T^2, 1/T^3
    for _ in range(SNAP_ALLOCATION_PASSES):  # stretch the legs that are over
        coef = minimum_snap_coefficients(points, T)
        T = T * np.maximum(1.0, ((_peaks(coef, T) / limits) ** (1.0 / roots)).max(axis=1))
    coef = minimum_snap_coefficients(points, T)
    # then the whole run at once: scaling time keeps the shape, so every limit holds after
    T = T * max(1.0, float(((_peaks(coef, T) / limits) ** (1.0 / roots)).max()))
    return T, coef


def _minimum_snap(segments, config: NavigatorConfig):
    """The segments with each run of waypoint legs as minimum-snap pieces, and the map from an old
    segment boundary time to its new one."""
    out, old_bounds, new_bounds = [], [segments[0].t0], [segments[0].t0]
    t, i = segments[0].t0, 0

    def in_run(s):
        return s.phase == "mission" and s.duration > 0.0 and s.p0 != s.p1

    while i < len(segments):
        j = i
        while j < len(segments) and in_run(segments[j]):
            j += 1
        if j == i:  # not a run: moved in time only
            s = segments[i]
            out.append(replace(s, t0=t, t1=t + s.duration))
            t += s.duration
            old_bounds.append(s.t1)
            new_bounds.append(t)
            i += 1
            continue
        run = segments[i:j]
        points = np.array([run[0].p0] + [s.p1 for s in run])
        speeds = np.array([math.dist(s.p0, s.p1) / s.duration for s in run])
        durations, coef = _allocate(points, speeds, config)
        for s, T, c in zip(run, durations, coef):
            out.append(replace(s, t0=t, t1=t + float(T), poly=tuple(float(v) for v in c.ravel())))
            t += float(T)
            old_bounds.append(s.t1)
            new_bounds.append(t)
        i = j
    table = dict(zip(old_bounds, new_bounds))
    return out, lambda old: table.get(old, float(np.interp(old, old_bounds, new_bounds)))


class _Continuing(_Sampled):
    """A reference that is no mission: no items, one phase, flown until the commander changes it."""

    phase_name = "mission"
    visits: tuple = ()
    item_times: dict = {}
    final_position: Vec3

    def phase(self, t: float) -> str:
        return self.phase_name

    def current_seq(self, t: float) -> int:
        return -1


class OffboardPlan(_Continuing):
    """The latest offboard setpoint over the horizon: held, or extrapolated by its velocity/acceleration.

    Per axis (ENU): a position given is where the reference is at the setpoint's time `t0`; else the
    reference goes on from `anchor` (where the previous reference was, or the vehicle on entering
    offboard). A velocity given moves it along (a position with a velocity is a moving setpoint, so the
    horizon never contradicts itself); an acceleration given changes that velocity (from the anchor's
    velocity when no velocity is given). Yaw: the setpoint's, or the anchor's, turned at the yaw rate.
    """

    phase_name = "offboard"

    def __init__(self, setpoint, anchor_position, anchor_velocity, anchor_yaw: float,
                 config: NavigatorConfig = NavigatorConfig()):
        self.setpoint = sp = setpoint
        self.start_time = self.t0 = float(sp.t)
        self.end_time = math.inf
        pos, vel, acc = (np.array(v, dtype=float) for v in (sp.position, sp.velocity, sp.acceleration))
        anchor = np.asarray(anchor_position, dtype=float)
        self._acc = np.where(np.isfinite(acc), acc, 0.0)
        self._v0 = np.where(np.isfinite(vel), vel, np.where(np.isfinite(acc), anchor_velocity, 0.0))
        self._p0 = np.where(np.isfinite(pos), pos, anchor)
        self._yaw0 = float(sp.yaw) if math.isfinite(sp.yaw) else float(anchor_yaw)
        self._yaw_rate = float(sp.yaw_rate) if math.isfinite(sp.yaw_rate) else 0.0
        self.final_position = tuple(float(v) for v in self._p0)
        # A position alone is reached at the cruise speed within the MPC_*_VEL_MAX limits, not as a step:
        # the reference goes there in a straight line from the anchor (each new setpoint from where the
        # last one's had got to), so every controller sees a trajectory it can fly.
        self._ramp = None
        if not (np.isfinite(vel).any() or np.isfinite(acc).any()) and np.linalg.norm(self._p0 - anchor) > 1e-6:
            b = _Builder(anchor, self._yaw0, self.t0, config=config)
            b.go(self._p0, config.cruise_speed_m_s, -1, "offboard")
            self._ramp = Plan(b.segments, {}, self.t0, anchor, self._yaw0)

    def sample(self, times):
        tau = np.maximum(np.asarray(times, dtype=float) - self.t0, 0.0)[:, None]
        yaw = (self._yaw0 + self._yaw_rate * tau[:, 0] + math.pi) % (2 * math.pi) - math.pi
        if self._ramp is not None:
            pos, vel, _ = self._ramp.sample(times)
            return pos, vel, yaw
        pos = self._p0 + self._v0 * tau + 0.5 * self._acc * tau ** 2
        vel = self._v0 + self._acc * tau
        return pos, vel, yaw

    def derivatives(self, times):
        n = len(np.asarray(times))
        if self._ramp is not None:
            return np.zeros((n, 3)), np.zeros((n, 3))
        return np.tile(self._acc, (n, 1)), np.zeros((n, 3))

    def path(self, t: float) -> PlanPath:
        p = tuple(float(v) for v in self._p0)
        return PlanPath(float(t), p, ())


ORBIT_YAW_FRONT_TO_CENTER, ORBIT_YAW_INITIAL, ORBIT_YAW_UNCONTROLLED, ORBIT_YAW_TANGENT, ORBIT_YAW_RC = range(5)


class OrbitPlan(_Continuing):
    """DO_ORBIT: a straight approach to the nearest point of the circle, then round it at `speed`.

    `radius_m` > 0 turns clockwise seen from above (MAVLink's sign), < 0 counter-clockwise; `turns`
    (inf: until told otherwise) full circles after the approach, then the plan ends there. Yaw by
    MAVLink's ORBIT_YAW_BEHAVIOUR: facing the centre, the initial heading (also for uncontrolled and
    RC-controlled), or along the tangent."""

    phase_name = "orbit"

    def __init__(self, center, radius_m: float, speed_m_s: float, yaw_behaviour: int, turns: float,
                 start_position, start_yaw: float, start_time: float, config: NavigatorConfig):
        self.center = np.array(center, dtype=float)
        self.radius = abs(float(radius_m))
        self.direction = -1.0 if radius_m > 0 else 1.0  # clockwise is negative in ENU
        self.speed = float(speed_m_s)
        self.yaw_behaviour, self.start_yaw = int(yaw_behaviour), float(start_yaw)
        p = np.asarray(start_position, dtype=float)
        offset = p[:2] - self.center[:2]
        self.theta0 = math.atan2(offset[1], offset[0]) if np.linalg.norm(offset) > 1e-6 else 0.0
        entry = np.array([*(self.center[:2] + self.radius * np.array([math.cos(self.theta0),
                                                                       math.sin(self.theta0)])), self.center[2]])
        b = _Builder(p, start_yaw, start_time, config=config)
        b.go(entry, min(config.cruise_speed_m_s, config.max_xy_speed_m_s), -1, "orbit")
        self._approach = Plan(b.segments, {}, start_time, p, start_yaw)
        self.start_time, self.t_circle = float(start_time), b.t
        self.end_time = self.t_circle + turns * 2 * math.pi * self.radius / self.speed
        self.omega = self.direction * self.speed / self.radius
        self.final_position = tuple(float(v) for v in self._circle(np.array([self.end_time]))[0][0]) \
            if math.isfinite(self.end_time) else tuple(float(v) for v in entry)

    def _circle(self, t):
        th = self.theta0 + self.omega * (t - self.t_circle)
        c, s = np.cos(th), np.sin(th)
        r, w = self.radius, self.omega
        pos = np.stack([self.center[0] + r * c, self.center[1] + r * s, np.full_like(th, self.center[2])], axis=1)
        vel = np.stack([-r * w * s, r * w * c, np.zeros_like(th)], axis=1)
        acc = np.stack([-r * w * w * c, -r * w * w * s, np.zeros_like(th)], axis=1)
        jerk = np.stack([r * w ** 3 * s, -r * w ** 3 * c, np.zeros_like(th)], axis=1)
        return pos, vel, acc, jerk

    def sample(self, times):
        t = np.minimum(np.asarray(times, dtype=float), self.end_time)
        pos, vel, yaw = self._approach.sample(t)
        on = t >= self.t_circle
        if on.any():
            cp, cv, _, _ = self._circle(t)
            pos, vel = np.where(on[:, None], cp, pos), np.where(on[:, None], cv, vel)
        moving = np.asarray(times, dtype=float) < self.end_time
        vel = vel * moving[:, None]
        if self.yaw_behaviour == ORBIT_YAW_FRONT_TO_CENTER:
            yaw = np.arctan2(self.center[1] - pos[:, 1], self.center[0] - pos[:, 0])
        elif self.yaw_behaviour == ORBIT_YAW_TANGENT:
            th = np.arctan2(pos[:, 1] - self.center[1], pos[:, 0] - self.center[0])
            yaw = th + self.direction * math.pi / 2
            yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        else:
            yaw = np.full(len(t), self.start_yaw)
        return pos, vel, yaw

    def derivatives(self, times):
        t = np.asarray(times, dtype=float)
        _, _, acc, jerk = self._circle(t)
        on = ((t >= self.t_circle) & (t < self.end_time))[:, None]
        return np.where(on, acc, 0.0), np.where(on, jerk, 0.0)

    def path(self, t: float) -> PlanPath:
        th = self.theta0 + np.linspace(0.0, 2 * math.pi, 37)
        corners = [tuple(self._approach.segments[0].p0)] + [
            (float(self.center[0] + self.radius * math.cos(a)), float(self.center[1] + self.radius * math.sin(a)),
             float(self.center[2])) for a in th]
        return PlanPath(float(t), tuple(v for p in corners for v in p), ())


class _Walk:
    """One pass over the mission while a plan is built: the handlers' shared state."""

    def __init__(self, projection, home_alt_amsl: float, config: NavigatorConfig, builder: _Builder):
        self.projection, self.home_alt, self.config = projection, home_alt_amsl, config
        self.b = builder
        self.speed = config.cruise_speed_m_s  # horizontal speed of the next segments
        self.pc = 0  # index of the next item to fly
        self.item_times: dict[int, float] = {}
        self.visits: list[tuple[int, float]] = []
        self.jumps_left: dict[int, int] = {}  # DO_JUMP seq -> repeats still to do
        self.ended = False  # a land/RTL item brought the flight down, or a loiter holds forever: the plan ends
        self.loiter_forever = False  # a NAV_LOITER_UNLIM ended the walk: hold there
        self.forever = False  # a DO_JUMP repeats forever: unrolled up to MAX_VISITS, then the plan ends

    def visit(self, seq: int) -> None:
        self.item_times.setdefault(seq, self.b.t)
        self.visits.append((seq, self.b.t))

    def horizontal(self, item):
        """ENU (east, north) of the item, or None for "here" (lat/lon both 0, or NaN)."""
        lat, lon = item.lat_deg, item.lon_deg
        if not (_finite(lat) and _finite(lon)) or (item.x == 0 and item.y == 0):
            return None
        return self.projection.to_enu(lat, lon, self.home_alt)[:2]

    def altitude(self, item) -> float:
        """Altitude relative to home, m (NaN if not given)."""
        if not _finite(item.z):
            return math.nan
        if item.frame in m.GLOBAL_FRAMES:
            return float(item.z) - self.home_alt
        if item.frame in m.RELATIVE_FRAMES:
            return float(item.z)
        raise m.MissionError(m.UNSUPPORTED_FRAME, item.seq, f"frame {item.frame} is not a global frame")

    def takeoff_altitude(self, alt: float) -> float:
        return alt if _finite(alt) and alt > 0.0 else self.config.takeoff_altitude_m

    def set_yaw(self, item) -> None:
        if _finite(item.param4):
            self.b.yaw = mavlink_yaw_to_enu(item.param4)

    def land_here(self, seq: int) -> None:
        b = self.b
        b.go((b.p[0], b.p[1], -self.config.land_sink_m), self.config.land_speed_m_s, seq, "land")
        self.ended = True

    def check_first_distance(self, items) -> None:
        """MIS_DIST_1WP: the first waypoint with a position must be within it of home."""
        limit = self.config.first_wp_max_dist_m
        first = next((it for it in items if it.command in m.NAV_COMMANDS and self.horizontal(it) is not None), None)
        if limit <= 0.0 or first is None:
            return
        distance = math.hypot(*self.horizontal(first))
        if distance > limit:
            raise m.MissionError(m.DENIED, first.seq,
                                 f"first waypoint {distance:.0f} m from home (MIS_DIST_1WP {limit:.0f} m)")

    def already_there(self, item) -> bool:
        b = self.b
        if item.command != m.NAV_WAYPOINT or b.p[2] >= GROUND_Z_M:
            return False
        alt, xy = self.altitude(item), self.horizontal(item)
        near = xy is None or math.hypot(xy[0] - b.p[0], xy[1] - b.p[1]) <= self.config.acceptance_radius_m
        return near and _finite(alt) and alt < GROUND_Z_M


# ---- one handler per mission command: handler(walk, item) adds the item's segments ---------------

def _nav_takeoff(w: _Walk, item) -> None:
    b = w.b
    alt = max(w.takeoff_altitude(w.altitude(item)), b.p[2])
    w.set_yaw(item)
    b.go((b.p[0], b.p[1], alt), w.config.climb_speed_m_s, item.seq, "takeoff")
    xy = w.horizontal(item)
    if xy is not None:
        b.go((xy[0], xy[1], alt), w.speed, item.seq, "takeoff")


def _nav_waypoint(w: _Walk, item) -> None:
    """NAV_WAYPOINT, and NAV_LOITER_TIME (the same with a hold that check_item makes compulsory)."""
    b = w.b
    xy = w.horizontal(item)
    alt = w.altitude(item)
    target = (b.p[0] if xy is None else xy[0], b.p[1] if xy is None else xy[1],
              alt if _finite(alt) else b.p[2])
    w.set_yaw(item)
    b.go(target, w.speed, item.seq, "mission")
    if _finite(item.param1):
        b.hold(float(item.param1), item.seq, "mission")


def _nav_land(w: _Walk, item) -> None:
    b = w.b
    xy = w.horizontal(item)
    w.set_yaw(item)
    if xy is not None and math.hypot(xy[0] - b.p[0], xy[1] - b.p[1]) > LAND_HORIZONTAL_TOLERANCE_M:
        b.go((xy[0], xy[1], b.p[2]), w.speed, item.seq, "land")
    w.land_here(item.seq)


def _nav_return_to_launch(w: _Walk, item) -> None:
    b = w.b
    if b.p[2] < w.config.rtl_altitude_m:
        b.go((b.p[0], b.p[1], w.config.rtl_altitude_m), w.config.climb_speed_m_s, item.seq, "land")
    if math.hypot(b.p[0], b.p[1]) > LAND_HORIZONTAL_TOLERANCE_M:
        b.go((0.0, 0.0, b.p[2]), w.config.cruise_speed_m_s, item.seq, "land")
    w.land_here(item.seq)


def _do_change_speed(w: _Walk, item) -> None:
    if _finite(item.param2) and item.param2 > 0.0:
        w.speed = float(item.param2)


def _do_jump(w: _Walk, item) -> None:
    left = w.jumps_left.setdefault(item.seq, int(item.param2))
    if left == m.JUMP_FOREVER:
        w.forever = True
        w.pc = int(item.param1)
    elif left > 0:
        w.jumps_left[item.seq] = left - 1
        w.pc = int(item.param1)


def _nav_loiter_unlim(w: _Walk, item) -> None:
    """Fly there and hold until told otherwise: the plan ends holding there (items after it wait)."""
    _nav_waypoint(w, dataclasses.replace(item, param1=math.nan))
    w.ended = w.loiter_forever = True  # the hold goes after the item is visited: it is reached on arrival


def _nav_loiter_turns(w: _Walk, item) -> None:
    """Fly to the centre's circle of radius param3 (> 0 clockwise, < 0 counter-clockwise, as MAVLink),
    round it param1 times (a polygon of LOITER_SEGMENTS_PER_TURN sides a turn), and go on from there."""
    b = w.b
    _nav_waypoint(w, dataclasses.replace(item, param1=math.nan, param4=math.nan))
    radius = item.param3 if _finite(item.param3) else 0.0
    if abs(radius) < LAND_HORIZONTAL_TOLERANCE_M:
        return
    centre = b.p.copy()
    direction = -1.0 if radius > 0 else 1.0
    r = abs(radius)
    b.go(centre + (r, 0.0, 0.0), w.speed, item.seq, "mission")
    steps = int(round(float(item.param1) * LOITER_SEGMENTS_PER_TURN))
    for k in range(1, steps + 1):
        a = direction * 2 * math.pi * k / LOITER_SEGMENTS_PER_TURN
        b.go(centre + (r * math.cos(a), r * math.sin(a), 0.0), w.speed, item.seq, "mission")


def _nav_loiter_to_alt(w: _Walk, item) -> None:
    """Fly to the position at the current altitude, then climb or descend there to the item's."""
    b = w.b
    xy = w.horizontal(item)
    if xy is not None:
        b.go((xy[0], xy[1], b.p[2]), w.speed, item.seq, "mission")
    alt = w.altitude(item)
    if _finite(alt):
        b.go((b.p[0], b.p[1], alt), w.config.climb_speed_m_s, item.seq, "mission")


def _delay(w: _Walk, item) -> None:
    """NAV_DELAY and CONDITION_DELAY: hold where the vehicle is for param1 s."""
    w.b.hold(float(item.param1), item.seq, "mission")


def _condition_yaw(w: _Walk, item) -> None:
    """Turn in place to param1 deg (absolute, north = 0, clockwise; relative if param4 = 1, in the
    direction of param3: 1 clockwise, -1 counter-clockwise) at param2 deg/s."""
    b = w.b
    if _finite(item.param4) and item.param4 == 1:
        clockwise = item.param3 if _finite(item.param3) and item.param3 != 0 else 1.0
        delta = -math.copysign(math.radians(item.param1), clockwise)
    else:
        delta = (mavlink_yaw_to_enu(item.param1) - b.yaw + math.pi) % (2 * math.pi) - math.pi
    rate = math.radians(item.param2 if _finite(item.param2) and item.param2 > 0 else DEFAULT_YAW_RATE_DEG_S)
    steps = max(1, int(math.ceil(abs(delta) / YAW_STEP_RAD)))
    start = b.yaw
    for k in range(1, steps + 1):
        b.yaw = (start + delta * k / steps + math.pi) % (2 * math.pi) - math.pi
        b.hold(abs(delta) / steps / rate, item.seq, "mission")


def _do_set_roi_location(w: _Walk, item) -> None:
    w.b.roi = w.horizontal(item)


def _do_set_roi_none(w: _Walk, item) -> None:
    w.b.roi = None


def _no_motion(w: _Walk, item) -> None:
    """DO_LAND_START (a marker) and camera/gimbal items: nothing to fly (the commander logs the
    camera items when they are reached)."""


# MAV_CMD -> handler. A new mission command is a handler above, a line here, and its number in
# mission.SUPPORTED_COMMANDS (the upload check, which cannot import the navigator).
HANDLERS = {
    m.NAV_WAYPOINT: _nav_waypoint,
    m.NAV_LOITER_TIME: _nav_waypoint,
    m.NAV_TAKEOFF: _nav_takeoff,
    m.NAV_LAND: _nav_land,
    m.NAV_RETURN_TO_LAUNCH: _nav_return_to_launch,
    m.NAV_LOITER_UNLIM: _nav_loiter_unlim,
    m.NAV_LOITER_TURNS: _nav_loiter_turns,
    m.NAV_LOITER_TO_ALT: _nav_loiter_to_alt,
    m.NAV_DELAY: _delay,
    m.CONDITION_DELAY: _delay,
    m.CONDITION_YAW: _condition_yaw,
    m.DO_CHANGE_SPEED: _do_change_speed,
    m.DO_JUMP: _do_jump,
    m.DO_SET_ROI_LOCATION: _do_set_roi_location,
    m.DO_SET_ROI_NONE: _do_set_roi_none,
    m.DO_LAND_START: _no_motion,
    **{command: _no_motion for command in m.CAMERA_COMMANDS},
}
_AT_ALTITUDE = (m.NAV_WAYPOINT, m.NAV_LOITER_TIME, m.NAV_LOITER_UNLIM, m.NAV_LOITER_TURNS, m.NAV_LOITER_TO_ALT)
