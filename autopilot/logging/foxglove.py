"""Foxglove well-known-schema topics, so that Foxglove's 3D, Map and Log panels show a flight as is.

`FoxgloveAdapter` subscribes to the bus and writes, next to the plain topics FlightLog records:

    /tf              foxglove.FrameTransform  map -> base_link (truth), at `rate_hz`
    /tf_static       foxglove.FrameTransform  map -> map_ned, once: the PX4 (NED) view of the map frame
    /pose/truth      foxglove.PoseInFrame     /vehicle/truth in map, at `rate_hz`
    /pose/estimate   foxglove.PoseInFrame     /estimator/state in map, at `rate_hz`
    /pose/reference  foxglove.PoseInFrame     /reference (yaw as the orientation), every tick
    /mission/path    foxglove.SceneUpdate     the plan being flown: a line and a sphere per item
    /nmpc/horizon    foxglove.SceneUpdate     the NMPC's predicted positions, if `/nmpc/prediction`
                                              carries them (a message with a flat `positions` array)
    /location        foxglove.LocationFix     the estimated position on the map, at `location_rate_hz`
    /gnss            foxglove.LocationFix     the receiver's fix, if `/sensors/gnss` (GnssFix) is published
    /log             foxglove.Log             /events, and STATUSTEXT received on a link (`log_line`)

Frame "map" is the log's ENU frame (metres from home, z up), "base_link" the body FLU frame, as in
ROS REP 103, so no conversion is needed. Every message's `timestamp` is its log_time, in sim time.

The schemas are written out below from Foxglove's published definitions (foxglove-sdk,
schemas/jsonschema): same names, field names and enum values; the scene primitives this log never
uses (arrows, cubes, cylinders, triangles, texts, models) are declared only as arrays, always empty.
Pose, location and horizon messages are formatted with % rather than through a dict and json (one
format each, made from json's own text: the same bytes): they are the adapter's hot path (three
topics at 50 Hz, the horizon's 21 points at 10 Hz) and formatting costs a third of encoding; and
formatted by the log's drain (FlightLog.write_later), once the step is answered.
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

# --- schemas -----------------------------------------------------------------------------------------

_NUMBER = {"type": "number"}
_STRING = {"type": "string"}
_BOOL = {"type": "boolean"}


def _object(title: str, properties: dict[str, Any], required: Sequence[str] | None = None) -> dict:
    return {"title": title, "type": "object", "properties": properties,
            "required": list(properties if required is None else required)}


def _numbers(title: str, names: str) -> dict:
    return _object(title, {n: dict(_NUMBER) for n in names})


def _enum(title: str, names: Sequence[str]) -> dict:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _array(items: dict, n: int | None = None) -> dict:
    schema = {"type": "array", "items": items}
    if n is not None:
        schema["minItems"] = schema["maxItems"] = n
    return schema


_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
_DURATION = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
_VECTOR3 = _numbers("foxglove.Vector3", "xyz")
_POINT3 = _numbers("foxglove.Point3", "xyz")
_QUATERNION = _numbers("foxglove.Quaternion", "xyzw")
_COLOR = _numbers("foxglove.Color", "rgba")
_POSE = _object("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_KEY_VALUE = _object("foxglove.KeyValuePair", {"key": _STRING, "value": _STRING})
_LINE = _object("foxglove.LinePrimitive", {
    "type": _enum("foxglove.LineType", ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]),
    "pose": _POSE, "thickness": _NUMBER, "scale_invariant": _BOOL, "points": _array(_POINT3),
    "color": _COLOR, "colors": _array(_COLOR), "indices": _array({"type": "integer", "minimum": 0})})
_SPHERE = _object("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_UNUSED = _array({"type": "object"})
_ENTITY = _object("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": _STRING, "id": _STRING, "lifetime": _DURATION,
    "frame_locked": _BOOL, "metadata": _array(_KEY_VALUE), "arrows": _UNUSED, "cubes": _UNUSED,
    "spheres": _array(_SPHERE), "cylinders": _UNUSED, "lines": _array(_LINE), "triangles": _UNUSED,
    "texts": _UNUSED, "models": _UNUSED})
_DELETION = _object("foxglove.SceneEntityDeletion", {
    "timestamp": _TIME, "type": _enum("foxglove.SceneEntityDeletionType", ["MATCHING_ID", "ALL"]),
    "id": _STRING})

LOG_LEVELS = ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]
SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransform": _object("foxglove.FrameTransform", {
        "timestamp": _TIME, "parent_frame_id": _STRING, "child_frame_id": _STRING,
        "translation": _VECTOR3, "rotation": _QUATERNION}),
    "foxglove.PoseInFrame": _object("foxglove.PoseInFrame", {
        "timestamp": _TIME, "frame_id": _STRING, "pose": _POSE}),
    "foxglove.SceneUpdate": _object("foxglove.SceneUpdate", {
        "deletions": _array(_DELETION), "entities": _array(_ENTITY)}),
    "foxglove.LocationFix": _object("foxglove.LocationFix", {
        "timestamp": _TIME, "frame_id": _STRING, "latitude": _NUMBER, "longitude": _NUMBER,
        "altitude": _NUMBER, "position_covariance": _array(_NUMBER, 9),
        "position_covariance_type": _enum("foxglove.PositionCovarianceType",
                                          ["UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN", "KNOWN"]),
        "color": _COLOR, "metadata": _array(_KEY_VALUE)},
        required=["timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
                  "position_covariance_type"]),
    "foxglove.Log": _object("foxglove.Log", {
        "timestamp": _TIME, "level": _enum("foxglove.LogLevel", LOG_LEVELS), "message": _STRING,
        "name": _STRING, "file": _STRING, "line": {"type": "integer", "minimum": 0}}),
}

TOPICS = {
    "/tf": "foxglove.FrameTransform", "/tf_static": "foxglove.FrameTransform",
    "/pose/truth": "foxglove.PoseInFrame", "/pose/estimate": "foxglove.PoseInFrame",
    "/pose/reference": "foxglove.PoseInFrame", "/mission/path": "foxglove.SceneUpdate",
    "/nmpc/horizon": "foxglove.SceneUpdate", "/location": "foxglove.LocationFix",
    "/gnss": "foxglove.LocationFix", "/log": "foxglove.Log",
}

# /events levels -> foxglove.LogLevel; MAVLink STATUSTEXT severities (MAV_SEVERITY) -> foxglove.LogLevel
EVENT_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}
MAV_SEVERITY_LEVELS = {0: 5, 1: 5, 2: 5, 3: 4, 4: 3, 5: 2, 6: 2, 7: 1}

MAP, BODY, MAP_NED = "map", "base_link", "map_ned"
_SQRT_HALF = math.sqrt(0.5)
# The NED axes seen from ENU: a half turn about (1, 1, 0)/sqrt(2); quaternion (x, y, z, w).
_ENU_TO_NED = (_SQRT_HALF, _SQRT_HALF, 0.0, 0.0)
_BILLION = 1_000_000_000

# --- encoding ------------------------------------------------------------------------------------------

_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False).encode


def _time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(t_ns, _BILLION)
    return {"sec": sec, "nsec": nsec}


def _pose_values(p: Sequence[float], q_wxyz: Sequence[float]) -> tuple[float, ...] | None:
    """The numbers of a foxglove.Pose of a position and a [w, x, y, z] quaternion, in _POSE_PLACES' order;
    None if any is not finite (JSON has no NaN and Foxglove's schema allows no null: such a pose is
    not drawn)."""
    v = (float(p[0]), float(p[1]), float(p[2]), float(q_wxyz[1]), float(q_wxyz[2]),
         float(q_wxyz[3]), float(q_wxyz[0]))
    return v if math.isfinite(sum(v)) else None  # NaN and inf survive a sum


def _format(message: dict) -> bytes:
    """The JSON _encode writes for `message` as a bytes %-format: its "%d", "%r" and "%s" strings become
    the places (%r of a finite float is the text json writes for it)."""
    text = _encode(message)
    for place in ("%d", "%r", "%s"):
        text = text.replace(f'"{place}"', place)
    return text.encode()


_STAMP = {"sec": "%d", "nsec": "%d"}
_POSE_PLACES = {"position": dict.fromkeys("xyz", "%r"), "orientation": dict.fromkeys("xyzw", "%r")}
# One format per message: its time's sec and nsec, then its numbers
_POSE_IN_FRAME = _format({"timestamp": _STAMP, "frame_id": MAP, "pose": _POSE_PLACES})
_FRAME_TRANSFORM = _format({"timestamp": _STAMP, "parent_frame_id": MAP, "child_frame_id": BODY,
                            "translation": _POSE_PLACES["position"], "rotation": _POSE_PLACES["orientation"]})
_LOCATION_FIX = _format({"timestamp": _STAMP, "frame_id": BODY, "latitude": "%r", "longitude": "%r",
                         "altitude": "%r", "position_covariance": [0.0] * 9, "position_covariance_type": 0,
                         "metadata": []})
_POINT = _format(dict.fromkeys("xyz", "%r"))


def _pose_in_frame(arg: tuple[int, tuple[float, ...]]) -> list[bytes]:
    """foxglove.PoseInFrame in map at t_ns (a FlightLog.write_later encoder: formatted at the drain)."""
    t_ns, v = arg
    return [_POSE_IN_FRAME % (*divmod(t_ns, _BILLION), *v)]


def _frame_transform(arg: tuple[int, tuple[float, ...]]) -> list[bytes]:
    """foxglove.FrameTransform map -> base_link at t_ns (a FlightLog.write_later encoder)."""
    t_ns, v = arg
    return [_FRAME_TRANSFORM % (*divmod(t_ns, _BILLION), *v)]


def _location_fix(arg: tuple[int, float, float, float]) -> list[bytes]:
    """foxglove.LocationFix at t_ns (a FlightLog.write_later encoder)."""
    t_ns, lat, lon, alt = arg
    return [_LOCATION_FIX % (*divmod(t_ns, _BILLION), float(lat), float(lon), float(alt))]


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                  "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
PATH_COLOR = _color(0.2, 0.6, 1.0)
HORIZON_COLOR = _color(1.0, 0.5, 0.0)


def _line(points: list[dict[str, float]], color: dict[str, float], thickness: float) -> dict:
    return {"type": 0, "pose": _IDENTITY_POSE, "thickness": thickness, "scale_invariant": True,
            "points": points, "color": color, "colors": [], "indices": []}


def _entity(t_ns: int, entity_id: str, lifetime_ns: int, lines=(), spheres=()) -> dict:
    return {"timestamp": _time(t_ns), "frame_id": MAP, "id": entity_id, "lifetime": _time(lifetime_ns),
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": list(spheres),
            "cylinders": [], "lines": list(lines), "triangles": [], "texts": [], "models": []}


def _finite_xyz(flat: Sequence[float]) -> list[tuple[float, float, float]] | None:
    """[x0, y0, z0, x1, ...] as float triples, None if one is not finite."""
    out = [(float(flat[i]), float(flat[i + 1]), float(flat[i + 2])) for i in range(0, len(flat) - 2, 3)]
    if not all(math.isfinite(x + y + z) for x, y, z in out):
        return None
    return out


def _points(flat: Sequence[float]) -> list[dict[str, float]] | None:
    """[x0, y0, z0, x1, ...] as foxglove.Point3 objects, None if one is not finite."""
    xyz = _finite_xyz(flat)
    return None if xyz is None else [{"x": x, "y": y, "z": z} for x, y, z in xyz]


def _horizon_update(arg: tuple[bytes, int, list[tuple[float, float, float]]]) -> list[bytes]:
    """foxglove.SceneUpdate of the NMPC's horizon (a FlightLog.write_later encoder): the adapter's
    format (_horizon_format) with t_ns and the points."""
    form, t_ns, xyz = arg
    return [form % (*divmod(t_ns, _BILLION), b"[%s]" % b",".join([_POINT % p for p in xyz]))]


def _horizon_format(lifetime_ns: int) -> bytes:
    entity = _entity(0, "nmpc_horizon", lifetime_ns, [_line("%s", HORIZON_COLOR, 3.0)])
    entity["timestamp"] = _STAMP
    return _format({"deletions": [], "entities": [entity]})


# --- the adapter ---------------------------------------------------------------------------------------


class FoxgloveAdapter:
    """Bus subscriber that writes the Foxglove topics above into a `FlightLog`.

    `projection` (a `geometry.LocalProjection`) puts the estimate on the map; without it there is
    no /location. The mission path is drawn from each `/navigator/path` (a new plan's polyline).
    """

    def __init__(self, flight_log: Any, projection: Any = None,
                 *, rate_hz: float = 50.0, horizon_rate_hz: float = 10.0, location_rate_hz: float = 5.0):
        self.flight_log = flight_log
        self.projection = projection
        self._channels: dict[str, Any] = {}
        # Decimation by sim time. The step is a microsecond short of the period so that float
        # round-off in t never pushes a sample one sensor step late.
        self._period = 1.0 / rate_hz - 1e-6
        self._horizon_period = 1.0 / horizon_rate_hz - 1e-6
        self._location_period = 1.0 / location_rate_hz - 1e-6
        self._horizon = _horizon_format(round(3e9 / horizon_rate_hz))  # gone soon after predictions stop
        self._next_truth = self._next_estimate = self._next_horizon = self._next_location = 0.0
        self._static_written = False

    def attach(self, bus: Any) -> None:
        bus.subscribe("/vehicle/truth", self._on_truth)
        bus.subscribe("/estimator/state", self._on_estimate)
        bus.subscribe("/reference", self._on_reference)
        bus.subscribe("/navigator/path", self._on_path)
        bus.subscribe("/nmpc/prediction", self._on_prediction)
        bus.subscribe("/sensors/gnss", self._on_gnss)
        bus.subscribe("/events", self._on_event)

    # --- writing ---

    def _channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            name = TOPICS[topic]
            ch = self._channels[topic] = self.flight_log.json_channel(topic, name, SCHEMAS[name])
        return ch

    def _write(self, topic: str, t_ns: int, data: str) -> None:
        self.flight_log.write_encoded(self._channel(topic), t_ns, data.encode())

    # --- handlers ---
    # The 400 Hz topics' handlers decide at publication whether a message is written (decimation by
    # sim time, finite numbers) and leave its formatting to the log's drain (write_later), after the
    # step is answered.

    def _on_truth(self, _topic: str, msg: Any) -> None:
        t = msg.t
        if not t >= self._next_truth:
            return
        self._next_truth = t + self._period
        t_ns = self.flight_log.time_ns(t)
        pose = _pose_values(msg.position, msg.quaternion)
        if t_ns is None or pose is None:
            return
        if not self._static_written:
            self._static_written = True
            self._write("/tf_static", t_ns, _encode({
                "timestamp": _time(t_ns), "parent_frame_id": MAP, "child_frame_id": MAP_NED,
                "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                "rotation": dict(zip("xyzw", _ENU_TO_NED))}))
        later = self.flight_log.write_later
        later(self._channel("/tf"), t_ns, _frame_transform, (t_ns, pose))
        later(self._channel("/pose/truth"), t_ns, _pose_in_frame, (t_ns, pose))

    def _on_estimate(self, _topic: str, msg: Any) -> None:
        t = msg.t
        if self.projection is not None and t >= self._next_location:
            self._next_location = t + self._location_period
            p = msg.position
            if math.isfinite(p[0] + p[1] + p[2]):
                lat, lon, alt = self.projection.to_global(p)
                self._location("/location", t, lat, lon, alt)
        if t >= self._next_estimate:
            self._next_estimate = t + self._period
            self._pose_of("/pose/estimate", t, msg.position, msg.quaternion)

    def _on_reference(self, _topic: str, msg: Any) -> None:
        half = 0.5 * msg.yaw
        self._pose_of("/pose/reference", msg.t, msg.position, (math.cos(half), 0.0, 0.0, math.sin(half)))

    def _pose_of(self, topic: str, t: float, position, q_wxyz) -> None:
        t_ns = self.flight_log.time_ns(t)
        pose = _pose_values(position, q_wxyz)
        if t_ns is not None and pose is not None:
            self.flight_log.write_later(self._channel(topic), t_ns, _pose_in_frame, (t_ns, pose))

    def _on_path(self, _topic: str, msg: Any) -> None:
        t_ns = self.flight_log.time_ns(msg.t)
        line, balls = _points(msg.corners), _points(msg.items)
        if t_ns is None or line is None or balls is None:
            return
        spheres = [{"pose": {"position": p, "orientation": _IDENTITY_POSE["orientation"]},
                    "size": {"x": 0.15, "y": 0.15, "z": 0.15}, "color": PATH_COLOR} for p in balls]
        entity = _entity(t_ns, "mission_path", 0, [_line(line, PATH_COLOR, 2.0)], spheres)
        self._write("/mission/path", t_ns, _encode({"deletions": [], "entities": [entity]}))

    def _on_prediction(self, _topic: str, msg: Any) -> None:
        if not msg.t >= self._next_horizon:
            return
        self._next_horizon = msg.t + self._horizon_period
        t_ns = self.flight_log.time_ns(msg.t)
        xyz = _finite_xyz(msg.positions)
        if t_ns is None or not xyz:
            return
        self.flight_log.write_later(self._channel("/nmpc/horizon"), t_ns, _horizon_update, (self._horizon, t_ns, xyz))

    def _on_gnss(self, _topic: str, msg: Any) -> None:
        self._location("/gnss", msg.t, msg.lat_deg, msg.lon_deg, msg.alt_m)

    def _location(self, topic: str, t: float, lat: float, lon: float, alt: float) -> None:
        t_ns = self.flight_log.time_ns(t)
        if t_ns is None or not math.isfinite(lat + lon + alt):
            return
        self.flight_log.write_later(self._channel(topic), t_ns, _location_fix, (t_ns, lat, lon, alt))

    def _on_event(self, _topic: str, msg: Any) -> None:
        self.log_line(msg.t, EVENT_LEVELS.get(msg.level, 0), msg.text, "autopilot")

    def statustext(self, t: float, severity: int, text: str, source: str) -> None:
        """A STATUSTEXT received on a link (MAV_SEVERITY) as a /log line; a MavlinkRecorder hook."""
        self.log_line(t, MAV_SEVERITY_LEVELS.get(severity, 0), text, source)

    def log_line(self, t: float, level: int, text: str, name: str) -> None:
        """One foxglove.Log line on /log (level as foxglove.LogLevel: 1 debug ... 5 fatal)."""
        t_ns = self.flight_log.time_ns(t)
        if t_ns is None:
            return
        self._write("/log", t_ns, _encode({"timestamp": _time(t_ns), "level": int(level), "message": text,
                                           "name": name, "file": "", "line": 0}))
