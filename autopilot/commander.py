"""Arming, flight modes and the flight state machine, as PX4's commander sees them (no I/O).

Modes are PX4's (main mode, AUTO sub mode) so ground stations show and set them as they would on
PX4. The flight state follows the vehicle:

    idle --arm+takeoff/mission--> takeoff/mission --land item/LAND--> land --touchdown--> landed
    (disarms automatically)                     +--plan ends without landing--> hold

Each transition that flies builds a new time-parameterised Plan (navigator.py) from the stored
mission or from the command; the controller only ever follows `commander.plan`.

The mission has a current item (PX4's): it advances as items are reached, HOLD pauses the mission
and keeps it, MISSION resumes from it (from the current position), DO_SET_MISSION_CURRENT moves it,
and it returns to 0 once the mission has been flown to the end. Navigation settings come from the
parameter store (autopilot/params.py) each time a plan is built, so a PARAM_SET acts on the next
plan. Failsafe: a lost GCS data link in flight triggers NAV_DLL_ACT (none by default, as PX4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot import mission as m
from autopilot.geometry import LocalProjection, yaw_of
from autopilot.msgs import VehicleState
from autopilot.navigator import TRAJECTORIES, NavigatorConfig, Plan
from autopilot.params import ParamStore

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

# PX4 custom modes: main mode in bits 16-23, AUTO sub mode in bits 24-31.
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO = 1, 2, 3, 4
AUTO_READY, AUTO_TAKEOFF, AUTO_LOITER, AUTO_MISSION, AUTO_RTL, AUTO_LAND = 1, 2, 3, 4, 5, 6
MODE_NAMES = {AUTO_READY: "READY", AUTO_TAKEOFF: "TAKEOFF", AUTO_LOITER: "HOLD", AUTO_MISSION: "MISSION",
              AUTO_RTL: "RTL", AUTO_LAND: "LAND"}

FLYING_STATES = ("takeoff", "mission", "hold", "land")
TOUCHDOWN_HEIGHT_M = 0.05
TOUCHDOWN_SPEED_M_S = 0.2
TOUCHDOWN_TIME_S = 0.5
DATALINK_ACTIONS = {1: "hold", 2: "rtl", 3: "land"}  # NAV_DLL_ACT


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def split_custom_mode(mode: int) -> tuple[int, int]:
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


@dataclass
class Notice:
    """Something the commander wants said: an event for the log and a STATUSTEXT for the GCS."""

    level: str
    text: str


class Commander:
    def __init__(self, projection: LocalProjection, params: ParamStore | None = None):
        self.projection = projection
        self.params = params if params is not None else ParamStore()
        self.armed = False
        self.sub_mode = AUTO_READY
        self.state = "idle"
        self.plan: Plan | None = None
        self.mission: list[m.MissionItem] = []
        self.reached: list[int] = []  # seqs reached, in order, for MISSION_ITEM_REACHED
        self.reached_epoch = 0  # +1 each time `reached` is cleared (a mission restarts from item 0)
        self._reached_set: set[int] = set()
        self._touchdown_since: float | None = None
        self.notices: list[Notice] = []
        self.t = 0.0
        self.vehicle: VehicleState | None = None
        self.current_seq = 0  # the mission's current item while not flying it
        self.mission_complete = False  # flown to its end since it was started
        self.speed_override: float | None = None  # DO_CHANGE_SPEED command, until the next mission start
        self._next_visit = 0  # index into plan.visits of the next item to be reached
        self._failsafe_done = False
        self.arm_check = lambda: None  # other modules' pre-arm checks (the estimator's): a reason or None

    # -- queries --------------------------------------------------------------------------------
    @property
    def nav_config(self) -> NavigatorConfig:
        p = self.params
        cruise = self.speed_override if self.speed_override is not None else p["MPC_XY_CRUISE"]
        return NavigatorConfig(takeoff_altitude_m=p["MIS_TAKEOFF_ALT"], climb_speed_m_s=p["MPC_Z_VEL_MAX_UP"],
                               land_speed_m_s=p["MPC_LAND_SPEED"], cruise_speed_m_s=cruise,
                               trajectory=TRAJECTORIES[int(p["QP_TRAJ_TYPE"])],
                               max_accel_m_s2=p["MPC_ACC_HOR"], acceptance_radius_m=p["NAV_ACC_RAD"])

    @property
    def custom_mode(self) -> int:
        return custom_mode(MAIN_AUTO, self.sub_mode)

    @property
    def flying(self) -> bool:
        return self.state in FLYING_STATES

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.sub_mode, str(self.sub_mode))

    def mission_seq(self) -> int:
        if self.plan is not None and self.state == "mission":
            return max(0, self.plan.current_seq(self.t))
        return self.current_seq if self.current_seq < len(self.mission) else 0

    def phase(self) -> str:
        """/mission/current state: idle, takeoff, mission, hold, land, landed."""
        if self.state == "mission" and self.plan is not None:
            return self.plan.phase(self.t)
        return self.state

    # -- commands (each returns a MAV_RESULT) ---------------------------------------------------
    def set_mission(self, items: list[m.MissionItem]) -> None:
        self.mission = list(items)
        self.reached.clear()
        self._reached_set.clear()
        self.reached_epoch += 1
        self.current_seq = 0
        self.mission_complete = False
        if self.state == "mission":  # the mission being flown is gone: stop where we are
            self.hold()

    def arm(self) -> int:
        if self.armed:
            return ACCEPTED
        if self.vehicle is None:
            self._say("warning", "Arming denied: no state estimate yet")
            return DENIED
        reason = self.arm_check()
        if reason:
            self._say("warning", f"Arming denied: {reason}")
            return DENIED
        if self.vehicle.position[2] > 0.3:
            self._say("warning", "Arming denied: not on the ground")
            return DENIED
        self.armed = True
        self._say("info", "Armed")
        if self.sub_mode == AUTO_MISSION:
            return self.start_mission()
        if self.sub_mode == AUTO_TAKEOFF:
            return self.takeoff(math.nan)
        return ACCEPTED

    def disarm(self, force: bool = False) -> int:
        if not self.armed:
            return ACCEPTED
        if self.flying and not force:
            self._say("warning", "Disarming denied: in flight (use force)")
            return DENIED
        self.armed = False
        self.plan = None
        self.state = "landed" if self.state in ("land", "landed") else "idle"
        self.sub_mode = AUTO_READY if self.sub_mode != AUTO_MISSION else AUTO_MISSION
        self._say("info", "Disarmed")
        return ACCEPTED

    def takeoff(self, altitude_m: float) -> int:
        if not self.armed:
            self._say("warning", "Takeoff denied: disarmed")
            return DENIED
        alt = altitude_m if math.isfinite(altitude_m) and altitude_m > 0 else self.nav_config.takeoff_altitude_m
        item = m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_TAKEOFF, z=alt)
        self._fly(Plan.from_mission([item], *self._plan_args()), AUTO_TAKEOFF, "takeoff")
        return ACCEPTED

    def land(self) -> int:
        if not self.flying:
            return ACCEPTED if self.state in ("idle", "landed") else DENIED
        item = m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_LAND)
        self._fly(Plan.from_mission([item], *self._plan_args()), AUTO_LAND, "land")
        return ACCEPTED

    def return_to_launch(self) -> int:
        if not self.flying:
            return DENIED
        item = m.MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT_INT, m.NAV_RETURN_TO_LAUNCH)
        self._fly(Plan.from_mission([item], *self._plan_args()), AUTO_RTL, "land")
        return ACCEPTED

    def hold(self) -> int:
        if not self.flying:
            self.sub_mode = AUTO_LOITER
            return ACCEPTED
        v = self.vehicle
        self._fly(Plan([], {}, self.t, v.position, yaw_of(np.array(v.quaternion))), AUTO_LOITER, "hold")
        return ACCEPTED

    def start_mission(self, from_seq: int | None = None) -> int:
        """Fly the mission from `from_seq` (default: the current item; 0 after a completed mission)."""
        if not self.mission:
            self._say("warning", "Mission start denied: no mission uploaded")
            return DENIED
        if not self.armed:
            self._say("warning", "Mission start denied: disarmed")
            return DENIED
        if self.state == "land":
            self._say("warning", "Mission start denied: landing")
            return DENIED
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
            self._reached_set.clear()
            self.reached_epoch += 1
        self.mission_complete = False
        self._next_visit = 0
        self._fly(plan, AUTO_MISSION, "mission")
        verb = "started" if seq == 0 else f"resumed at item {seq}"
        self._say("info", f"Mission {verb}: {len(self.mission)} items, {plan.end_time - plan.start_time:.1f} s")
        return ACCEPTED

    def set_current(self, seq: int) -> int:
        """DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT: fly to `seq` next (now, if in a mission)."""
        if not 0 <= seq < len(self.mission):
            self._say("warning", f"Mission item {seq} does not exist (0..{len(self.mission) - 1})")
            return DENIED
        self.current_seq = seq
        self.mission_complete = False
        if self.state == "mission":
            return self.start_mission(seq)
        return ACCEPTED

    def change_speed(self, speed_m_s: float) -> int:
        """DO_CHANGE_SPEED as a command: the cruise speed from now on (a mission in flight is re-planned)."""
        if not (math.isfinite(speed_m_s) and speed_m_s > 0):
            return DENIED
        try:
            self.params.check("MPC_XY_CRUISE", speed_m_s)
        except ValueError as exc:
            self._say("warning", f"Speed change denied: {exc}")
            return DENIED
        self.speed_override = float(speed_m_s)
        if self.state == "mission":
            return self.start_mission(self.mission_seq())
        return ACCEPTED

    def datalink_lost(self) -> None:
        """The GCS link went silent: apply NAV_DLL_ACT once per flight."""
        action = DATALINK_ACTIONS.get(int(self.params["NAV_DLL_ACT"]))
        if action is None or not self.flying or self._failsafe_done or self.state == "land":
            return
        self._failsafe_done = True
        self._say("warning", f"Data link lost: failsafe {action.upper()}")
        {"hold": self.hold, "rtl": self.return_to_launch, "land": self.land}[action]()

    def set_mode(self, main: int, sub: int) -> int:
        if main != MAIN_AUTO or sub not in MODE_NAMES:
            self._say("warning", f"Mode {main}.{sub} is not supported (AUTO modes only)")
            return DENIED
        if sub == self.sub_mode and (self.flying or not self.armed):
            return ACCEPTED
        if sub == AUTO_MISSION:
            if self.armed:
                return self.start_mission()
            if not self.mission:
                self._say("warning", "Mission mode denied: no mission uploaded")
                return DENIED
            self.sub_mode = AUTO_MISSION
            return ACCEPTED
        if sub == AUTO_LOITER:
            return self.hold()
        if sub == AUTO_LAND:
            return self.land()
        if sub == AUTO_RTL:
            return self.return_to_launch()
        if sub == AUTO_TAKEOFF:
            if self.armed:
                return self.takeoff(math.nan)
            self.sub_mode = AUTO_TAKEOFF
            return ACCEPTED
        self.sub_mode = sub
        return ACCEPTED

    # -- every tick -----------------------------------------------------------------------------
    def update(self, t: float, vehicle: VehicleState) -> None:
        self.t, self.vehicle = t, vehicle
        if not self.flying or self.plan is None:
            return
        if self.state == "mission":
            self._check_reached(t, vehicle)
        if self.t >= self.plan.end_time and self.state in ("takeoff", "mission") and self.phase() != "land":
            finished = self.state == "mission"
            if finished:
                self._mark_reached(len(self.plan.visits) - 1)
            self.hold()
            if finished:
                self._mission_done()
            self._say("info", "Plan complete: holding position")
            return
        if self.phase() == "land" and self._touched_down(t, vehicle):
            if self.state == "mission" and self.mission:
                self._mark_reached(len(self.plan.visits) - 1)
                self._mission_done()
            self.state = "landed"
            self.plan = None
            self.armed = False
            self._failsafe_done = False
            self._say("info", "Landed: disarmed")

    def drain_notices(self) -> list[Notice]:
        out, self.notices = self.notices, []
        return out

    # -- internals ------------------------------------------------------------------------------
    def _plan_args(self):
        v = self.vehicle
        return (self.projection, self.projection.alt_m, v.position,
                yaw_of(np.array(v.quaternion)), self.t, self.nav_config)

    def _fly(self, plan: Plan, sub_mode: int, state: str) -> None:
        if self.state == "mission" and state != "mission":
            self.current_seq = self.mission_seq()  # leaving the mission keeps its place
        self.plan, self.sub_mode, self.state = plan, sub_mode, state
        self._touchdown_since = None

    def _check_reached(self, t: float, vehicle: VehicleState) -> None:
        p = np.array(vehicle.position)
        visits = self.plan.visits
        default_radius = self.params["NAV_ACC_RAD"]
        for k in range(self._next_visit, len(visits)):
            seq, t_item = visits[k]
            if t < t_item:
                break
            item = self.mission[seq]
            if item.command in (m.NAV_LAND, m.NAV_RETURN_TO_LAUNCH):
                continue  # reached on touchdown
            radius = item.param2 if item.command == m.NAV_WAYPOINT and item.param2 > 0 else default_radius
            target = np.array(self.plan.reference(t_item).position)
            if item.command not in m.NAV_COMMANDS or np.linalg.norm(p - target) <= radius:
                self._mark_reached(k)

    def _mark_reached(self, visit: int) -> None:
        # Visits are reached in order: an earlier one not yet marked is marked first. A DO_JUMP loop
        # reports an item once per pass, as PX4 does.
        visits = self.plan.visits
        for k in range(self._next_visit, min(visit + 1, len(visits))):
            seq = visits[k][0]
            self._reached_set.add(seq)
            self.reached.append(seq)
        self._next_visit = max(self._next_visit, visit + 1)

    def _mission_done(self) -> None:
        self.mission_complete = True
        self.current_seq = 0
        self.speed_override = None

    def _touched_down(self, t: float, vehicle: VehicleState) -> bool:
        low = vehicle.position[2] < TOUCHDOWN_HEIGHT_M
        slow = float(np.linalg.norm(vehicle.velocity)) < TOUCHDOWN_SPEED_M_S
        if not (low and slow):
            self._touchdown_since = None
            return False
        if self._touchdown_since is None:
            self._touchdown_since = t
        return t - self._touchdown_since >= TOUCHDOWN_TIME_S

    def _say(self, level: str, text: str) -> None:
        self.notices.append(Notice(level, text))
