"""Arming, flight modes and the flight state machine, as PX4's commander sees them (no I/O).

Modes are PX4's (main mode, AUTO sub mode) so ground stations show and set them as they would on
PX4. The flight state follows the vehicle:

    idle --arm+takeoff/mission--> takeoff/mission --land item/LAND--> land --touchdown--> landed
    (disarms automatically)                     +--plan ends without landing--> hold

Every request (a command, a mode change, the data-link failsafe, the plan's end, touchdown) is an
event of one table, TRANSITIONS: for each event, rows by the state it starts from, each with its
guards (a refusal gives its MAV_RESULT and the STATUSTEXT that says why), the flight states it leads
to and what it does. `set_mode` dispatches through the same table ("mode HOLD", ...).

Each transition that flies builds a new time-parameterised Plan (navigator.py) from the stored
mission or from the command; the controller only ever follows `commander.plan`.

The mission has a current item (PX4's): it advances as items are reached, HOLD pauses the mission
and keeps it, MISSION resumes from it (from the current position), DO_SET_MISSION_CURRENT moves it,
and it returns to 0 once the mission has been flown to the end. Navigation settings come from the
parameter store each time a plan is built, so a PARAM_SET acts on the next plan. Failsafe: a lost
GCS data link in flight triggers NAV_DLL_ACT (none by default, as PX4); the vehicle's own failsafes
(failsafe.py: battery, geofence, position loss, motor failure) arrive as `failsafe(action, reason)`,
a weaker action never replacing a stronger one still being flown (PX4's order: hold < return < land
< terminate). RTL returns to the nearest of home and the rally points (PX4's RTL_TYPE 0), and lands.

Offboard (PX4's main mode 6), goto and orbit are rows of the same table: OFFBOARD is entered only
with a setpoint fresher than OFFBOARD_STREAM_S (a >= 2 Hz stream), each valid setpoint replaces the
offboard reference (navigator.OffboardPlan), and one older than COM_OF_LOSS_T triggers
COM_OBL_RC_ACT. DO_REPOSITION flies to its point and holds there (HOLD, as PX4); DO_ORBIT circles
(navigator.OrbitPlan; shown as PX4's POSCTL/ORBIT). Setpoints and targets beyond MPC_*_VEL_MAX or
the GF_MAX_* fence are refused with a STATUSTEXT, and the vehicle keeps what it was flying.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot import failsafe as fs
from autopilot import geofence
from autopilot import mission as m
from autopilot import navigator
from autopilot.geometry import LocalProjection, yaw_of
from autopilot.msgs import OffboardSetpoint, VehicleState
from autopilot.navigator import NavigatorConfig, Plan
from autopilot.param_store import FLOAT, INT, ParamSpec, ParamStore

# MAV_RESULT, what every request answers (pymavlink's values; the dialect module is data).
ACCEPTED, DENIED, FAILED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED

# PX4 custom modes (not in MAVLink's common dialect): main mode in bits 16-23, AUTO sub mode in 24-31.
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_OFFBOARD = 1, 2, 3, 4, 6
AUTO_READY, AUTO_TAKEOFF, AUTO_LOITER, AUTO_MISSION, AUTO_RTL, AUTO_LAND = 1, 2, 3, 4, 5, 6
POSCTL_ORBIT = 1  # PX4 reports an orbit as POSCTL with this sub mode
MODE_NAMES = {AUTO_READY: "READY", AUTO_TAKEOFF: "TAKEOFF", AUTO_LOITER: "HOLD", AUTO_MISSION: "MISSION",
              AUTO_RTL: "RTL", AUTO_LAND: "LAND"}

FLYING_STATES = ("takeoff", "mission", "hold", "land", "offboard", "orbit")
OFFBOARD_STREAM_S = 0.5  # offboard is entered only with a setpoint this fresh: a stream of >= 2 Hz
OFFBOARD_ACTIONS = ("position", "altitude", "manual", "rtl", "land", "hold")  # COM_OBL_RC_ACT, PX4's 0..5
ORBIT_DEFAULT_RADIUS_M, ORBIT_DEFAULT_SPEED_M_S = 2.0, 1.0
ORBIT_MIN_RADIUS_M, ORBIT_MAX_RADIUS_M = 1.0, 100.0
TOUCHDOWN_ESTIMATE_MAX_M = 0.5  # estimated height above home below which a detected touchdown counts
REACH_GRACE_S = 1.0  # an item may be reached this long after the plan has moved on to the next
ARM_MAX_HEIGHT_M = 0.3  # arming is refused above this: the vehicle is not on the ground
DATALINK_ACTIONS = ("none", "hold", "rtl", "land")  # NAV_DLL_ACT values, PX4's
FAILSAFE_RANK = {"hold": 1, "rtl": 2, "land": 3, "terminate": 4}  # a weaker one never replaces a stronger

PARAMS = (
    ParamSpec("NAV_DLL_ACT", 0, 0, len(DATALINK_ACTIONS) - 1, INT, "", "commander",
              "action when the ground station is silent for COM_DL_LOSS_T in flight: "
              "0 none, 1 hold, 2 return to launch, 3 land", choices=DATALINK_ACTIONS),
    ParamSpec("COM_DL_LOSS_T", 10.0, 1.0, 300.0, FLOAT, "s", "commander",
              "ground-station silence (wall clock) that counts as a lost data link"),
    ParamSpec("COM_OF_LOSS_T", 1.0, 0.1, 60.0, FLOAT, "s", "commander",
              "offboard setpoints this late (sim time) count as a lost stream: COM_OBL_RC_ACT"),
    ParamSpec("COM_OBL_RC_ACT", 0, 0, len(OFFBOARD_ACTIONS) - 1, INT, "", "commander",
              "action when the offboard stream is lost: 0 position, 1 altitude, 2 manual (with no pilot "
              "here these three hold), 3 return to launch, 4 land, 5 hold", choices=OFFBOARD_ACTIONS),
    ParamSpec("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, FLOAT, "m", "commander",
              "offboard, goto and orbit targets farther from home are refused, and the geofence failsafe "
              "(GF_ACTION) acts before the vehicle goes there (0: no limit)"),
    ParamSpec("GF_MAX_VER_DIST", 0.0, 0.0, 1000.0, FLOAT, "m", "commander",
              "offboard, goto and orbit targets higher above home are refused, and the geofence failsafe "
              "(GF_ACTION) acts before the vehicle goes there (0: no limit)"),
)


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def split_custom_mode(mode: int) -> tuple[int, int]:
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


def mode_supported(main: int, sub: int) -> bool:
    return (main == MAIN_AUTO and sub in MODE_NAMES) or main == MAIN_OFFBOARD


@dataclass
class Notice:
    """Something the commander wants said: an event for the log and a STATUSTEXT for the GCS."""

    level: str
    text: str


class Commander:
    def __init__(self, projection: LocalProjection, params: ParamStore | None = None):
        self.projection = projection
        # On its own (tests), a commander keeps just the parameters it and the navigator read.
        self.params = params if params is not None else ParamStore(navigator.PARAMS + PARAMS + navigator.ADDED_PARAMS
                                                                   + fs.PARAMS)
        self.armed = False
        self.main_mode = MAIN_AUTO
        self.sub_mode = AUTO_READY
        self.state = "idle"
        self.plan: Plan | None = None
        self.mission: list[m.MissionItem] = []
        self.reached: list[int] = []  # seqs reached, in order, for MISSION_ITEM_REACHED
        self.reached_epoch = 0  # +1 each time `reached` is cleared (a mission restarts from item 0)
        self._reached_set: set[int] = set()
        self.missed: list[int] = []  # seqs missed (not within their acceptance radius in time), in order
        self._inside_since: dict[int, float] = {}  # visit -> since when the vehicle is within its radius
        self.notices: list[Notice] = []
        self.t = 0.0
        self.vehicle: VehicleState | None = None
        self.current_seq = 0  # the mission's current item while not flying it
        self.mission_complete = False  # flown to its end since it was started
        self.speed_override: float | None = None  # DO_CHANGE_SPEED command, until the next mission start
        self._next_visit = 0  # index into plan.visits of the next item to be reached
        self._failsafe_done = False
        self._failsafe_plan: tuple[int, Plan] | None = None  # (rank, plan) of the vehicle failsafe last acted on
        self.rally: list[m.MissionItem] = []  # MISSION_TYPE_RALLY points, for RTL
        self.offboard: OffboardSetpoint | None = None  # the latest valid offboard setpoint
        self._last_refusal = ("", -math.inf)  # (text, t) of the last setpoint refusal said
        self.arm_check = lambda: None  # other modules' pre-arm checks (the estimator's): a reason or None
        # The plan's phase and seq at a time (plans do not change): asked several times a step (the
        # node, the update, /mission/current, telemetry), looked up once.
        self._phase_at: tuple = (None, math.nan, "")
        self._seq_at: tuple = (None, math.nan, 0)

    # -- queries --------------------------------------------------------------------------------
    @property
    def nav_config(self) -> NavigatorConfig:
        return navigator.config_from_params(self.params, self.speed_override)

    @property
    def custom_mode(self) -> int:
        if self.main_mode == MAIN_AUTO:
            return custom_mode(MAIN_AUTO, self.sub_mode)
        return custom_mode(self.main_mode, POSCTL_ORBIT if self.state == "orbit" else 0)

    @property
    def flying(self) -> bool:
        return self.state in FLYING_STATES

    @property
    def mode_name(self) -> str:
        if self.main_mode == MAIN_OFFBOARD:
            return "OFFBOARD"
        if self.main_mode == MAIN_POSCTL:
            return "ORBIT"
        name = MODE_NAMES.get(self.sub_mode)  # asked every step: the str() only when it is needed
        return name if name is not None else str(self.sub_mode)

    def mission_seq(self) -> int:
        if self.plan is not None and self.state == "mission":
            plan, t, seq = self._seq_at
            if plan is not self.plan or t != self.t:
                seq = self.plan.current_seq(self.t)
                self._seq_at = (self.plan, self.t, seq)
            return max(0, seq)
        return self.current_seq if self.current_seq < len(self.mission) else 0

    def phase(self) -> str:
        """/mission/current state: idle, takeoff, mission, hold, land, landed."""
        if self.state == "mission" and self.plan is not None:
            plan, t, phase = self._phase_at
            if plan is not self.plan or t != self.t:
                phase = self.plan.phase(self.t)
                self._phase_at = (self.plan, self.t, phase)
            return phase
        return self.state

    # -- requests: each goes through TRANSITIONS and returns a MAV_RESULT ------------------------
    def set_mission(self, items: list[m.MissionItem]) -> None:
        self.mission = list(items)
        self.reached.clear()
        self.missed.clear()
        self._reached_set.clear()
        self.reached_epoch += 1
        self.current_seq = 0
        self.mission_complete = False
        if self.state == "mission":  # the mission being flown is gone: stop where we are
            self.hold()

    def arm(self) -> int:
        return self._request("arm")

    def disarm(self, force: bool = False) -> int:
        return self._request("disarm", force)

    def takeoff(self, altitude_m: float) -> int:
        return self._request("takeoff", altitude_m)

    def land(self) -> int:
        return self._request("land")

    def return_to_launch(self) -> int:
        return self._request("rtl")

    def hold(self) -> int:
        return self._request("hold")

    def start_mission(self, from_seq: int | None = None) -> int:
        """Fly the mission from `from_seq` (default: the current item; 0 after a completed mission)."""
        return self._request("mission", from_seq)

    def set_current(self, seq: int) -> int:
        """DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT: fly to `seq` next (now, if in a mission)."""
        return self._request("set_current", seq)

    def change_speed(self, speed_m_s: float) -> int:
        """DO_CHANGE_SPEED as a command: the cruise speed from now on (a mission in flight is re-planned)."""
        return self._request("change_speed", speed_m_s)

    def set_rally(self, items: list[m.MissionItem]) -> None:
        self.rally = list(items)

    def failsafe(self, action: str, reason: str) -> int:
        """A vehicle failsafe (failsafe.py): warn, hold, rtl, land or terminate, and why."""
        return self._request("failsafe", action, reason)

    def datalink_lost(self) -> None:
        """The GCS link went silent: apply NAV_DLL_ACT once per flight."""
        self._request("datalink_lost")

    def reposition(self, lat_deg: float, lon_deg: float, alt_m: float, yaw_deg: float, speed_m_s: float) -> int:
        """DO_REPOSITION (goto): fly there and hold (HOLD mode, as PX4). NaN lat/lon: here; NaN
        altitude (m above home): the current one; NaN yaw: kept; speed <= 0 or NaN: MPC_XY_CRUISE."""
        return self._request("reposition", lat_deg, lon_deg, alt_m, yaw_deg, speed_m_s)

    def orbit(self, radius_m: float, speed_m_s: float, yaw_behaviour: float, turns: float,
              lat_deg: float, lon_deg: float, alt_m: float) -> int:
        """DO_ORBIT round (lat, lon) at alt_m above home (NaN: where the vehicle is); radius > 0 clockwise;
        turns 0 or NaN: until told otherwise."""
        return self._request("orbit", radius_m, speed_m_s, yaw_behaviour, turns, lat_deg, lon_deg, alt_m)

    def offboard_setpoint(self, setpoint: OffboardSetpoint) -> None:
        """A setpoint from the stream (the link has checked its fields): kept if within the limits."""
        self._request("setpoint", setpoint)

    def set_mode(self, main: int, sub: int) -> int:
        if not mode_supported(main, sub):
            self._say("warning", f"Mode {main}.{sub} is not supported (AUTO and OFFBOARD modes only)")
            return DENIED
        if main == MAIN_OFFBOARD:
            if self.main_mode == MAIN_OFFBOARD and (self.flying or not self.armed):
                return ACCEPTED
            return self._request("mode OFFBOARD")
        if (main, sub) == (self.main_mode, self.sub_mode) and (self.flying or not self.armed):
            return ACCEPTED  # already in it: clients resend a mode change until they see it
        return self._request(MODE_EVENTS[sub])

    def _request(self, event: str, *args) -> int:
        row = next(r for r in _ROWS[event] if SOURCES[r.source](self))
        for guard in row.guards:
            refusal = guard.refusal(self, *args)
            if refusal is not None:
                if refusal:
                    self._say("warning", refusal)
                return guard.result
        return row.then if isinstance(row.then, int) else row.then(self, *args)

    # -- what the transitions do (TRANSITIONS' `then`; guards have passed) ----------------------
    def _arm(self) -> int:
        self.armed = True
        self._say("info", "Armed")
        if self.main_mode == MAIN_OFFBOARD:
            return self._request("mode OFFBOARD")
        if self.sub_mode == AUTO_MISSION:
            return self.start_mission()
        if self.sub_mode == AUTO_TAKEOFF:
            return self.takeoff(math.nan)
        return ACCEPTED

    def _disarm(self, _force: bool) -> int:  # the guard has read `force`
        self.armed = False
        self.plan = None
        self.state = "landed" if self.state in ("land", "landed") else "idle"
        self.main_mode = MAIN_AUTO
        self.sub_mode = AUTO_READY if self.sub_mode != AUTO_MISSION else AUTO_MISSION
        self._say("info", "Disarmed")
        return ACCEPTED

    def _select(self, sub_mode: int, main_mode: int = MAIN_AUTO) -> int:
        """On the ground: the mode to fly once armed."""
        self.main_mode, self.sub_mode = main_mode, sub_mode
        return ACCEPTED

    def _fly_offboard(self) -> int:
        if not self.armed:
            return self._select(self.sub_mode, MAIN_OFFBOARD)
        self._fly(self._offboard_plan(self.offboard), self.sub_mode, "offboard", MAIN_OFFBOARD)
        self._say("info", "Offboard control")
        return ACCEPTED

    def _offboard_plan(self, setpoint: OffboardSetpoint) -> navigator.OffboardPlan:
        # Continue from the reference being flown, so that a velocity stream integrates smoothly.
        v, config = self.vehicle, self.nav_config
        if self.plan is not None and self.flying:
            r = self.plan.reference(max(self.t, setpoint.t))
            return navigator.OffboardPlan(setpoint, r.position, r.velocity, r.yaw, config)
        return navigator.OffboardPlan(setpoint, v.position, v.velocity, yaw_of(np.array(v.quaternion)), config)

    def _take_setpoint(self, setpoint: OffboardSetpoint) -> int:
        self.offboard = setpoint
        if self.state == "offboard":
            self.plan = self._offboard_plan(setpoint)
        return ACCEPTED

    def _offboard_lost(self) -> int:
        action = OFFBOARD_ACTIONS[int(self.params["COM_OBL_RC_ACT"])]
        self._say("warning", f"Offboard setpoints lost: failsafe {action.upper()}")
        return {"rtl": self.return_to_launch, "land": self.land}.get(action, self.hold)()

    def _fly_reposition(self, lat_deg, lon_deg, alt_m, yaw_deg, speed_m_s) -> int:
        x, y = _e7(lat_deg), _e7(lon_deg)
        item = m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, param4=yaw_deg, x=x, y=y,
                             z=alt_m if math.isfinite(alt_m) else self.vehicle.position[2])
        config = self.nav_config
        if math.isfinite(speed_m_s) and speed_m_s > 0:
            config = dataclasses.replace(config, cruise_speed_m_s=min(speed_m_s, config.max_xy_speed_m_s))
        v = self.vehicle
        plan = Plan.from_mission([item], self.projection, self.projection.alt_m, v.position,
                                 yaw_of(np.array(v.quaternion)), self.t, config)
        self._fly(plan, AUTO_LOITER, "hold")
        return ACCEPTED

    def _fly_orbit(self, radius_m, speed_m_s, yaw_behaviour, turns, lat_deg, lon_deg, alt_m) -> int:
        v, config = self.vehicle, self.nav_config
        radius = radius_m if math.isfinite(radius_m) and radius_m != 0 else ORBIT_DEFAULT_RADIUS_M
        speed = abs(speed_m_s) if math.isfinite(speed_m_s) and speed_m_s != 0 else ORBIT_DEFAULT_SPEED_M_S
        here = math.isfinite(lat_deg) and math.isfinite(lon_deg)
        if here:
            east, north, _ = self.projection.to_enu(lat_deg, lon_deg, self.projection.alt_m)
        elif self.state == "orbit":
            east, north = self.plan.center[:2]  # PX4: an orbit without a centre keeps the current one
        else:
            east, north = v.position[:2]
        up = alt_m if math.isfinite(alt_m) else v.position[2]
        behaviour = int(yaw_behaviour) if math.isfinite(yaw_behaviour) else navigator.ORBIT_YAW_FRONT_TO_CENTER
        laps = turns if math.isfinite(turns) and turns > 0 else math.inf
        plan = navigator.OrbitPlan((east, north, up), radius, speed, behaviour, laps, v.position,
                                   yaw_of(np.array(v.quaternion)), self.t, config)
        self._fly(plan, self.sub_mode, "orbit", MAIN_POSCTL)
        self._say("info", f"Orbit: radius {abs(radius):.1f} m at {speed:.1f} m/s")
        return ACCEPTED

    def _fly_takeoff(self, altitude_m: float) -> int:
        alt = altitude_m if math.isfinite(altitude_m) and altitude_m > 0 else self.nav_config.takeoff_altitude_m
        item = m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=alt)
        self._fly(Plan.from_mission([item], *self._plan_args()), AUTO_TAKEOFF, "takeoff")
        return ACCEPTED

    def _fly_land(self) -> int:
        item = m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND)
        self._fly(Plan.from_mission([item], *self._plan_args()), AUTO_LAND, "land")
        return ACCEPTED

    def _fly_rtl(self) -> int:
        items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_RETURN_TO_LAUNCH)]
        *args, config = self._plan_args()
        rally = self._nearest_rally()
        if rally is not None:  # climb to RTL_RETURN_ALT, fly there and land (MIS_DIST_1WP is for missions)
            config = dataclasses.replace(config, first_wp_max_dist_m=0.0)
            alt = max(self.vehicle.position[2], self.nav_config.rtl_altitude_m)
            items = [m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, z=alt),
                     m.MissionItem(1, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_WAYPOINT, x=rally.x, y=rally.y, z=alt),
                     m.MissionItem(2, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND, x=rally.x, y=rally.y)]
            self._say("info", f"Return to rally point {rally.seq}")
        self._fly(Plan.from_mission(items, *args, config), AUTO_RTL, "land")
        return ACCEPTED

    def _nearest_rally(self) -> m.MissionItem | None:
        """The rally point nearer than home, if any (horizontally)."""
        here = np.array(self.vehicle.position[:2])
        best, best_d = None, float(np.linalg.norm(here))
        for item, point in zip(self.rally, geofence.rally_points(self.rally, self.projection)):
            d = float(np.linalg.norm(point[:2] - here))
            if d < best_d:
                best, best_d = item, d
        return best

    def _fly_failsafe(self, action: str, reason: str) -> int:
        rank, plan = self._failsafe_plan or (0, None)
        if action == "warn":
            self._say("warning", reason)
            return ACCEPTED
        stronger_in_force = plan is not None and plan is self.plan and rank >= FAILSAFE_RANK[action]
        landing = self.state == "land" and (action == "rtl" or self.sub_mode == AUTO_LAND)
        if stronger_in_force or landing:
            self._say("warning", f"{reason}: {self.mode_name} kept")
            return ACCEPTED
        self._say("warning", f"{reason}: failsafe {action.upper()}")
        if action == "terminate":
            return self.disarm(force=True)
        result = {"hold": self.hold, "rtl": self.return_to_launch, "land": self.land}[action]()
        self._failsafe_plan = (FAILSAFE_RANK[action], self.plan)
        return result

    def _fly_hold(self) -> int:
        v = self.vehicle
        self._fly(Plan([], {}, self.t, v.position, yaw_of(np.array(v.quaternion))), AUTO_LOITER, "hold")
        return ACCEPTED

    def _fly_mission(self, from_seq: int | None) -> int:
        seq = self.current_seq if from_seq is None else from_seq
        if self.mission_complete and from_seq is None:
            seq = 0
        if not 0 <= seq < len(self.mission):
            seq = 0
        try:
            plan = Plan.from_mission(self.mission, *self._plan_args(), start_seq=seq)
        except m.MissionError as exc:
            self._say("error", f"Mission rejected: {exc}")
            return FAILED
        if seq == 0:
            self.reached.clear()
            self.missed.clear()
            self._reached_set.clear()
            self.reached_epoch += 1
        self.mission_complete = False
        self._next_visit = 0
        self._inside_since.clear()
        self._fly(plan, AUTO_MISSION, "mission")
        verb = "started" if seq == 0 else f"resumed at item {seq}"
        self._say("info", f"Mission {verb}: {len(self.mission)} items, {plan.end_time - plan.start_time:.1f} s")
        return ACCEPTED

    def _set_current(self, seq: int) -> int:
        self.current_seq = seq
        self.mission_complete = False
        if self.state == "mission":
            return self.start_mission(seq)
        return ACCEPTED

    def _change_speed(self, speed_m_s: float) -> int:
        self.speed_override = float(speed_m_s)
        if self.state == "mission":
            return self.start_mission(self.mission_seq())
        return ACCEPTED

    def _failsafe(self) -> int:
        self._failsafe_done = True
        action = self._datalink_action()
        self._say("warning", f"Data link lost: failsafe {action.upper()}")
        return {"hold": self.hold, "rtl": self.return_to_launch, "land": self.land}[action]()

    def _plan_done(self) -> int:
        finished = self.state == "mission"
        if finished:  # what the timed plan did not reach by its end was missed
            for k in range(self._next_visit, len(self.plan.visits)):
                self._miss(k)
        self.hold()
        if finished:
            self._mission_done()
        self._say("info", "Plan complete: holding position")
        return ACCEPTED

    def _landed(self) -> int:
        if self.state == "mission" and self.mission:
            self._mark_reached(len(self.plan.visits) - 1)
            self._mission_done()
        self.state = "landed"
        self.plan = None
        self.armed = False
        self._failsafe_done = False
        self._say("info", "Landed: disarmed")
        return ACCEPTED

    def _datalink_action(self) -> str:
        return DATALINK_ACTIONS[int(self.params["NAV_DLL_ACT"])]

    # -- every tick -----------------------------------------------------------------------------
    def update(self, t: float, vehicle: VehicleState, landed: bool = False) -> None:
        """`landed`: the land detector's verdict (land_detector.py), touchdown while landing."""
        self.t, self.vehicle = t, vehicle
        if not self.flying or self.plan is None:
            return
        if self.state == "mission":
            self._check_reached(t, vehicle)
        if self.state == "offboard" and t - self.offboard.t > self.params["COM_OF_LOSS_T"]:
            self._request("offboard_lost")
            return
        if self.t >= self.plan.end_time and self.state in ("takeoff", "mission", "orbit") and self.phase() != "land":
            self._request("plan_done")
            return
        # The detector's ground contact, and an estimate near the ground: one alone has disarmed in the
        # air (the estimate with an instantaneous accelerometer; the detector with a standard receiver).
        if self.phase() == "land" and landed and vehicle.position[2] < TOUCHDOWN_ESTIMATE_MAX_M:
            self._request("touchdown")

    def drain_notices(self) -> list[Notice]:
        out, self.notices = self.notices, []
        return out

    # -- internals ------------------------------------------------------------------------------
    def _plan_args(self):
        v = self.vehicle
        return (self.projection, self.projection.alt_m, v.position,
                yaw_of(np.array(v.quaternion)), self.t, self.nav_config)

    def _fly(self, plan: Plan, sub_mode: int, state: str, main_mode: int = MAIN_AUTO) -> None:
        if self.state == "mission" and state != "mission":
            self.current_seq = self.mission_seq()  # leaving the mission keeps its place
        self.plan, self.main_mode, self.sub_mode, self.state = plan, main_mode, sub_mode, state

    def _check_reached(self, t: float, vehicle: VehicleState) -> None:
        """An item is reached once the vehicle has been within its acceptance radius for its hold time
        (0 for most); one still not reached REACH_GRACE_S after the plan moved on to the next is
        missed, reported and skipped (the plan is timed: it does not wait for the vehicle as PX4 does)."""
        visits = self.plan.visits
        k = self._next_visit
        while k < len(visits):
            seq, t_item = visits[k]  # the plan's time of the item: the end of its hold
            item = self.mission[seq]
            hold = float(item.param1) if item.command in (m.NAV_WAYPOINT, m.NAV_LOITER_TIME) and item.param1 > 0 else 0.0
            if t < t_item - hold or item.command in (m.NAV_LAND, m.NAV_RETURN_TO_LAUNCH):
                return  # not yet due; a landing is reached on touchdown
            if item.command not in m.NAV_COMMANDS:
                inside = True
            else:
                radius = item.param2 if item.command == m.NAV_WAYPOINT and item.param2 > 0 else self.params["NAV_ACC_RAD"]
                inside = np.linalg.norm(np.array(vehicle.position)
                                        - np.array(self.plan.reference(t_item).position)) <= radius
            since = self._inside_since.setdefault(k, t) if inside else self._inside_since.pop(k, None)
            if inside and t - since >= hold - 1e-9:
                self._mark_reached(k)  # and any earlier one still open is missed
                k = self._next_visit
                continue
            next_t = visits[k + 1][1] if k + 1 < len(visits) else self.plan.end_time
            if k == self._next_visit and t > max(next_t, t_item) + REACH_GRACE_S:
                self._miss(k)
            k += 1  # a later item may be reached while this one is still open

    def _mark_reached(self, visit: int) -> None:
        """Visit `visit` reached; any earlier one not yet reached was missed. A DO_JUMP loop reports
        an item once per pass, as PX4 does."""
        for k in range(self._next_visit, min(visit, len(self.plan.visits))):
            self._miss(k)
        seq = self.plan.visits[visit][0]
        self._reached_set.add(seq)
        self.reached.append(seq)
        self._forget_until(visit)

    def _miss(self, visit: int) -> None:
        seq = self.plan.visits[visit][0]
        self.missed.append(seq)
        self._say("warning", f"Mission item {seq} missed: not within its acceptance radius in time")
        self._forget_until(visit)

    def _forget_until(self, visit: int) -> None:
        self._next_visit = visit + 1
        self._inside_since = {k: since for k, since in self._inside_since.items() if k > visit}

    def _mission_done(self) -> None:
        self.mission_complete = True
        self.current_seq = 0
        self.speed_override = None

    def _say(self, level: str, text: str) -> None:
        self.notices.append(Notice(level, text))


# -- the transition table -----------------------------------------------------------------------

@dataclass(frozen=True)
class Guard:
    """A condition of a transition: refusal(commander, *args) is None when it holds, else the
    STATUSTEXT that says why not ("" refuses silently); the request is then answered `result`."""

    refusal: Callable[..., str | None]
    result: int = DENIED


def need(ok: Callable[..., bool], text: str | Callable[..., str] = "") -> Guard:
    """A Guard from a predicate ok(commander, *args) and the text (or text(commander, *args)) of a refusal."""
    return Guard(lambda c, *a: None if ok(c, *a) else (text(c, *a) if callable(text) else text))


def _prearm_refusal(c: Commander) -> str | None:
    reason = c.arm_check()
    return f"Arming denied: {reason}" if reason else None


def _speed_refusal(c: Commander, speed_m_s: float) -> str | None:
    try:
        c.params.check("MPC_XY_CRUISE", speed_m_s)
    except ValueError as exc:
        return f"Speed change denied: {exc}"
    return None


def _e7(deg: float) -> int:
    return int(round(deg * 1e7)) if math.isfinite(deg) else 0  # 0, 0: "here" (navigator.py)


def _offboard_fresh(c: Commander) -> bool:
    return c.offboard is not None and c.t - c.offboard.t <= OFFBOARD_STREAM_S


def _setpoint_refusal(c: Commander, sp: OffboardSetpoint) -> str | None:
    """MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_*, and the geofence, for an offboard setpoint; a stream of bad
    setpoints is told once a second (by sim time), not at its rate."""
    vx, vy, vz = (0.0 if not math.isfinite(v) else v for v in sp.velocity)
    cfg = c.nav_config
    if math.hypot(vx, vy) > cfg.max_xy_speed_m_s + 1e-6:
        text = f"Offboard setpoint refused: {math.hypot(vx, vy):.1f} m/s > MPC_XY_VEL_MAX"
    elif vz > cfg.max_up_m_s + 1e-6 or -vz > cfg.max_down_m_s + 1e-6:
        text = f"Offboard setpoint refused: climb {vz:.1f} m/s beyond MPC_Z_VEL_MAX_UP/DN"
    elif all(math.isfinite(v) for v in sp.position):
        text = _fence_refusal(c, sp.position, "Offboard setpoint")
    else:
        text = None
    if text is None:
        return None
    said, at = c._last_refusal
    if said == text and sp.t - at < 1.0:
        return ""
    c._last_refusal = (text, sp.t)
    return text


def _fence_refusal(c: Commander, position, what: str) -> str | None:
    """GF_MAX_HOR_DIST / GF_MAX_VER_DIST (0: no limit), from home."""
    horizontal, vertical = c.params["GF_MAX_HOR_DIST"], c.params["GF_MAX_VER_DIST"]
    if horizontal > 0 and math.hypot(position[0], position[1]) > horizontal:
        return f"{what} refused: beyond GF_MAX_HOR_DIST {horizontal:g} m"
    if vertical > 0 and position[2] > vertical:
        return f"{what} refused: above GF_MAX_VER_DIST {vertical:g} m"
    if position[2] < 0.0:
        return f"{what} refused: below home"
    return None


def _reposition_refusal(c: Commander, lat, lon, alt, yaw, speed) -> str | None:
    if math.isfinite(lat) != math.isfinite(lon) or (math.isfinite(lat)
                                                     and not (-90 <= lat <= 90 and -180 <= lon <= 180)):
        return "Reposition refused: bad latitude/longitude"
    east, north = c.vehicle.position[:2]
    if math.isfinite(lat):
        east, north, _ = c.projection.to_enu(lat, lon, c.projection.alt_m)
    return _fence_refusal(c, (east, north, alt if math.isfinite(alt) else c.vehicle.position[2]), "Reposition")


def _orbit_refusal(c: Commander, radius, speed, behaviour, turns, lat, lon, alt) -> str | None:
    if math.isfinite(radius) and radius != 0 and not ORBIT_MIN_RADIUS_M <= abs(radius) <= ORBIT_MAX_RADIUS_M:
        return f"Orbit refused: radius {abs(radius):g} m outside {ORBIT_MIN_RADIUS_M:g}..{ORBIT_MAX_RADIUS_M:g} m"
    if math.isfinite(speed) and abs(speed) > c.nav_config.max_xy_speed_m_s:
        return f"Orbit refused: {abs(speed):g} m/s > MPC_XY_VEL_MAX"
    if math.isfinite(behaviour) and behaviour not in range(5):
        return f"Orbit refused: yaw behaviour {behaviour:g} unknown"
    return _reposition_refusal(c, lat, lon, alt, math.nan, math.nan)


@dataclass(frozen=True)
class Transition:
    event: str
    source: str  # a key of SOURCES: the states this row applies in (the first matching row is taken)
    to: tuple[str, ...]  # flight states an accepted request leads to, besides staying in the one it came from
    guards: tuple[Guard, ...]
    then: Callable[..., int] | int  # does it (commander, *args) -> MAV_RESULT, or the result of a no-op


SOURCES: dict[str, Callable[[Commander], bool]] = {
    "any": lambda c: True,
    "armed": lambda c: c.armed,
    "disarmed": lambda c: not c.armed,
    "flying": lambda c: c.flying,
    "grounded": lambda c: not c.flying,
}
T = Transition
TRANSITIONS: tuple[Transition, ...] = (
    # event, from, to, guards (in order), then
    T("arm", "armed", (), (), ACCEPTED),
    T("arm", "disarmed", ("mission", "takeoff"),  # flies at once if MISSION or TAKEOFF is selected
      (need(lambda c: c.vehicle is not None, "Arming denied: no state estimate yet"),
       Guard(_prearm_refusal),
       need(lambda c: c.vehicle.position[2] <= ARM_MAX_HEIGHT_M, "Arming denied: not on the ground")),
      Commander._arm),
    T("disarm", "disarmed", (), (), ACCEPTED),
    T("disarm", "armed", ("idle", "landed"),
      (need(lambda c, force: force or not c.flying, "Disarming denied: in flight (use force)"),),
      Commander._disarm),
    T("takeoff", "any", ("takeoff",), (need(lambda c, alt: c.armed, "Takeoff denied: disarmed"),),
      Commander._fly_takeoff),
    T("land", "grounded", (), (), ACCEPTED),
    T("land", "flying", ("land",), (), Commander._fly_land),
    T("rtl", "grounded", (), (), DENIED),
    T("rtl", "flying", ("land",), (), Commander._fly_rtl),
    T("hold", "grounded", (), (), lambda c: c._select(AUTO_LOITER)),
    T("hold", "flying", ("hold",), (), Commander._fly_hold),
    T("mission", "any", ("mission",),  # FAILED if the navigator cannot plan it
      (need(lambda c, seq: bool(c.mission), "Mission start denied: no mission uploaded"),
       need(lambda c, seq: c.armed, "Mission start denied: disarmed"),
       need(lambda c, seq: c.state != "land", "Mission start denied: landing")),
      Commander._fly_mission),
    T("set_current", "any", (),  # a mission in flight is re-planned from there
      (need(lambda c, seq: 0 <= seq < len(c.mission),
            lambda c, seq: f"Mission item {seq} does not exist (0..{len(c.mission) - 1})"),),
      Commander._set_current),
    T("change_speed", "any", (), (need(lambda c, v: math.isfinite(v) and v > 0), Guard(_speed_refusal)),
      Commander._change_speed),
    T("failsafe", "grounded", (), (), lambda c, action, reason: c._fly_failsafe("warn", reason)),
    T("failsafe", "flying", ("hold", "land", "idle"), (), Commander._fly_failsafe),
    T("datalink_lost", "grounded", (), (), DENIED),
    T("datalink_lost", "flying", ("hold", "land"),  # NAV_DLL_ACT, once per flight
      (need(lambda c: c._datalink_action() != "none"),
       need(lambda c: not c._failsafe_done),
       need(lambda c: c.state != "land")),
      Commander._failsafe),
    # offboard, goto and orbit (gcs.py turns the messages and commands into these)
    T("setpoint", "any", (), (Guard(_setpoint_refusal),), Commander._take_setpoint),
    T("mode OFFBOARD", "any", ("offboard",),
      (need(lambda c: _offboard_fresh(c), "Offboard denied: no setpoint stream (>= 2 Hz)"),
       need(lambda c: c.state != "land", "Offboard denied: landing")),
      Commander._fly_offboard),
    T("offboard_lost", "grounded", (), (), DENIED),
    T("offboard_lost", "flying", ("hold", "land"), (), Commander._offboard_lost),
    T("reposition", "grounded", (), (need(lambda c, *a: False, "Reposition denied: not flying"),), DENIED),
    T("reposition", "flying", ("hold",), (need(lambda c, *a: c.state != "land", "Reposition denied: landing"),
                                          Guard(_reposition_refusal)), Commander._fly_reposition),
    T("orbit", "grounded", (), (need(lambda c, *a: False, "Orbit denied: not flying"),), DENIED),
    T("orbit", "flying", ("orbit",), (need(lambda c, *a: c.state != "land", "Orbit denied: landing"),
                                      Guard(_orbit_refusal)), Commander._fly_orbit),
    # the vehicle's own events (update)
    T("plan_done", "flying", ("hold",), (), Commander._plan_done),  # a takeoff, mission or orbit ended in the air
    T("touchdown", "flying", ("landed",), (), Commander._landed),
    # mode changes (set_mode) other than HOLD, LAND, RTL, once the mode is supported and not the current one
    T("mode MISSION", "disarmed", (), (need(lambda c: bool(c.mission), "Mission mode denied: no mission uploaded"),),
      lambda c: c._select(AUTO_MISSION)),
    T("mode MISSION", "armed", ("mission",), (), lambda c: c.start_mission()),
    T("mode TAKEOFF", "disarmed", (), (), lambda c: c._select(AUTO_TAKEOFF)),
    T("mode TAKEOFF", "armed", ("takeoff",), (), lambda c: c.takeoff(math.nan)),
    T("mode READY", "any", (), (), lambda c: c._select(AUTO_READY)),
)
del T
_ROWS = {event: tuple(r for r in TRANSITIONS if r.event == event) for event in {r.event for r in TRANSITIONS}}
# What selecting each AUTO sub mode asks for: in the air HOLD, LAND and RTL are the commands of the same name.
MODE_EVENTS = {AUTO_READY: "mode READY", AUTO_TAKEOFF: "mode TAKEOFF", AUTO_LOITER: "hold",
               AUTO_MISSION: "mode MISSION", AUTO_RTL: "rtl", AUTO_LAND: "land"}
