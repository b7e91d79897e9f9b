"""The geofence and rally points a ground station uploads (MAV_MISSION_TYPE_FENCE / _RALLY): the items'
checks and the geometry, no I/O (the failsafe, failsafe.py, decides what a breach does).

Fence items, as PX4 reads them (https://mavlink.io/en/services/mission.html#geofence):
- MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION / _EXCLUSION: one item per vertex, param1 the polygon's
  vertex count (>= 3), its vertices consecutive;
- MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION / _EXCLUSION: param1 the radius (m, > 0) round x/y;
- MAV_CMD_NAV_FENCE_RETURN_POINT: accepted and kept (a multicopter returns to home or a rally point).
The vehicle must be inside at least one inclusion area (when there is any) and outside every exclusion
area. Rally items are MAV_CMD_NAV_RALLY_POINT at lat/lon, z the altitude above home.
Positions are kept as lat/lon and projected when checked, so that home moving to the first fix
(sim_link.py) moves nothing.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot import mission as m
from autopilot.geometry import LocalProjection
from autopilot.mission import MissionError, MissionItem

POLYGON_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
POLYGON_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CIRCLE_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CIRCLE_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
RETURN_POINT = mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT
RALLY_POINT = mavlink.MAV_CMD_NAV_RALLY_POINT
FENCE_COMMANDS = (POLYGON_INCLUSION, POLYGON_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION, RETURN_POINT)
MAX_RADIUS_M = 100_000.0


def _check_position(item: MissionItem) -> None:
    if item.frame not in m.GLOBAL_FRAMES + m.RELATIVE_FRAMES:
        raise MissionError(m.UNSUPPORTED_FRAME, item.seq, f"frame {item.frame} is not a global frame")
    if not (-90e7 <= item.x <= 90e7 and -180e7 <= item.y <= 180e7) or (item.x, item.y) == (0, 0):
        raise MissionError(mavlink.MAV_MISSION_INVALID_PARAM5_X, item.seq, "no valid latitude/longitude")


def check_fence(items: list[MissionItem]) -> None:
    """Raise MissionError unless `items` is a fence this autopilot can keep."""
    k = 0
    while k < len(items):
        item = items[k]
        if item.command not in FENCE_COMMANDS:
            raise MissionError(m.UNSUPPORTED, item.seq, f"command {item.command} is not a fence item")
        _check_position(item)
        if item.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
            if not (math.isfinite(item.param1) and 0 < item.param1 <= MAX_RADIUS_M):
                raise MissionError(mavlink.MAV_MISSION_INVALID_PARAM1, item.seq,
                                   f"a fence circle needs a radius 0..{MAX_RADIUS_M:g} m in param1")
        elif item.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
            count = item.param1
            if not (math.isfinite(count) and count >= 3 and count == int(count)):
                raise MissionError(mavlink.MAV_MISSION_INVALID_PARAM1, item.seq,
                                   "a fence polygon needs its vertex count (>= 3) in param1")
            vertices = items[k:k + int(count)]
            if len(vertices) < count or any(v.command != item.command or v.param1 != count for v in vertices):
                raise MissionError(mavlink.MAV_MISSION_INVALID_PARAM1, item.seq,
                                   f"fence polygon of {int(count)} vertices is incomplete")
            for v in vertices:
                _check_position(v)
            k += int(count)
            continue
        k += 1


def check_rally(items: list[MissionItem]) -> None:
    for item in items:
        if item.command != RALLY_POINT:
            raise MissionError(m.UNSUPPORTED, item.seq, f"command {item.command} is not a rally point")
        _check_position(item)
        if not math.isfinite(item.z):
            raise MissionError(mavlink.MAV_MISSION_INVALID_PARAM7, item.seq, "a rally point needs an altitude")


def _enu(item: MissionItem, projection: LocalProjection) -> np.ndarray:
    return projection.to_enu(item.x * 1e-7, item.y * 1e-7, projection.alt_m)[:2]


def _inside_polygon(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Even-odd ray casting in the horizontal plane, for each of `points` (n, 2) at once."""
    x, y = points[:, 0], points[:, 1]
    inside = np.zeros(len(points), dtype=bool)
    for (x1, y1), (x2, y2) in zip(vertices, np.roll(vertices, -1, axis=0)):
        if y1 == y2:
            continue  # a horizontal edge crosses no horizontal ray
        crosses = ((y1 > y) != (y2 > y)) & (x < x1 + (y - y1) * (x2 - x1) / (y2 - y1))
        inside ^= crosses
    return inside


class Fence:
    """The uploaded fence areas, with GF_MAX_HOR_DIST / GF_MAX_VER_DIST from home (0: no limit)."""

    def __init__(self, items: list[MissionItem] = ()):
        check_fence(list(items))
        self.items = list(items)
        self.areas: list[tuple[int, list[MissionItem]]] = []  # (command, vertices or [centre])
        k = 0
        while k < len(self.items):
            item = self.items[k]
            n = int(item.param1) if item.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION) else 1
            if item.command != RETURN_POINT:
                self.areas.append((item.command, self.items[k:k + n]))
            k += n

    def breach(self, point, projection: LocalProjection, max_hor_m: float = 0.0, max_ver_m: float = 0.0) -> str | None:
        """Why `point` (ENU, m from home) is outside the fence, or None."""
        found = self.first_breach(np.array([point], dtype=float), projection, max_hor_m, max_ver_m)
        return None if found is None else found[1]

    def first_breach(self, points: np.ndarray, projection: LocalProjection, max_hor_m: float = 0.0,
                     max_ver_m: float = 0.0) -> tuple[int, str] | None:
        """(index, why) of the first of `points` (n, 3) outside the fence, or None."""
        reasons = np.full(len(points), "", dtype=object)
        if max_hor_m > 0:
            reasons[(reasons == "") & (np.hypot(points[:, 0], points[:, 1]) > max_hor_m)] = \
                f"beyond GF_MAX_HOR_DIST {max_hor_m:g} m"
        if max_ver_m > 0:
            reasons[(reasons == "") & (points[:, 2] > max_ver_m)] = f"above GF_MAX_VER_DIST {max_ver_m:g} m"
        included = None
        for command, items in self.areas:
            if command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
                inside = np.hypot(*(points[:, :2] - _enu(items[0], projection)).T) <= items[0].param1
            else:
                inside = _inside_polygon(points[:, :2], np.array([_enu(v, projection) for v in items]))
            if command in (POLYGON_EXCLUSION, CIRCLE_EXCLUSION):
                reasons[(reasons == "") & inside] = "inside an exclusion area"
            else:
                included = inside if included is None else included | inside
        if included is not None:
            reasons[(reasons == "") & ~included] = "outside the inclusion areas"
        bad = np.flatnonzero(reasons != "")
        return None if len(bad) == 0 else (int(bad[0]), str(reasons[bad[0]]))

    @property
    def empty(self) -> bool:
        return not self.areas


def rally_points(items: list[MissionItem], projection: LocalProjection) -> list[np.ndarray]:
    """Rally points in ENU (m from home; z above home whatever the frame, as PX4's are relative)."""
    out = []
    for item in items:
        east, north = _enu(item, projection)
        up = item.z - projection.alt_m if item.frame in m.GLOBAL_FRAMES else item.z
        out.append(np.array([east, north, up]))
    return out
