"""Ground-station side of the MAVLink mission protocol, over a pymavlink mavutil connection.

Blocking helpers for the ground station (`quadpilot gcs`, `fly`) and tests: upload, download, clear.
The vehicle is `conn.target_system` / `conn.target_component` (0 = whoever answers). Like any GCS, they
resend their last message every `retry_interval` until the vehicle answers, and give up with
MissionTransferError after `timeout` seconds without progress.

While a transfer runs, these helpers read the connection themselves: other messages that arrive during
it (heartbeats, telemetry) are consumed and dropped, as with pymavlink's own waypoint scripts.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

from pymavlink.dialects.v20 import common as mavlink

from autopilot import mission as m
from autopilot.mavlink.mission_transfer import (
    MISSION_TYPE_MISSION, item_from_msg, item_to_legacy_msg, item_to_msg, mission_type_of, result_name,
)
from autopilot.mission import MissionError, MissionItem


class MissionTransferError(RuntimeError):
    """A mission transfer failed. `result` is the MAV_MISSION_RESULT the vehicle (or we) answered with,
    None for a timeout; its name (e.g. MAV_MISSION_UNSUPPORTED) is in the message."""

    def __init__(self, message: str, result: int | None = None):
        super().__init__(message)
        self.result = result


class _Exchange:
    """One request/answer conversation with the vehicle: sends, resends, filters, times out."""

    def __init__(self, conn: Any, operation: str, timeout: float, retry_interval: float,
                 mission_type: int = MISSION_TYPE_MISSION):
        self.conn, self.operation, self.mission_type = conn, operation, mission_type
        self.timeout, self.retry_interval = timeout, retry_interval
        self.target_system, self.target_component = conn.target_system, conn.target_component
        self._last: mavlink.MAVLink_message | None = None
        self._resend_at = self._give_up_at = 0.0

    def send(self, msg: mavlink.MAVLink_message, progress: bool = True) -> None:
        """Send `msg` and make it the one resent on silence; `progress` restarts the give-up clock."""
        self.conn.mav.send(msg)
        now = time.monotonic()
        self._last, self._resend_at = msg, now + self.retry_interval
        if progress:
            self._give_up_at = now + self.timeout

    def wait(self, types: Sequence[str]) -> Any:
        """The next message of one of `types` from the vehicle to us about missions."""
        while True:
            now = time.monotonic()
            if now >= self._give_up_at:
                raise MissionTransferError(f"{self.operation}: no answer from the vehicle for {self.timeout} s")
            if now >= self._resend_at:
                self.conn.mav.send(self._last)
                self._resend_at = now + self.retry_interval
            wait = max(min(self._resend_at, self._give_up_at) - now, 0.001)
            msg = self.conn.recv_match(type=list(types), blocking=True, timeout=wait)
            if msg is not None and self._from_vehicle_to_us(msg):
                return msg

    def _from_vehicle_to_us(self, msg: Any) -> bool:
        mav = self.conn.mav
        return (self.target_system in (0, msg.get_srcSystem())
                and self.target_component in (0, msg.get_srcComponent())
                and msg.target_system in (0, mav.srcSystem)
                and msg.target_component in (0, mav.srcComponent)
                and mission_type_of(msg) == self.mission_type)

    def fail(self, what: str, result: int) -> MissionTransferError:
        return MissionTransferError(f"{self.operation}: {what}: {result_name(result)}", result)


def upload_mission(conn: Any, items: Sequence[MissionItem], timeout: float = 5.0,
                   progress: Callable[[int, int], None] | None = None, *,
                   retry_interval: float = 0.5, mission_type: int = MISSION_TYPE_MISSION) -> None:
    """Upload `items` (numbered 0..n-1) as the vehicle's mission (or its geofence or rally points, by
    `mission_type`); returns once it is ACCEPTED.

    progress(sent, total) is called as each item is first sent. Raises MissionTransferError with the
    vehicle's MISSION_ACK result (e.g. MAV_MISSION_UNSUPPORTED), or on timeout.
    """
    for i, item in enumerate(items):
        if item.seq != i:
            raise ValueError(f"item {i} has seq {item.seq}: items must be numbered 0..n-1")
    n = len(items)
    x = _Exchange(conn, "upload", timeout, retry_interval, mission_type)
    x.send(mavlink.MAVLink_mission_count_message(x.target_system, x.target_component, n, mission_type))
    sent = 0  # items sent at least once: the vehicle asks for them in order
    while True:
        msg = x.wait(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
        if msg.get_type() == "MISSION_ACK":
            if msg.type != m.ACCEPTED:
                raise x.fail("vehicle rejected the mission", msg.type)
            if sent == n:
                return
            # Before the last item an ACCEPTED is a stale ACK of an earlier transfer still in the socket
            # (or a vehicle bug, which then ends in a timeout): it does not answer this upload.
            continue
        if not 0 <= msg.seq < n:
            continue  # a request for no item of ours; the vehicle will time out and say so
        reply = (item_to_msg if msg.get_type() == "MISSION_REQUEST_INT" else item_to_legacy_msg)(
            items[msg.seq], x.target_system, x.target_component, mission_type)
        first_time = msg.seq == sent
        x.send(reply, progress=first_time)
        if first_time:
            sent += 1
            if progress is not None:
                progress(sent, n)


def download_mission(conn: Any, timeout: float = 5.0, *, retry_interval: float = 0.5,
                     mission_type: int = MISSION_TYPE_MISSION) -> list[MissionItem]:
    """The vehicle's mission (or `mission_type` list). Raises MissionTransferError on an error ACK or a timeout."""
    x = _Exchange(conn, "download", timeout, retry_interval, mission_type)
    ts, tc = x.target_system, x.target_component
    x.send(mavlink.MAVLink_mission_request_list_message(ts, tc, mission_type))
    while True:
        msg = x.wait(("MISSION_COUNT", "MISSION_ACK"))
        if msg.get_type() == "MISSION_COUNT":
            break
        if msg.type != m.ACCEPTED:  # an ACCEPTED here is stale: it answers nothing we asked
            raise x.fail("vehicle refused the download", msg.type)
    items: list[MissionItem] = []
    for seq in range(msg.count):
        x.send(mavlink.MAVLink_mission_request_int_message(ts, tc, seq, mission_type))
        while True:
            reply = x.wait(("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"))
            if reply.get_type() == "MISSION_ACK":
                if reply.type != m.ACCEPTED:
                    raise x.fail(f"vehicle aborted at item {seq}", reply.type)
                continue
            if reply.seq == seq:
                break
            # A duplicate or out-of-order item is dropped (spec); the resend timer asks again.
        try:
            items.append(item_from_msg(reply))
        except MissionError as e:
            x.send(mavlink.MAVLink_mission_ack_message(ts, tc, e.result, mission_type))
            raise x.fail(f"item {seq} unreadable ({e.reason})", e.result) from e
    # The vehicle keeps its download open until this ACK; it is not answered, so it is sent once.
    conn.mav.send(mavlink.MAVLink_mission_ack_message(ts, tc, m.ACCEPTED, mission_type))
    return items


def clear_mission(conn: Any, timeout: float = 5.0, *, retry_interval: float = 0.5,
                  mission_type: int = MISSION_TYPE_MISSION) -> None:
    """Delete the vehicle's mission (or `mission_type` list). Raises MissionTransferError on an error ACK or a timeout."""
    x = _Exchange(conn, "clear", timeout, retry_interval, mission_type)
    x.send(mavlink.MAVLink_mission_clear_all_message(x.target_system, x.target_component, mission_type))
    msg = x.wait(("MISSION_ACK",))
    if msg.type != m.ACCEPTED:
        raise x.fail("vehicle refused to clear", msg.type)
