"""Mission -> time-parameterised reference trajectory (pure math: no I/O, no MAVLink).

When a mission starts, `Plan.from_mission` turns the stored `MissionItem`s into a chain of straight
segments flown at constant velocity (a piecewise-linear reference, as García & Rosero, JAMRIS 2022),
each with a constant yaw, one handler per mission command (HANDLERS, at the end of this module). The NMPC then samples the plan over its horizon with `Plan.sample`, which is
vectorised (one `np.searchsorted` per call) because it runs every control tick.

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
- Without a land item the plan ends holding at the last point reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from autopilot import mission as m
from autopilot.msgs import PlanPath, Reference, ReferenceHorizon, Vec3
from autopilot.param_store import FLOAT, INT, ParamSpec

GROUND_Z_M = 0.5  # below this the start counts as "on the ground" (implicit takeoff)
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


TRAJECTORIES = ("linear", "minimum_jerk", "minimum_snap")
# The settings as parameters (PX4's names), defaults from NavigatorConfig's. A PARAM_SET acts on the
# next plan: the commander builds each plan's config with config_from_params.
_DEFAULT = NavigatorConfig()
PARAMS = (
    ParamSpec("MIS_TAKEOFF_ALT", _DEFAULT.takeoff_altitude_m, 0.3, 100.0, FLOAT, "m", "navigator",
              "takeoff altitude above home when a takeoff gives none"),
    ParamSpec("MPC_XY_CRUISE", _DEFAULT.cruise_speed_m_s, 0.1, 10.0, FLOAT, "m/s", "navigator",
              "horizontal speed until a DO_CHANGE_SPEED says otherwise, and of RTL"),
    ParamSpec("MPC_Z_VEL_MAX_UP", _DEFAULT.climb_speed_m_s, 0.1, 5.0, FLOAT, "m/s", "navigator",
              "climb speed of takeoffs"),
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
    ParamSpec("MPC_JERK_AUTO", _DEFAULT.max_jerk_m_s3, 0.5, 500.0, FLOAT, "m/s^3", "navigator",
              "jerk limit of the minimum-snap reference"),
)


def config_from_params(params, cruise_speed_m_s: float | None = None) -> NavigatorConfig:
    """The config the parameters give; `cruise_speed_m_s` (a DO_CHANGE_SPEED command) overrides MPC_XY_CRUISE."""
    p = params
    cruise = cruise_speed_m_s if cruise_speed_m_s is not None else p["MPC_XY_CRUISE"]
    return NavigatorConfig(takeoff_altitude_m=p["MIS_TAKEOFF_ALT"], climb_speed_m_s=p["MPC_Z_VEL_MAX_UP"],
                           land_speed_m_s=p["MPC_LAND_SPEED"], cruise_speed_m_s=cruise,
                           trajectory=TRAJECTORIES[int(p["QP_TRAJ_TYPE"])],
                           max_accel_m_s2=p["MPC_ACC_HOR"], acceptance_radius_m=p["NAV_ACC_RAD"],
                           max_jerk_m_s3=p["MPC_JERK_AUTO"])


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
    def vec(a):
        return (float(a[k, 0]), float(a[k, 1]), float(a[k, 2]))
    return Reference(horizon.t + k * horizon.dt, vec(horizon.position), vec(horizon.velocity),
                     float(horizon.yaw[k]), vec(horizon.acceleration), vec(horizon.jerk))


NO_REFERENCE = ReferenceHorizon(math.nan, math.nan, False, *(np.zeros((0, 3)),) * 4, np.zeros(0))


def mavlink_yaw_to_enu(yaw_deg: float) -> float:
    """MAVLink yaw (deg, 0 = north, clockwise) -> ENU yaw (rad, 0 = east, CCW), wrapped to [-pi, pi)."""
    yaw = math.pi / 2 - math.radians(yaw_deg)
    return (yaw + math.pi) % (2 * math.pi) - math.pi


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


class _Builder:
    """Accumulates segments while walking the mission."""

    def __init__(self, position, yaw: float, t: float, smooth: bool = False, max_accel: float = math.inf):
        self.p = np.asarray(position, dtype=float).reshape(3).copy()
        self.yaw = float(yaw)
        self.t = float(t)
        self.smooth, self.max_accel = smooth, max_accel
        self.segments: list[Segment] = []

    def go(self, target, speed: float, seq: int, phase: str) -> None:
        target = np.asarray(target, dtype=float)
        length = float(np.linalg.norm(target - self.p))
        if length <= 0.0:
            dt = 0.0
        elif self.smooth:
            dt = max(MIN_JERK_PEAK_SPEED * length / speed, math.sqrt(MIN_JERK_PEAK_ACCEL * length / self.max_accel))
        else:
            dt = length / speed
        self._add(target, dt, seq, phase, self.smooth)

    def hold(self, seconds: float, seq: int, phase: str) -> None:
        if seconds > 0.0:
            self._add(self.p, seconds, seq, phase)

    def _add(self, target, dt: float, seq: int, phase: str, smooth: bool = False) -> None:
        t1 = self.t + dt
        self.segments.append(Segment(self.t, t1, tuple(float(v) for v in self.p),
                                     tuple(float(v) for v in target), self.yaw, seq, phase, smooth))
        self.p = np.array(target, dtype=float)
        self.t = t1


class Plan:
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

    # ---- building -------------------------------------------------------------------------------

    @staticmethod
    def from_mission(items, projection, home_alt_amsl: float, start_position, start_yaw: float,
                     start_time: float, config: NavigatorConfig = NavigatorConfig(),
                     start_seq: int = 0) -> "Plan":
        items = list(items)
        if config.trajectory not in TRAJECTORIES:
            raise ValueError(f"unknown trajectory {config.trajectory!r}; choose from {TRAJECTORIES}")
        b = _Builder(start_position, start_yaw, start_time, smooth=config.trajectory == "minimum_jerk",
                     max_accel=config.max_accel_m_s2)
        w = _Walk(projection, home_alt_amsl, config, b)
        for item in items[:start_seq]:  # a resumed mission keeps the speed it had reached
            if item.command == m.DO_CHANGE_SPEED:
                _do_change_speed(w, item)

        w.pc = max(0, int(start_seq))
        while w.pc < len(items) and w.already_there(items[w.pc]):
            w.visit(items[w.pc].seq)
            w.pc += 1

        first_nav = next((it for it in items[w.pc:] if it.command in m.NAV_COMMANDS), None)
        if (first_nav is not None and first_nav.command != m.NAV_TAKEOFF and b.p[2] < GROUND_Z_M):
            alt = w.altitude(first_nav) if first_nav.command in (m.NAV_WAYPOINT, m.NAV_LOITER_TIME) else math.nan
            alt = max(w.takeoff_altitude(alt), b.p[2])
            b.go((b.p[0], b.p[1], alt), config.climb_speed_m_s, first_nav.seq, "takeoff")

        while w.pc < len(items) and not w.on_ground:
            if len(w.visits) >= MAX_VISITS:
                raise m.MissionError(m.INVALID_PARAM2, items[w.pc].seq,
                                     f"DO_JUMP loops unroll to more than {MAX_VISITS} items")
            item = items[w.pc]
            w.pc += 1
            handler = HANDLERS.get(item.command)
            if handler is None:
                raise m.MissionError(m.UNSUPPORTED, item.seq, f"command {item.command} is not supported")
            handler(w, item)
            w.visit(item.seq)
        if config.trajectory == "minimum_snap":
            segments, when = _minimum_snap(b.segments, config)
            return Plan(segments, {seq: when(t) for seq, t in w.item_times.items()}, start_time, start_position,
                        start_yaw, [(seq, when(t)) for seq, t in w.visits])
        return Plan(b.segments, w.item_times, start_time, start_position, start_yaw, w.visits)

    # ---- sampling (hot path) --------------------------------------------------------------------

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

    def horizon(self, t: float, steps: int, dt: float) -> ReferenceHorizon:
        """The reference at t + k dt, k = 0..steps: what the navigator publishes each control tick."""
        times = t + dt * np.arange(steps + 1)
        pos, vel, yaw = self.sample(times)
        acc, jerk = self.derivatives(times)
        for a in (pos, vel, yaw, acc, jerk):
            a.flags.writeable = False
        return ReferenceHorizon(float(t), float(dt), True, pos, vel, acc, jerk, yaw)

    def reference(self, t: float) -> Reference:
        return reference_at(self.horizon(t, 0, 0.0))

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
        i = int(np.searchsorted(self._t0, tc, side="right")) - 1
        return self.segments[i]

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
    # sparse: a dense solve of the 8n x 8n system takes most of a second for a 64-leg mission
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
        self.on_ground = False  # a land/RTL item brought the flight down: the plan ends there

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
        self.on_ground = True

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
    if math.hypot(b.p[0], b.p[1]) > LAND_HORIZONTAL_TOLERANCE_M:
        b.go((0.0, 0.0, b.p[2]), w.config.cruise_speed_m_s, item.seq, "land")
    w.land_here(item.seq)


def _do_change_speed(w: _Walk, item) -> None:
    if _finite(item.param2) and item.param2 > 0.0:
        w.speed = float(item.param2)


def _do_jump(w: _Walk, item) -> None:
    left = w.jumps_left.setdefault(item.seq, int(item.param2))
    if left > 0:
        w.jumps_left[item.seq] = left - 1
        w.pc = int(item.param1)


# MAV_CMD -> handler. A new mission command is a handler above, a line here, and its number in
# mission.SUPPORTED_COMMANDS (the upload check, which cannot import the navigator).
HANDLERS = {
    m.NAV_WAYPOINT: _nav_waypoint,
    m.NAV_LOITER_TIME: _nav_waypoint,
    m.NAV_TAKEOFF: _nav_takeoff,
    m.NAV_LAND: _nav_land,
    m.NAV_RETURN_TO_LAUNCH: _nav_return_to_launch,
    m.DO_CHANGE_SPEED: _do_change_speed,
    m.DO_JUMP: _do_jump,
}
