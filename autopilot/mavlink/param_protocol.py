"""MAVLink parameter protocol, autopilot side (https://mavlink.io/en/services/parameter.html).

PARAM_REQUEST_LIST -> every parameter as PARAM_VALUE (id, value, type, count, index);
PARAM_REQUEST_READ by name (param_index -1) or by index -> that PARAM_VALUE; PARAM_SET -> the stored
value as PARAM_VALUE, broadcast so every ground station sees the change. A PARAM_SET that cannot be
applied (unknown name, out of range, not a whole number for an integer) is answered with the
unchanged value, as PX4 does, which is how clients detect the refusal, plus a STATUSTEXT that says
why. An unknown name on READ gets no PARAM_VALUE (there is none to send); the client times out.

Integers go on the wire as PX4 sends them, bytewise: the int32's four bytes in the float field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, which AUTOPILOT_VERSION advertises). MAVSDK and QGC
decode so for every autopilot but ArduPilot, and MAVProxy for one whose heartbeat says PX4. A PARAM_SET
for an integer is decoded the same way; when that gives a value out of range but the float itself is
a whole number in range, the client C-cast (a plain pymavlink script) and the float is taken.
"""

from __future__ import annotations

import struct
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink

from autopilot.param_store import FLOAT, INT, ParamError, ParamStore

PARAM_TYPE = {INT: mavlink.MAV_PARAM_TYPE_INT32, FLOAT: mavlink.MAV_PARAM_TYPE_REAL32}


def encode(value: float, kind: str) -> float:
    """The PARAM_VALUE.param_value of a stored value: floats as they are, integers bytewise."""
    if kind == INT:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode(raw: float, kind: str) -> float:
    """The integer a bytewise PARAM_SET carries (floats pass through)."""
    if kind != INT:
        return raw
    return float(struct.unpack("<i", struct.pack("<f", raw))[0])


def _param_id(raw) -> str:
    """PARAM_*.param_id: 16 chars, NUL-padded unless all 16 are used; pymavlink gives str or bytes."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0].strip()


class ParamServer:
    """send(msg, addr) replies to one peer, broadcast(msg) to all; warn(text) for the GCS STATUSTEXT."""

    def __init__(self, store: ParamStore, send: Callable[[Any, Any], None], broadcast: Callable[[Any], None],
                 warn: Callable[[str], None], system_id: int = 1, component_id: int = 1):
        self.store = store
        self._send, self._broadcast, self._warn = send, broadcast, warn
        self._ids = (system_id, component_id)

    def handle(self, msg, addr) -> bool:
        """True if `msg` was a parameter message (whoever it was for)."""
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return False
        if msg.target_system not in (0, self._ids[0]) or msg.target_component not in (0, self._ids[1]):
            return True
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(self.store)):
                self._send(self.value_message(i), addr)
        elif kind == "PARAM_REQUEST_READ":
            index = msg.param_index
            if index < 0:
                try:
                    index = self.store.index(_param_id(msg.param_id))
                except ParamError:
                    return True
            if index < len(self.store):
                self._send(self.value_message(index), addr)
        else:
            name = _param_id(msg.param_id)
            try:
                index = self.store.index(name)
            except ParamError as exc:
                self._warn(f"Refused: {exc}")
                return True
            try:
                self.store.set(name, self._decoded(index, msg.param_value))
            except ParamError as exc:
                self._send(self.value_message(index), addr)  # the unchanged value says "refused"
                self._warn(f"Refused {exc}")  # STATUSTEXT carries 50 characters: keep it short
                return True
            self._broadcast(self.value_message(index))
        return True

    def _decoded(self, index: int, raw: float) -> float:
        spec = self.store.specs[index]
        value = decode(raw, spec.kind)
        try:
            self.store.check(spec.name, value)
        except ParamError:
            try:
                return self.store.check(spec.name, raw)  # a C-casting client
            except ParamError:
                pass
        return value  # the store refuses it with the bytewise reading in the message

    def value_message(self, index: int):
        spec = self.store.specs[index]
        return mavlink.MAVLink_param_value_message(
            spec.name.encode(), encode(self.store[spec.name], spec.kind), PARAM_TYPE[spec.kind], len(self.store),
            index)
