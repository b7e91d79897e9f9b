"""Failsafes as PX4's: what the vehicle's own state asks of the commander (battery, geofence, position
loss, a failed motor). Fed by bus topics; the commander (commander.py: its "failsafe" transition)
consults `check` on every state estimate and acts, says it (STATUSTEXT) and logs it (/events).

- Battery: the remaining charge of the pack (telemetry.battery_state: the flight's energy from
  /power against BAT1_CAPACITY, the figure BATTERY_STATUS reports). At BAT_LOW_THR a warning; at
  BAT_CRIT_THR and BAT_EMERGEN_THR, COM_LOW_BAT_ACT: 0 warn, 1 return, 2 land, 3 return at critical
  and land at emergency. Each level once (the charge only goes down).
- Geofence (geofence.py: the uploaded MISSION_TYPE_FENCE areas, GF_MAX_HOR_DIST, GF_MAX_VER_DIST):
  checked before the breach, on where the vehicle is about to be: the reference horizon
  (/reference/horizon), the NMPC's predicted trajectory (/nmpc/prediction) and the point the vehicle
  would stop at braking at MPC_ACC_HOR (PX4's predictive GF_PREDICT). GF_ACTION: 0 none, 1 warn,
  2 hold, 3 return, 4 terminate, 5 land; once per breach (again after the prediction is clear).
- Position loss: as PX4, the position is invalid once the estimator (/estimator/status) has dead
  reckoned for EKF2_NOAID_TOUT or its horizontal accuracy is worse than COM_POS_FS_EPH; invalid for
  COM_POS_FS_DELAY in flight: land. A short GNSS dropout is flown through on the inertial estimate.
- Before arming (`arm_check`, with the estimator's): a battery at BAT_LOW_THR or below, or a vehicle
  outside the geofence, refuses arming, as PX4's pre-arm checks do.
- Motor failure: a motor whose output (/actuator/command, the ESC) is stopped while the mixer asks it
  to turn (/control/input) for FD_ACT_MOT_TOUT: land (PX4's failure detector with ESC feedback).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20.common import MAV_MISSION_TYPE_FENCE

from autopilot.geofence import Fence
from autopilot.geometry import LocalProjection
from autopilot.mavlink.telemetry import battery_capacity_j, battery_state
from autopilot.param_store import FLOAT, INT, ParamSpec

BATTERY_ACTIONS = ("warn", "rtl", "land", "rtl_then_land")  # COM_LOW_BAT_ACT
FENCE_ACTIONS = ("none", "warn", "hold", "rtl", "terminate", "land")  # GF_ACTION, PX4's values

PARAMS = (
    ParamSpec("BAT1_CAPACITY", 5000.0, 10.0, 100000.0, FLOAT, "mAh", "failsafe",
              "capacity of the pack whose charge BATTERY_STATUS reports and the battery failsafe reads"),
    ParamSpec("BAT_LOW_THR", 0.15, 0.12, 0.5, FLOAT, "", "failsafe", "remaining charge that warns"),
    ParamSpec("BAT_CRIT_THR", 0.07, 0.05, 0.25, FLOAT, "", "failsafe",
              "remaining charge that is critical: COM_LOW_BAT_ACT"),
    ParamSpec("BAT_EMERGEN_THR", 0.05, 0.03, 0.1, FLOAT, "", "failsafe",
              "remaining charge that is an emergency: COM_LOW_BAT_ACT"),
    ParamSpec("COM_LOW_BAT_ACT", 0, 0, len(BATTERY_ACTIONS) - 1, INT, "", "failsafe",
              "battery failsafe: 0 warn, 1 return at critical, 2 land at critical, "
              "3 return at critical and land at emergency", choices=BATTERY_ACTIONS),
    ParamSpec("GF_ACTION", 2, 0, len(FENCE_ACTIONS) - 1, INT, "", "failsafe",
              "action before a predicted geofence breach: 0 none, 1 warn, 2 hold, 3 return, 4 terminate, 5 land",
              choices=FENCE_ACTIONS),
    ParamSpec("COM_POS_FS_DELAY", 1.0, 0.0, 100.0, FLOAT, "s", "failsafe",
              "a position invalid this long in flight is lost: land"),
    ParamSpec("COM_POS_FS_EPH", 5.0, 0.0, 1000.0, FLOAT, "m", "failsafe",
              "horizontal position accuracy (1 sigma) worse than this makes the position invalid"),
    ParamSpec("EKF2_NOAID_TOUT", 5000000, 500000, 10000000, INT, "us", "failsafe",
              "dead reckoning (no position aiding) longer than this makes the position invalid"),
    ParamSpec("FD_ACT_MOT_TOUT", 100.0, 10.0, 10000.0, INT, "ms", "failsafe",
              "a motor stopped this long while asked to turn counts as failed: land"),
)


@dataclass(frozen=True)
class Action:
    """What a failsafe asks: `action` one of warn, hold, rtl, land, terminate; `reason` its cause."""

    action: str
    reason: str


class Failsafe:
    def __init__(self, bus, params, projection: LocalProjection):
        self.bus, self.params, self.projection = bus, params, projection
        self.fence = Fence()
        self._battery_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency: said and acted on once each
        self._breach: str | None = None
        self._fence_tick: float | None = -1.0  # the horizon time the fence was last checked at
        self._reckoning_since: float | None = None  # dead reckoning since
        self._invalid_since: float | None = None  # the position invalid since
        self._position_done = False
        self._stopped_since: dict[int, float] = {}
        self._motor_done = False
        # Inputs already judged, asked again every state estimate (400 Hz) but new at most once a
        # control tick: the same inputs (and parameters) give the same answer, nothing.
        self._battery_judged = None  # the /power message
        self._motors_judged: tuple | None = None  # (/control/input, /actuator/command), no motor stopped
        self._fence_idle: bool | None = None  # nothing to check (GF_ACTION none, or no fence nor limit); None: ask
        params.subscribe(self._on_param)
        bus.subscribe("/mission/uploaded", self._on_uploaded)

    def _on_param(self, _name: str, _value: float) -> None:
        self._battery_judged = None  # its thresholds, its capacity
        self._fence_idle = None  # GF_ACTION, GF_MAX_*

    def _on_uploaded(self, _topic: str, msg) -> None:
        if msg.mission_type == MAV_MISSION_TYPE_FENCE:
            self.fence = Fence(list(msg.items))
            self._fence_idle = None

    # -- every state estimate --
    def check(self, t: float, flying: bool, vehicle) -> list[Action]:
        """What the failsafes ask now (each once per cause); `vehicle` the state estimate."""
        latest = self.bus.latest
        out = self._battery(latest.get("/power"))
        if not flying:
            self._breach, self._position_done, self._fence_tick = None, False, -1.0
            self._reckoning_since = self._invalid_since = None
            self._stopped_since.clear()
            self._motor_done = False
            return out
        out += self._geofence(vehicle, latest.get("/reference/horizon"), latest.get("/nmpc/prediction"))
        out += self._position(t, latest.get("/estimator/status"))
        out += self._motors(t, latest.get("/control/input"), latest.get("/actuator/command"))
        return out

    def arm_check(self) -> str | None:
        """PX4's pre-arm checks of these failsafes: a low battery, a vehicle outside the geofence."""
        power, state = self.bus.latest.get("/power"), self.bus.latest.get("/estimator/state")
        if power is not None and self.remaining(power.energy_j) <= self.params["BAT_LOW_THR"]:
            return f"battery low ({100 * self.remaining(power.energy_j):.0f} % remaining, BAT_LOW_THR)"
        if state is not None and FENCE_ACTIONS[int(self.params["GF_ACTION"])] != "none":
            reason = self.fence.breach(state.position, self.projection, self.params["GF_MAX_HOR_DIST"],
                                       self.params["GF_MAX_VER_DIST"])
            if reason is not None:
                return f"outside the geofence ({reason})"
        return None

    def remaining(self, energy_j: float) -> float:
        return float(battery_state(energy_j, 0.0, battery_capacity_j(self.params))[1])

    def _battery(self, power) -> list[Action]:
        if power is None or power is self._battery_judged:
            return []
        self._battery_judged = power
        p, left = self.params, self.remaining(power.energy_j)
        level = 3 if left <= p["BAT_EMERGEN_THR"] else 2 if left <= p["BAT_CRIT_THR"] else 1 if left <= p["BAT_LOW_THR"] else 0
        if level <= self._battery_level:
            return []
        self._battery_level = level
        setting = BATTERY_ACTIONS[int(p["COM_LOW_BAT_ACT"])]
        name = ("", "Low", "Critical", "Emergency")[level]
        if level == 1 or setting == "warn":
            action = "warn"
        elif setting == "rtl_then_land":
            action = "rtl" if level == 2 else "land"
        else:
            action = setting
        return [Action(action, f"{name} battery level: {100 * left:.0f} % remaining")]

    def _geofence(self, vehicle, horizon, prediction) -> list[Action]:
        tick = horizon.t if horizon is not None else None
        if tick == self._fence_tick or self._fence_idle:
            return []  # checked once a control tick (the horizon's), and only with something to check
        p = self.params
        action = FENCE_ACTIONS[int(p["GF_ACTION"])]
        limits = p["GF_MAX_HOR_DIST"], p["GF_MAX_VER_DIST"]
        self._fence_idle = action == "none" or (self.fence.empty and not any(limits))
        if self._fence_idle:
            return []
        self._fence_tick = tick
        points = [np.array(vehicle.position), self._stopping_point(vehicle)]
        if horizon is not None and horizon.active:
            points += list(horizon.position)
        if prediction is not None:
            points += list(np.reshape(prediction.positions, (-1, 3)))
        found = self.fence.first_breach(np.array(points), self.projection, *limits)
        reason = None if found is None else f"Geofence: {'breached' if found[0] == 0 else 'breach ahead'}, {found[1]}"
        new = reason is not None and self._breach is None
        self._breach = reason
        return [Action(action, reason)] if new else []

    def _stopping_point(self, vehicle) -> np.ndarray:
        """Where braking at MPC_ACC_HOR (and as hard vertically) would stop the vehicle."""
        v = np.array(vehicle.velocity)
        return np.array(vehicle.position) + v * np.linalg.norm(v) / (2.0 * self.params["MPC_ACC_HOR"])

    def _position(self, t: float, status) -> list[Action]:
        if status is None or not status.dead_reckoning:
            self._reckoning_since = self._invalid_since = None
            return []
        self._reckoning_since = t if self._reckoning_since is None else self._reckoning_since
        eph = float(np.hypot(*status.position_std_m[:2]))
        if t - self._reckoning_since < 1e-6 * self.params["EKF2_NOAID_TOUT"] and eph <= self.params["COM_POS_FS_EPH"]:
            return []
        since = self._invalid_since = t if self._invalid_since is None else self._invalid_since
        if self._position_done or t - since < self.params["COM_POS_FS_DELAY"]:
            return []
        self._position_done = True
        return [Action("land", f"Position lost: dead reckoning for {t - self._reckoning_since:.1f} s "
                               f"(accuracy {eph:.1f} m)")]

    def _motors(self, t: float, control, command) -> list[Action]:
        if control is None or command is None or self._motor_done:
            return []
        if self._motors_judged is not None and self._motors_judged[0] is control and self._motors_judged[1] is command:
            return []  # no motor stopped in these, the last time they were looked at
        self._motors_judged = (control, command)
        for i, (asked, out) in enumerate(zip(control.rotor_speed_rad_s, command.motors)):
            if asked > 0.0 and out <= 0.0:
                self._motors_judged = None  # stopped: its time counts on at every estimate
                since = self._stopped_since.setdefault(i, t)
                if t - since >= 1e-3 * self.params["FD_ACT_MOT_TOUT"]:
                    self._motor_done = True
                    return [Action("land", f"Motor {i + 1} failure detected")]
            else:
                self._stopped_since.pop(i, None)
        return []
