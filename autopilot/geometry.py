"""Quaternions, rotations, frame conversions (ENU/FLU <-> NED/FRD) and the local map projection.

Quaternions are [w, x, y, z], body to world. Plain numpy, no MAVLink: the link modules call these
at the boundary, which is the only place frames change.
"""

from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(quat_mul_floats(a, b))


def quat_mul_floats(a, b) -> tuple[float, float, float, float]:
    """quat_mul as a tuple: for code that converts a message's fields every step (no array to build)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def body_rate_between(q0, q1, dt: float) -> tuple[float, float, float]:
    """The constant body rate (rad/s) that turns attitude q0 into q1 in dt: the rotation vector of
    q0^-1 q1 over dt, the shorter way round. What a gyro integrating over the step would report."""
    w, x, y, z = quat_mul_floats((q0[0], -q0[1], -q0[2], -q0[3]), q1)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s == 0.0:
        return (0.0, 0.0, 0.0)
    k = 2.0 * math.atan2(s, w) / (s * dt)
    return (k * x, k * y, k * z)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (body to world)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_to_rot_floats(q) -> tuple[float, float, float, float, float, float, float, float, float]:
    """quat_to_rot's matrix as nine floats, row by row (the same doubles, without an array)."""
    w, x, y, z = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def quat_from_rot(r: np.ndarray) -> np.ndarray:
    """The unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix (Shepperd's method: the largest
    of the four squared components is taken first, so it stays accurate near 180 degrees)."""
    t = np.trace(r)
    k = int(np.argmax([t, r[0, 0], r[1, 1], r[2, 2]]))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = np.array([s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    else:
        i, j, m = (k - 1, k % 3, (k + 1) % 3)
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[m, m])
        q = np.zeros(4)
        q[0] = (r[m, j] - r[j, m]) / s
        q[1 + i], q[1 + j], q[1 + m] = s / 4, (r[j, i] + r[i, j]) / s, (r[m, i] + r[i, m]) / s
    return q if q[0] >= 0 else -q


def quat_from_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def yaw_of(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def euler_of(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, z-y-x) of a unit quaternion, in whatever frames it is given."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return roll, pitch, yaw_of((w, x, y, z))


def tilt_of(q: np.ndarray) -> float:
    """Angle between body z and world z, rad."""
    w, x, y, z = q
    return math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y))))


# ENU <-> NED swaps x/y and negates z; FLU <-> FRD negates y and z. The quaternion of a body-to-world
# rotation changes as q_ned_frd = Q_ENU2NED * q_enu_flu * Q_FLU2FRD, with both constants self-inverse.
_ENU_NED = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)  # 180 deg about (1,1,0)/sqrt2
_FLU_FRD = (0.0, 1.0, 0.0, 0.0)  # 180 deg about x


def enu_to_ned(v) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]])


ned_to_enu = enu_to_ned  # the swap is its own inverse


def flu_to_frd(v) -> np.ndarray:
    return np.array([v[0], -v[1], -v[2]])


frd_to_flu = flu_to_frd


def enu_ned_floats(x: float, y: float, z: float) -> tuple[float, float, float]:
    """enu_to_ned (either way) of plain floats, as a tuple: for the conversions of every step's messages."""
    return (float(y), float(x), -float(z))


def flu_frd_floats(x: float, y: float, z: float) -> tuple[float, float, float]:
    """flu_to_frd (either way) of plain floats, as a tuple."""
    return (float(x), -float(y), -float(z))


def quat_enu_flu_to_ned_frd(q) -> np.ndarray:
    return np.array(quat_frames_floats(np.asarray(q, dtype=float)))


quat_ned_frd_to_enu_flu = quat_enu_flu_to_ned_frd  # same conjugation both ways


def quat_frames_floats(q) -> tuple[float, float, float, float]:
    """quat_enu_flu_to_ned_frd (either way) of plain floats, as a tuple (the same arithmetic)."""
    return quat_mul_floats(quat_mul_floats(_ENU_NED, q), _FLU_FRD)


class LocalProjection:
    """Azimuthal equidistant projection about home, as PX4's map_projection: lat/lon <-> local ENU."""

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float):
        self.reset(lat_deg, lon_deg, alt_m)

    def reset(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        """Move home (every holder of this projection sees the new one: the simulator link sets it
        from the first position fix, before anything is expressed in local coordinates)."""
        self.lat_deg, self.lon_deg, self.alt_m = lat_deg, lon_deg, alt_m
        self._lat0 = math.radians(lat_deg)
        self._lon0 = math.radians(lon_deg)
        self._sin0, self._cos0 = math.sin(self._lat0), math.cos(self._lat0)

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        cos_d_lon = math.cos(lon - self._lon0)
        arg = max(-1.0, min(1.0, self._sin0 * sin_lat + self._cos0 * cos_lat * cos_d_lon))
        c = math.acos(arg)
        k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
        north = k * (self._cos0 * sin_lat - self._sin0 * cos_lat * cos_d_lon) * EARTH_RADIUS_M
        east = k * cos_lat * math.sin(lon - self._lon0) * EARTH_RADIUS_M
        return np.array([east, north, alt_m - self.alt_m])

    def to_global(self, enu) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of a local ENU point."""
        x_n, y_e = enu[1] / EARTH_RADIUS_M, enu[0] / EARTH_RADIUS_M
        c = math.hypot(x_n, y_e)
        if c < 1e-15:
            return self.lat_deg, self.lon_deg, self.alt_m + enu[2]
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * self._sin0 + x_n * sin_c * self._cos0 / c)
        lon = self._lon0 + math.atan2(y_e * sin_c, c * self._cos0 * cos_c - x_n * self._sin0 * sin_c)
        return math.degrees(lat), math.degrees(lon), self.alt_m + enu[2]


# PX4 SITL's default home (Zurich), used by the simulator and by the bundled mission files.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
