"""MAVLink mission transfer, autopilot side: the upload/download state machine in one place.

`MissionServer` knows nothing of sockets or wall time: the link gives it every incoming message with the
sender's address (`handle`), calls `poll` often (resends and timeouts), and supplies `send` and `now`.
That keeps the protocol testable with a fake clock, the way MAVSDK tests its mission transfer.

Protocol (https://mavlink.io/en/services/mission.html), and the choices made where it leaves room:

- Upload: MISSION_COUNT -> we request items one by one with MISSION_REQUEST_INT -> MISSION_ITEM_INT ...
  -> MISSION_ACK. The stored mission is replaced only when the last item has arrived and `check_mission`
  accepts the whole list; any error or abandoned upload leaves the previous mission in place.
- One upload at a time. Its partner is (sysid, compid, address); a COUNT from the partner restarts the
  upload, a COUNT/ITEM/CLEAR_ALL from anyone else gets MISSION_ACK DENIED while it lasts.
- Downloads are read-only, so any number may run at once: each partner gets a snapshot of the mission
  at its MISSION_REQUEST_LIST, so it never sees a half-old, half-new mission if an upload lands meanwhile.
- One store per mission type: the mission, the geofence (MAV_MISSION_TYPE_FENCE) and the rally points
  (MAV_MISSION_TYPE_RALLY), each uploaded, downloaded and cleared with the same messages, its
  mission_type echoed in every request and ACK; each list is checked as a whole before it replaces
  the stored one (mission.py, geofence.py). MISSION_CLEAR_ALL for MAV_MISSION_TYPE_ALL clears all three.
- Legacy float messages: an item that arrives as MISSION_ITEM switches the rest of that upload to
  MISSION_REQUEST, and MISSION_REQUEST is answered with MISSION_ITEM, as PX4 does, so that old clients
  get the dialect they speak. (The current spec would answer MISSION_REQUEST with MISSION_ITEM_INT.)
- We never answer a MISSION_ACK, so two confused ends cannot ping-pong ACKs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable

from pymavlink.dialects.v20 import common as mavlink

from autopilot import geofence
from autopilot import mission as m
from autopilot.mission import MissionError, MissionItem, check_item, check_mission

MISSION_TYPE_MISSION = mavlink.MAV_MISSION_TYPE_MISSION  # 0
MISSION_TYPE_FENCE = mavlink.MAV_MISSION_TYPE_FENCE  # 1
MISSION_TYPE_RALLY = mavlink.MAV_MISSION_TYPE_RALLY  # 2
MISSION_TYPE_ALL = mavlink.MAV_MISSION_TYPE_ALL  # 255, only meaningful for MISSION_CLEAR_ALL
_COMP_ID_MISSIONPLANNER = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190: PX4 accepts mission messages sent to it

# Frames whose x/y are latitude/longitude: degrees * 1e7 in MISSION_ITEM_INT, plain degrees in MISSION_ITEM.
_GLOBAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})
# The spec reserves the _INT frames for integer fields, so a float MISSION_ITEM names the plain variant.
_FLOAT_FRAME = {
    mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
}
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1

Send = Callable[[mavlink.MAVLink_message, Any], None]
# Each stored type: the check of one item as it arrives (None: none), and of the whole list before it is stored.
CHECKS = {MISSION_TYPE_MISSION: (check_item, check_mission),
          MISSION_TYPE_FENCE: (None, geofence.check_fence),
          MISSION_TYPE_RALLY: (None, geofence.check_rally)}
TYPE_NAMES = {MISSION_TYPE_MISSION: "Mission", MISSION_TYPE_FENCE: "Fence", MISSION_TYPE_RALLY: "Rally"}


def mission_type_of(msg: mavlink.MAVLink_message) -> int:
    """A message's mission_type. MAVLink 1 has no such field (pymavlink's v10 classes lack the
    attribute), and there every transfer is of the mission itself."""
    return getattr(msg, "mission_type", MISSION_TYPE_MISSION)


def result_name(result: int) -> str:
    """'MAV_MISSION_UNSUPPORTED' for 3: the name a MISSION_ACK result goes by in logs and errors."""
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT({result})"


# --- conversion between messages and MissionItem ---------------------------------------------------

def _float_to_int(value: float, frame: int, seq: int, result: int, what: str) -> int:
    if not math.isfinite(value):
        # NaN degrees have no degrees*1e7 form; outside a global frame x/y are unused free parameters.
        if frame in _GLOBAL_FRAMES:
            raise MissionError(result, seq, f"{what} is not a number")
        return 0
    scaled = value * 1e7 if frame in _GLOBAL_FRAMES else value
    # Clamp to int32 so that an absurd value stays representable; check_item still rejects it as a position.
    return min(max(round(scaled), _INT32_MIN), _INT32_MAX)


def item_from_msg(msg: mavlink.MAVLink_message) -> MissionItem:
    """MISSION_ITEM_INT (or legacy float MISSION_ITEM) -> MissionItem.

    Raises MissionError for a float item whose latitude/longitude is not a number, ValueError for any
    other message type. The item is not checked otherwise: that is `check_item`'s job.
    """
    kind = msg.get_type()
    if kind == "MISSION_ITEM_INT":
        x, y = int(msg.x), int(msg.y)
    elif kind == "MISSION_ITEM":
        x = _float_to_int(msg.x, msg.frame, msg.seq, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude")
        y = _float_to_int(msg.y, msg.frame, msg.seq, mavlink.MAV_MISSION_INVALID_PARAM6_Y, "longitude")
    else:
        raise ValueError(f"{kind} is not a mission item")
    return MissionItem(
        seq=msg.seq, frame=msg.frame, command=msg.command,
        param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
        x=x, y=y, z=msg.z, autocontinue=msg.autocontinue, current=msg.current,
    )


def item_to_msg(item: MissionItem, target_system: int, target_component: int,
                mission_type: int = MISSION_TYPE_MISSION) -> mavlink.MAVLink_mission_item_int_message:
    """MissionItem -> MISSION_ITEM_INT, fields as stored (so a mission downloads as it was uploaded)."""
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4, item.x, item.y, item.z,
        mission_type,
    )


def item_to_legacy_msg(item: MissionItem, target_system: int, target_component: int,
                       mission_type: int = MISSION_TYPE_MISSION) -> mavlink.MAVLink_mission_item_message:
    """MissionItem -> legacy float MISSION_ITEM (degrees unscaled, non-_INT frame), for old clients."""
    scale = 1e-7 if item.frame in _GLOBAL_FRAMES else 1.0
    return mavlink.MAVLink_mission_item_message(
        target_system, target_component, item.seq, _FLOAT_FRAME.get(item.frame, item.frame), item.command,
        item.current, item.autocontinue, item.param1, item.param2, item.param3, item.param4,
        item.x * scale, item.y * scale, item.z, mission_type,
    )


# --- the server ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Peer:
    """Who a transfer is with. The address is part of it: two pymavlink scripts share ids 255/0."""
    sysid: int
    compid: int
    addr: Hashable


@dataclass
class _Upload:
    peer: _Peer
    count: int
    mission_type: int
    received: list[MissionItem] = field(default_factory=list)
    legacy: bool = False  # request with MISSION_REQUEST: the partner sent float MISSION_ITEMs
    last_request_t: float = -math.inf
    retries: int = 0  # re-requests since the last item that moved the upload on

    @property
    def expected(self) -> int:
        return len(self.received)


@dataclass
class _Download:
    items: tuple[MissionItem, ...]
    mission_type: int
    last_t: float


@dataclass(frozen=True)
class _Ended:
    """How the last upload ended, to answer a partner that missed our final ACK and repeats the item."""
    peer: _Peer
    seq: int
    result: int
    t: float


class MissionServer:
    """Autopilot side of the mission protocol for the mission, fence and rally types (CHECKS).

    send(msg, addr): transmit a message (the link packs it with our ids) to the address a message came
        from. now(): a clock in seconds (wall clock for a GCS link). on_accepted(items, mission_type):
        called each time a store is replaced: upload accepted, upload of count 0, MISSION_CLEAR_ALL.
    retry_timeout / max_retries: an expected item that does not come within retry_timeout is requested
        again, up to max_retries times, then the upload is cancelled (MISSION_ACK OPERATION_CANCELLED).
        Defaults follow the spec's item timeout (250 ms) and retry count (5).
    warn(text): a refused upload's item and reason, for a STATUSTEXT.
    session_timeout: a download whose partner has been silent this long is forgotten (the client drives
        a download, so there is nothing to resend).
    """

    def __init__(self, send: Send, now: Callable[[], float],
                 on_accepted: Callable[[list[MissionItem], int], None] | None = None,
                 system_id: int = 1, component_id: int = 1, *,
                 retry_timeout: float = 0.25, max_retries: int = 5, session_timeout: float = 5.0,
                 warn: Callable[[str], None] = lambda text: None):
        self.stores: dict[int, list[MissionItem]] = {kind: [] for kind in CHECKS}
        self._send, self._now, self._on_accepted = send, now, on_accepted
        self._warn = warn  # says why an upload was refused (the GCS link's STATUSTEXT)
        self._system_id, self._component_id = system_id, component_id
        self._retry_timeout, self._max_retries = retry_timeout, max_retries
        self._session_timeout = session_timeout
        self._upload: _Upload | None = None
        self._downloads: dict[_Peer, _Download] = {}
        self._ended: _Ended | None = None
        self._handlers = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
        }

    @property
    def items(self) -> list[MissionItem]:
        """The stored mission."""
        return self.stores[MISSION_TYPE_MISSION]

    @items.setter
    def items(self, items: list[MissionItem]) -> None:
        self.stores[MISSION_TYPE_MISSION] = list(items)

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    def handle(self, msg: mavlink.MAVLink_message, addr: Hashable) -> bool:
        """Consume a mission-protocol message addressed to us; False for anything else (including
        MISSION_SET_CURRENT, which belongs to whoever runs the mission)."""
        kind = msg.get_type()
        handler = self._handlers.get(kind)
        if handler is None or not self._addressed_to_us(msg):
            return False
        peer = _Peer(msg.get_srcSystem(), msg.get_srcComponent(), addr)
        mission_type = mission_type_of(msg)
        clear_all_types = kind == "MISSION_CLEAR_ALL" and mission_type == MISSION_TYPE_ALL
        if mission_type not in CHECKS and not clear_all_types:
            if kind != "MISSION_ACK":  # an ACK is never answered
                self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            return True
        handler(msg, peer)
        return True

    def poll(self) -> None:
        """Resend a request whose item is late, cancel an upload that stopped, forget idle downloads."""
        up = self._upload
        if up is None and not self._downloads:  # nothing under way: every loop turn but a few
            return
        now = self._now()
        if up is not None and now - up.last_request_t >= self._retry_timeout:
            self._retry(up)
        for peer in [p for p, d in self._downloads.items() if now - d.last_t > self._session_timeout]:
            del self._downloads[peer]

    # -- incoming messages --

    def _addressed_to_us(self, msg) -> bool:
        return (msg.target_system in (0, self._system_id)
                and msg.target_component in (0, self._component_id, _COMP_ID_MISSIONPLANNER))

    def _on_count(self, msg, peer: _Peer) -> None:
        kind = mission_type_of(msg)
        if self._upload is not None and self._upload.peer != peer:
            return self._ack(peer, mavlink.MAV_MISSION_DENIED, kind)
        self._upload = None  # a COUNT from the partner restarts its upload (e.g. our first request was lost)
        self._downloads.pop(peer, None)
        if msg.count > m.MAX_ITEMS:
            return self._ack(peer, mavlink.MAV_MISSION_NO_SPACE, kind)
        if msg.count == 0:  # the spec's other way to clear
            self._replace([], kind)
            return self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, kind)
        self._upload = _Upload(peer, msg.count, kind)
        self._request(self._upload)

    def _on_item(self, msg, peer: _Peer) -> None:
        up = self._upload
        if up is None or up.peer != peer:
            ended = self._ended
            if (ended is not None and ended.peer == peer and ended.seq == msg.seq
                    and self._now() - ended.t < self._session_timeout):
                # The partner missed the ACK that ended its upload and repeats the item: say it again.
                return self._ack(peer, ended.result, mission_type_of(msg))
            return self._ack(peer, mavlink.MAV_MISSION_DENIED if up is not None else mavlink.MAV_MISSION_ERROR,
                             mission_type_of(msg))
        if mission_type_of(msg) != up.mission_type:
            return self._end_upload(up, mavlink.MAV_MISSION_INVALID, msg.seq)
        if msg.get_type() == "MISSION_ITEM":
            up.legacy = True
        if msg.seq != up.expected:
            return self._on_wrong_item(up)
        check_one, check_all = CHECKS[up.mission_type]
        try:
            item = item_from_msg(msg)
            if check_one is not None:
                check_one(item)
        except MissionError as e:
            self._end_upload(up, e.result, msg.seq)
            return self._warn(f"{TYPE_NAMES[up.mission_type]} item {e.seq} refused: {e.reason}")  # after the ACK the client waits for
        up.received.append(item)
        up.retries = 0
        if up.expected < up.count:
            return self._request(up)
        try:
            check_all(up.received)
        except MissionError as e:
            self._end_upload(up, e.result, msg.seq)
            return self._warn(f"{TYPE_NAMES[up.mission_type]} item {e.seq} refused: {e.reason}")  # after the ACK the client waits for
        self._end_upload(up, mavlink.MAV_MISSION_ACCEPTED, msg.seq, accepted=up.received)

    def _on_wrong_item(self, up: _Upload) -> None:
        # A duplicate or out-of-order item means the partner has not seen our latest request, unless that
        # request went out so recently that the item crossed it on the wire. Re-requesting then would draw
        # a second copy of every later item (each extra request is answered), so leave it to the timer.
        if self._now() - up.last_request_t >= self._retry_timeout / 2:
            self._retry(up)

    def _on_request_list(self, msg, peer: _Peer) -> None:
        if self._upload is not None and self._upload.peer == peer:
            self._upload = None  # the partner has given up its upload; it is not listening for an ACK
        kind = mission_type_of(msg)
        snapshot = tuple(self.stores[kind])
        if snapshot:
            self._downloads[peer] = _Download(snapshot, kind, self._now())
        else:
            self._downloads.pop(peer, None)
        self._send(mavlink.MAVLink_mission_count_message(peer.sysid, peer.compid, len(snapshot), kind), peer.addr)

    def _on_request(self, msg, peer: _Peer) -> None:
        kind = mission_type_of(msg)
        session = self._downloads.get(peer)
        if session is not None and session.mission_type != kind:
            session = None
        if session is not None:
            session.last_t = self._now()
        # Without a session (it timed out, or the client skipped REQUEST_LIST) answer from the stored
        # mission, as ArduPilot does: harmless, since reading changes nothing.
        items = session.items if session is not None else tuple(self.stores[kind])
        if not 0 <= msg.seq < len(items):
            self._downloads.pop(peer, None)
            return self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, kind)
        to_msg = item_to_msg if msg.get_type() == "MISSION_REQUEST_INT" else item_to_legacy_msg
        self._send(to_msg(items[msg.seq], peer.sysid, peer.compid, kind), peer.addr)

    def _on_ack(self, msg, peer: _Peer) -> None:
        up = self._upload
        if up is not None and up.peer == peer:
            if msg.type == mavlink.MAV_MISSION_UNSUPPORTED and not up.legacy:
                up.legacy = True  # the partner does not know MISSION_REQUEST_INT; ask the old way
                self._request(up)
            else:
                self._upload = None  # the partner cancelled its upload
            return
        self._downloads.pop(peer, None)  # the client ends its download, whatever result it reports

    def _on_clear_all(self, msg, peer: _Peer) -> None:
        mission_type = mission_type_of(msg)
        if self._upload is not None and self._upload.peer != peer:
            return self._ack(peer, mavlink.MAV_MISSION_DENIED, mission_type)
        self._upload = None
        for kind in (CHECKS if mission_type == MISSION_TYPE_ALL else (mission_type,)):
            self._replace([], kind)
        self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)

    # -- outgoing --

    def _request(self, up: _Upload) -> None:
        cls = mavlink.MAVLink_mission_request_message if up.legacy else mavlink.MAVLink_mission_request_int_message
        self._send(cls(up.peer.sysid, up.peer.compid, up.expected, up.mission_type), up.peer.addr)
        up.last_request_t = self._now()

    def _retry(self, up: _Upload) -> None:
        if up.retries >= self._max_retries:
            return self._end_upload(up, mavlink.MAV_MISSION_OPERATION_CANCELLED, up.expected)
        up.retries += 1
        self._request(up)

    def _end_upload(self, up: _Upload, result: int, seq: int,
                    accepted: list[MissionItem] | None = None) -> None:
        self._upload = None
        self._ended = _Ended(up.peer, seq, result, self._now())
        if accepted is not None:
            # before the ACK: a client may send MISSION_START as soon as it has it
            self._replace(accepted, up.mission_type)
        self._ack(up.peer, result, up.mission_type)

    def _replace(self, items: list[MissionItem], mission_type: int) -> None:
        self.stores[mission_type] = list(items)
        if self._on_accepted is not None:
            self._on_accepted(list(items), mission_type)

    def _ack(self, peer: _Peer, result: int, mission_type: int = MISSION_TYPE_MISSION) -> None:
        self._send(mavlink.MAVLink_mission_ack_message(peer.sysid, peer.compid, result, mission_type), peer.addr)
