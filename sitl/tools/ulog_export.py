"""`quadpilot log export LOG --ulog OUT.ulg`: a flight log as PX4's ULog, so that PX4's Flight Review,
PlotJuggler and pyulog open our flights.

pyulog can only write back a ULog it has parsed, so the file is written here to the format's spec
(PX4 docs, "ULog File Format", version 1): the 16-byte header, flag bits, a format and a subscription
per topic, info and parameters, then data and logged-string messages in time order. Topics and
fields are PX4's uORB ones (msg/*.msg), in PX4's frames (NED, FRD; quaternions [w, x, y, z]) and
units, at the rate our log has them; timestamps are sim time in µs, as PX4 SITL logs them:

    vehicle_local_position          /estimator/state (what PX4's EKF would publish), with the home
    vehicle_attitude                as the reference point
    vehicle_angular_velocity
    vehicle_local_position_groundtruth, vehicle_attitude_groundtruth   /vehicle/truth (PX4 SITL's names)
    vehicle_local_position_setpoint /reference
    actuator_motors, actuator_outputs   /actuator/command (normalised; outputs as PWM 1000-2000 µs)
    battery_status                  /power through the nominal pack of the GCS telemetry
    vehicle_status                  /vehicle/status: nav_state, arming_state
    logged messages                 /log (events and STATUSTEXT)

The arrays are packed with numpy structured dtypes: a minute of flight exports in well under a second.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np

from autopilot.geometry import DEFAULT_HOME, quat_enu_flu_to_ned_frd
from autopilot.logging.reader import Log, LogError, read_log
from autopilot.mavlink.telemetry import battery_state

MAGIC = b"ULog\x01\x12\x35"
VERSION = 1
# PX4 vehicle_status.msg
NAV_STATE = {"READY": 4, "HOLD": 4, "MISSION": 3, "RTL": 5, "TAKEOFF": 17, "LAND": 18}
ARMING_STATE_DISARMED, ARMING_STATE_ARMED = 1, 2
VEHICLE_TYPE_ROTARY_WING = 1
# PX4 log levels are the ASCII digits of syslog's ('0' emergency ... '7' debug)
LOG_LEVEL = {0: b"6", 1: b"7", 2: b"6", 3: b"4", 4: b"3", 5: b"0"}  # foxglove.LogLevel -> ULog
_TYPES = {"uint64_t": "<u8", "uint32_t": "<u4", "uint16_t": "<u2", "uint8_t": "u1", "bool": "u1", "float": "<f4",
          "double": "<f8", "int32_t": "<i4"}


def _message(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


class _Topic:
    """One uORB topic: its fields as (ULog type, name, array length or 0) and its columns."""

    def __init__(self, name: str, fields: list[tuple[str, str, int]], columns: dict[str, np.ndarray]):
        self.name, self.fields, self.columns = name, [("uint64_t", "timestamp", 0)] + fields, columns

    def format(self) -> bytes:
        text = "".join(f"{t}[{n}] {f};" if n else f"{t} {f};" for t, f, n in self.fields)
        return _message(b"F", f"{self.name}:{text}".encode())

    def records(self, msg_id: int) -> tuple[np.ndarray, list[bytes]]:
        """(timestamps, one 'D' message per sample)."""
        body = [(f, _TYPES[t], (n,)) if n else (f, _TYPES[t]) for t, f, n in self.fields]
        dtype = np.dtype([("size", "<u2"), ("kind", "u1"), ("msg_id", "<u2"), *body])
        rows = np.zeros(len(self.columns["timestamp"]), dtype)
        rows["size"], rows["kind"], rows["msg_id"] = dtype.itemsize - 3, ord("D"), msg_id
        for name, values in self.columns.items():
            rows[name] = values
        raw = rows.tobytes()
        return rows["timestamp"], [raw[i:i + dtype.itemsize] for i in range(0, len(raw), dtype.itemsize)]


def _us(t: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t) * 1e6).astype(np.uint64)


def _ned(v: np.ndarray) -> np.ndarray:
    return np.column_stack([v[:, 1], v[:, 0], -v[:, 2]])


def _frd(v: np.ndarray) -> np.ndarray:
    return np.column_stack([v[:, 0], -v[:, 1], -v[:, 2]])


def _quat_ned_frd(q: np.ndarray) -> np.ndarray:
    return np.array([quat_enu_flu_to_ned_frd(row) for row in q]).reshape(-1, 4)


def _home(log: Log) -> tuple[float, float, float]:
    try:
        return tuple(json.loads(_attachment(log, "parameters.json"))["autopilot"]["home"])
    except (KeyError, TypeError, ValueError):
        return DEFAULT_HOME


def _attachment(log: Log, name: str) -> bytes:
    return next((a.data for a in log.attachments if a.name == name), b"{}")


def _position_topic(name: str, log: Log, topic: str, home) -> _Topic:
    t, p, v = log.array(topic, "t"), _ned(log.array(topic, "position")), _ned(log.array(topic, "velocity"))
    q = _quat_ned_frd(log.array(topic, "quaternion"))
    heading = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    ones = np.ones(len(t), np.uint8)
    return _Topic(name, [("float", f, 0) for f in ("x", "y", "z", "vx", "vy", "vz", "heading")]
                  + [("bool", f, 0) for f in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid", "xy_global", "z_global")]
                  + [("uint64_t", "ref_timestamp", 0), ("double", "ref_lat", 0), ("double", "ref_lon", 0),
                     ("float", "ref_alt", 0)],
                  {"timestamp": _us(t), "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "vx": v[:, 0], "vy": v[:, 1],
                   "vz": v[:, 2], "heading": heading, "xy_valid": ones, "z_valid": ones, "v_xy_valid": ones,
                   "v_z_valid": ones, "xy_global": ones, "z_global": ones, "ref_timestamp": _us(t[:1]).repeat(len(t)),
                   "ref_lat": np.full(len(t), home[0]), "ref_lon": np.full(len(t), home[1]),
                   "ref_alt": np.full(len(t), home[2])})


def _attitude_topic(name: str, log: Log, topic: str) -> _Topic:
    return _Topic(name, [("float", "q", 4)], {"timestamp": _us(log.array(topic, "t")),
                                              "q": _quat_ned_frd(log.array(topic, "quaternion"))})


def topics(log: Log) -> list[_Topic]:
    """The uORB topics of `log` that it has the data for."""
    has = lambda *names: all(log.topics.get(n) for n in names)  # noqa: E731
    home = _home(log)
    out = []
    if has("/estimator/state"):
        out += [_position_topic("vehicle_local_position", log, "/estimator/state", home),
                _attitude_topic("vehicle_attitude", log, "/estimator/state"),
                _Topic("vehicle_angular_velocity", [("float", "xyz", 3)],
                       {"timestamp": _us(log.array("/estimator/state", "t")),
                        "xyz": _frd(log.array("/estimator/state", "angular_velocity"))})]
    if has("/vehicle/truth"):
        out += [_position_topic("vehicle_local_position_groundtruth", log, "/vehicle/truth", home),
                _attitude_topic("vehicle_attitude_groundtruth", log, "/vehicle/truth")]
    if has("/reference"):
        t, r = log.array("/reference", "t"), log.array("/reference", "position")
        p, v = _ned(r), _ned(log.array("/reference", "velocity"))
        yaw = np.pi / 2 - log.array("/reference", "yaw")  # ENU yaw from east -> NED heading from north
        out.append(_Topic("vehicle_local_position_setpoint",
                          [("float", f, 0) for f in ("x", "y", "z", "vx", "vy", "vz", "yaw")],
                          {"timestamp": _us(t), "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "vx": v[:, 0], "vy": v[:, 1],
                           "vz": v[:, 2], "yaw": np.arctan2(np.sin(yaw), np.cos(yaw))}))
    if has("/actuator/command"):
        t, m = log.array("/actuator/command", "t"), log.array("/actuator/command", "motors")
        armed = log.array("/actuator/command", "armed").astype(bool)
        control = np.full((len(t), 12), np.nan)
        control[:, :4] = np.where(armed[:, None], m, np.nan)  # PX4: NaN is a disarmed motor
        outputs = np.zeros((len(t), 16))
        outputs[:, :4] = np.where(armed[:, None], 1000.0 + 1000.0 * m, 900.0)  # PX4's disarmed PWM
        out += [_Topic("actuator_motors", [("uint64_t", "timestamp_sample", 0), ("uint16_t", "reversible_flags", 0),
                                           ("float", "control", 12)],
                       {"timestamp": _us(t), "timestamp_sample": _us(t), "control": control}),
                _Topic("actuator_outputs", [("uint32_t", "noutputs", 0), ("float", "output", 16)],
                       {"timestamp": _us(t), "noutputs": np.full(len(t), 4), "output": outputs})]
    if has("/power"):
        t, energy = log.array("/power", "t"), log.array("/power", "energy_j")
        volts, remaining, amps = battery_state(energy, log.array("/power", "shaft_power_w"))
        out.append(_Topic("battery_status", [("bool", "connected", 0), ("float", "voltage_v", 0),
                                             ("float", "current_a", 0), ("float", "discharged_mah", 0),
                                             ("float", "remaining", 0), ("uint8_t", "cell_count", 0)],
                          {"timestamp": _us(t), "connected": np.ones(len(t)), "voltage_v": volts, "current_a": amps,
                           "discharged_mah": energy / volts / 3.6, "remaining": remaining,
                           "cell_count": np.full(len(t), 4)}))
    if has("/vehicle/status"):
        status = log.topics["/vehicle/status"]
        out.append(_Topic("vehicle_status", [("uint8_t", f, 0) for f in ("nav_state", "arming_state", "vehicle_type")],
                          {"timestamp": _us(log.array("/vehicle/status", "t")),
                           "nav_state": np.array([NAV_STATE.get(m["mode"], 4) for m in status]),
                           "arming_state": np.array([ARMING_STATE_ARMED if m["armed"] else ARMING_STATE_DISARMED
                                                     for m in status]),
                           "vehicle_type": np.full(len(status), VEHICLE_TYPE_ROTARY_WING)}))
    return out


def _info(key: str, value: str) -> bytes:
    k = f"char[{len(value.encode())}] {key}".encode()
    return _message(b"I", bytes([len(k)]) + k + value.encode())


def _parameters(log: Log) -> list[bytes]:
    try:
        values = json.loads(_attachment(log, "parameters.json")).get("params", {})
    except ValueError:
        return []
    out = []
    for name, value in sorted(values.items()):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        kind, code = ("int32_t", "<i") if isinstance(value, int) else ("float", "<f")
        k = f"{kind} {name}".encode()
        out.append(_message(b"P", bytes([len(k)]) + k + struct.pack(code, value)))
    return out


def _log_lines(log: Log) -> tuple[list[int], list[bytes]]:
    times, out = [], []
    for m in log.topics.get("/log", []):
        t_us = m["timestamp"]["sec"] * 1_000_000 + m["timestamp"]["nsec"] // 1000
        text = m["message"] if m["name"] == "autopilot" else f"{m['name']}: {m['message']}"
        times.append(t_us)
        out.append(_message(b"L", LOG_LEVEL.get(m["level"], b"6") + struct.pack("<Q", t_us) + text.encode()))
    return times, out


def export(log: Log, path: str | Path) -> list[str]:
    """Write `log` as a ULog file at `path`; returns the topic names written."""
    uorb = topics(log)
    meta = log.metadata.get("quadpilot", {})
    start = min((int(tp.columns["timestamp"][0]) for tp in uorb if len(tp.columns["timestamp"])), default=0)
    definitions = [MAGIC + bytes([VERSION]) + struct.pack("<Q", start),
                   _message(b"B", bytes(16) + bytes(24)),  # no compatibility flags, no appended data
                   *(tp.format() for tp in uorb),
                   _info("sys_name", "quadpilot"), _info("ver_hw", "SITL"),
                   _info("ver_sw", meta.get("git_revision", meta.get("quadpilot_version", "unknown"))),
                   _info("sys_toolchain", f"controller {meta.get('controller', '?')}, estimator {meta.get('estimator', '?')}"),
                   *_parameters(log)]
    subscriptions, stamps, records = [], [], []
    for msg_id, tp in enumerate(uorb):
        subscriptions.append(_message(b"A", struct.pack("<BH", 0, msg_id) + tp.name.encode()))
        t, rows = tp.records(msg_id)
        stamps.append(t)
        records += rows
    log_t, log_rows = _log_lines(log)
    stamps.append(np.array(log_t, np.uint64))
    records += log_rows
    order = np.argsort(np.concatenate(stamps) if stamps else np.empty(0), kind="stable")
    with open(path, "wb") as f:
        f.write(b"".join(definitions) + b"".join(subscriptions))
        f.write(b"".join(records[i] for i in order))
    return [tp.name for tp in uorb]


def export_command(log_path: str, out: str, echo=print) -> int:
    try:
        log = read_log(log_path, topics=lambda t: not t.startswith(("/mavlink/", "/sensors/", "/tf", "/pose/")))
    except (LogError, OSError) as exc:
        print(f"quadpilot log export: {exc}", file=sys.stderr)
        return 2
    if not log.topics.get("/estimator/state") and not log.topics.get("/vehicle/truth"):
        print(f"quadpilot log export: {log_path} holds no flight (no state topics)", file=sys.stderr)
        return 1
    try:
        names = export(log, out)
    except OSError as exc:
        print(f"quadpilot log export: {exc}", file=sys.stderr)
        return 2
    echo(f"{out}: ULog with {', '.join(names)}" + (" (the log was cut short: exported what it holds)"
                                                   if log.truncated else ""))
    return 0
