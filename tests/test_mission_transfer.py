"""Mission transfer: the autopilot's MissionServer against a pymavlink ground station.

Two layers: the state machine alone with a fake clock (exact resend/timeout behaviour), and the server on
a real loopback UDP socket in a thread, driven by `mission_client` or by hand-written protocol exchanges.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time

import pytest

os.environ["MAVLINK20"] = "1"  # before mavutil is imported, so that it speaks MAVLink 2
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # another test module imported mavutil first
    mavutil.set_dialect(mavutil.current_dialect)

from autopilot import mission as m  # noqa: E402
from autopilot.mavlink.mission_transfer import (  # noqa: E402
    MissionServer, item_from_msg, item_to_legacy_msg, item_to_msg,
)
from autopilot.mission import MissionItem  # noqa: E402
from sitl.ground.mission_client import (  # noqa: E402
    MissionTransferError, clear_mission, download_mission, upload_mission,
)

REL = m.FRAME_GLOBAL_RELATIVE_ALT_INT
NAN = math.nan
RETRY = 0.05  # server re-request interval in these tests
RETRIES = 3


def wp(seq: int, lat: float = 47.3977, lon: float = 8.5456, alt: float = 20.0, **kw) -> MissionItem:
    return MissionItem(seq, kw.pop("frame", REL), kw.pop("command", m.NAV_WAYPOINT),
                       x=round(lat * 1e7), y=round(lon * 1e7), z=alt, **kw)


MISSION = [
    MissionItem(0, REL, m.NAV_TAKEOFF, param1=0.0, z=10.0),
    wp(1, param1=2.0, param2=0.5, param4=NAN),
    MissionItem(2, m.FRAME_MISSION, m.DO_CHANGE_SPEED, param1=1.0, param2=5.0, param3=-1.0, param4=0.0),
    wp(3, 47.3978, 8.5457, 25.0),
    MissionItem(4, REL, m.NAV_RETURN_TO_LAUNCH),
]
OLD = [wp(0, 47.0, 8.0, 30.0)]


def same(a: list[MissionItem], b: list[MissionItem]) -> bool:
    """Equality with NaN == NaN: unset params must come back unset."""
    def key(item):
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in vars(item).values())
    return [key(i) for i in a] == [key(i) for i in b]


# --- the state machine with a fake clock -----------------------------------------------------------

class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


GCS_TX = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
OTHER_TX = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)


def wire(msg, tx=GCS_TX):
    """`msg` as the server gets it: packed by a GCS and decoded (float32 fields, source ids)."""
    rx = mavlink.MAVLink(None, 1, 1)
    (decoded,) = rx.parse_buffer(msg.pack(tx))
    return decoded


class Bench:
    def __init__(self, **kw):
        self.clock = Clock()
        self.sent: list[tuple[object, object]] = []
        self.accepted: list[list[MissionItem]] = []
        kw.setdefault("retry_timeout", 0.25)
        kw.setdefault("max_retries", 5)
        self.server = MissionServer(lambda msg, addr: self.sent.append((msg, addr)), self.clock,
                                    lambda items, kind: self.accepted.append(items), **kw)

    def feed(self, msg, addr="gcs", tx=GCS_TX) -> bool:
        return self.server.handle(wire(msg, tx), addr)

    def take(self) -> list[tuple[str, int | None, object]]:
        """What the server sent since last time, as (type, seq or ACK result, address)."""
        out = [(msg.get_type(), getattr(msg, "seq", getattr(msg, "type", None)), addr) for msg, addr in self.sent]
        self.sent.clear()
        return out


def count(n, mission_type=0):
    return mavlink.MAVLink_mission_count_message(1, 1, n, mission_type)


def item(i: MissionItem):
    return item_to_msg(i, 1, 1)


def test_upload_step_by_step():
    b = Bench()
    assert b.feed(count(2))
    assert b.take() == [("MISSION_REQUEST_INT", 0, "gcs")]
    b.feed(item(MISSION[0]))
    b.feed(item(MISSION[1]))
    assert b.take() == [("MISSION_REQUEST_INT", 1, "gcs"), ("MISSION_ACK", m.ACCEPTED, "gcs")]
    assert same(b.server.items, MISSION[:2]) and len(b.accepted) == 1


def test_replies_target_the_sender_ids():
    b = Bench()
    b.feed(count(1))
    (msg, _), = b.sent
    assert (msg.target_system, msg.target_component, msg.mission_type) == (255, 190, 0)


def test_item_timeout_resends_then_cancels():
    b = Bench(retry_timeout=0.25, max_retries=5)
    b.server.items = list(OLD)
    b.feed(count(3))
    b.feed(item(MISSION[0]))
    b.take()
    b.clock.t += 0.2
    b.server.poll()
    assert b.take() == []  # not yet late
    resent = []
    for _ in range(10):
        b.clock.t += 0.25
        b.server.poll()
        resent += b.take()
    assert resent == [("MISSION_REQUEST_INT", 1, "gcs")] * 5 + [("MISSION_ACK", m.OPERATION_CANCELLED, "gcs")]
    assert not b.server.uploading and same(b.server.items, OLD) and b.accepted == []


def test_item_resets_retry_count():
    b = Bench(retry_timeout=0.25, max_retries=2)
    b.feed(count(3))
    for i in range(3):  # two resends before each item: never more than max_retries in a row
        for _ in range(2):
            b.clock.t += 0.25
            b.server.poll()
        b.feed(item(MISSION[i]))
    assert b.take()[-1] == ("MISSION_ACK", m.ACCEPTED, "gcs")


def test_wrong_item_rerequests_unless_it_crossed_our_request():
    b = Bench(retry_timeout=0.25)
    b.feed(count(3))
    b.feed(item(MISSION[0]))
    b.take()
    b.feed(item(MISSION[0]))  # duplicate straight after our request for 1: crossed on the wire
    assert b.take() == []
    b.clock.t += 0.15
    b.feed(item(MISSION[0]))  # still a duplicate later on: our request for 1 was lost
    assert b.take() == [("MISSION_REQUEST_INT", 1, "gcs")]
    b.clock.t += 0.15
    b.feed(item(MISSION[2]))  # out of order: dropped, 1 asked for again
    assert b.take() == [("MISSION_REQUEST_INT", 1, "gcs")]
    b.feed(item(MISSION[1]))
    b.feed(item(MISSION[2]))
    assert b.take() == [("MISSION_REQUEST_INT", 2, "gcs"), ("MISSION_ACK", m.ACCEPTED, "gcs")]
    assert same(b.server.items, MISSION[:3])


def test_repeated_final_item_gets_the_final_ack_again():
    b = Bench()
    b.feed(count(1))
    b.feed(item(MISSION[0]))
    b.take()
    b.feed(item(MISSION[0]))  # the GCS missed our ACK and resends its last item
    assert b.take() == [("MISSION_ACK", m.ACCEPTED, "gcs")]
    assert len(b.accepted) == 1  # acknowledged again, not stored again


def test_item_without_upload_is_an_error():
    b = Bench()
    b.feed(item(MISSION[0]))
    assert b.take() == [("MISSION_ACK", m.ERROR, "gcs")]


def test_new_count_from_partner_restarts():
    b = Bench()
    b.feed(count(3))
    b.feed(item(MISSION[0]))
    b.feed(count(1))
    b.feed(item(wp(0, 47.1, 8.1)))
    assert b.take()[-1] == ("MISSION_ACK", m.ACCEPTED, "gcs")
    assert same(b.server.items, [wp(0, 47.1, 8.1)])


def test_other_partner_denied_while_uploading():
    b = Bench()
    b.feed(count(2))
    b.take()
    b.feed(count(1), addr="other", tx=OTHER_TX)
    b.feed(mavlink.MAVLink_mission_clear_all_message(1, 1, 0), addr="other", tx=OTHER_TX)
    b.feed(item(MISSION[0]), addr="other", tx=OTHER_TX)
    assert b.take() == [("MISSION_ACK", m.DENIED, "other")] * 3
    b.feed(item(MISSION[0]))
    b.feed(item(MISSION[1]))
    assert b.take()[-1] == ("MISSION_ACK", m.ACCEPTED, "gcs")


def test_same_ids_from_another_address_are_another_partner():
    b = Bench()
    b.feed(count(2), addr=("127.0.0.1", 1000))
    b.take()
    b.feed(count(1), addr=("127.0.0.1", 2000))  # a second pymavlink script, same default ids
    assert b.take() == [("MISSION_ACK", m.DENIED, ("127.0.0.1", 2000))]


def test_ack_from_partner_cancels_upload():
    b = Bench()
    b.server.items = list(OLD)
    b.feed(count(2))
    b.feed(item(MISSION[0]))
    b.take()
    b.feed(mavlink.MAVLink_mission_ack_message(1, 1, m.OPERATION_CANCELLED, 0))
    assert b.take() == [] and not b.server.uploading and same(b.server.items, OLD)
    b.clock.t += 10
    b.server.poll()
    assert b.take() == []  # nothing resent for a cancelled upload


def test_legacy_client_gets_legacy_requests():
    b = Bench()
    b.feed(count(2))
    b.take()
    b.feed(item_to_legacy_msg(MISSION[0], 1, 1))
    b.feed(item_to_legacy_msg(MISSION[1], 1, 1))
    assert b.take() == [("MISSION_REQUEST", 1, "gcs"), ("MISSION_ACK", m.ACCEPTED, "gcs")]


def test_unsupported_ack_switches_to_legacy_requests():
    b = Bench()
    b.feed(count(1))
    b.take()
    b.feed(mavlink.MAVLink_mission_ack_message(1, 1, m.UNSUPPORTED, 0))  # "what is MISSION_REQUEST_INT?"
    assert b.take() == [("MISSION_REQUEST", 0, "gcs")]


def test_clear_all_and_mission_type_all():
    b = Bench()
    b.server.items = list(OLD)
    b.feed(mavlink.MAVLink_mission_clear_all_message(1, 1, 255))
    (ack, _), = b.sent
    assert (ack.type, ack.mission_type) == (m.ACCEPTED, 255) and b.server.items == []
    assert b.accepted == [[], [], []]  # mission, fence and rally


FENCE, RALLY = mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY
CIRCLE = wp(0, command=mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, param1=30.0, frame=m.FRAME_GLOBAL_INT)


def test_fence_and_rally_have_their_own_stores_and_acks_are_never_answered():
    b = Bench()
    b.server.items = list(OLD)
    b.feed(count(1, mission_type=FENCE))
    (req, _), = b.sent
    assert (req.get_type(), req.seq, req.mission_type) == ("MISSION_REQUEST_INT", 0, FENCE)
    b.sent.clear()
    b.feed(item_to_msg(CIRCLE, 1, 1, FENCE))
    (ack, _), = b.sent
    assert (ack.type, ack.mission_type) == (m.ACCEPTED, FENCE)
    assert same(b.server.stores[FENCE], [CIRCLE]) and same(b.server.items, OLD)
    assert len(b.accepted) == 1 and same(b.accepted[0], [CIRCLE])
    b.sent.clear()
    b.feed(mavlink.MAVLink_mission_request_list_message(1, 1, FENCE))
    b.feed(mavlink.MAVLink_mission_request_int_message(1, 1, 0, FENCE))
    (n, _), (back, _) = b.sent
    assert (n.count, n.mission_type, back.command, back.param1, back.mission_type) == (1, FENCE, CIRCLE.command,
                                                                                       30.0, FENCE)
    b.sent.clear()
    b.feed(mavlink.MAVLink_mission_clear_all_message(1, 1, FENCE))
    b.feed(mavlink.MAVLink_mission_ack_message(1, 1, m.ACCEPTED, FENCE))
    (ack, _), = b.sent
    assert (ack.type, ack.mission_type) == (m.ACCEPTED, FENCE)
    assert b.server.stores[FENCE] == [] and same(b.server.items, OLD)


@pytest.mark.parametrize("items, mission_type, result", [
    ([wp(0, command=mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1=3.0),
      wp(1, 47.4, 8.55, command=mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1=3.0)],
     FENCE, m.INVALID_PARAM1),  # a triangle of two vertices
    ([wp(0, command=mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, param1=-5.0)], FENCE, m.INVALID_PARAM1),
    ([wp(0)], FENCE, m.UNSUPPORTED),  # a waypoint is no fence
    ([wp(0)], RALLY, m.UNSUPPORTED),
    ([MissionItem(0, REL, mavlink.MAV_CMD_NAV_RALLY_POINT, z=10.0)], RALLY, mavlink.MAV_MISSION_INVALID_PARAM5_X),
])
def test_bad_fence_and_rally_lists_are_refused_and_keep_the_stored_one(items, mission_type, result):
    b = Bench()
    b.server.stores[mission_type] = [CIRCLE] if mission_type == FENCE else []
    before = list(b.server.stores[mission_type])
    b.feed(count(len(items), mission_type))
    for i in items:
        b.feed(item_to_msg(i, 1, 1, mission_type))
    ack = b.sent[-1][0]
    assert (ack.get_type(), ack.type, ack.mission_type) == ("MISSION_ACK", result, mission_type)
    assert same(b.server.stores[mission_type], before) and b.accepted == []


def test_mavlink1_messages_are_of_the_mission():
    from pymavlink.dialects.v10 import common as v1  # its classes have no mission_type attribute

    b = Bench()
    tx, rx = v1.MAVLink(None, 255, 190), v1.MAVLink(None, 1, 1)
    (msg,) = rx.parse_buffer(v1.MAVLink_mission_count_message(1, 1, 1).pack(tx))
    assert b.server.handle(msg, "gcs")
    assert b.take() == [("MISSION_REQUEST_INT", 0, "gcs")]


def test_not_ours():
    b = Bench()
    assert not b.feed(mavlink.MAVLink_mission_count_message(2, 1, 1, 0))  # another vehicle
    assert not b.feed(mavlink.MAVLink_mission_count_message(1, 50, 1, 0))  # another component
    assert b.feed(mavlink.MAVLink_mission_count_message(0, 0, 0, 0))  # broadcast
    assert b.feed(mavlink.MAVLink_mission_request_list_message(1, 190, 0))  # MISSION_PLANNER component
    assert not b.feed(mavlink.MAVLink_mission_set_current_message(1, 1, 0))
    assert not b.feed(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))


def test_download_serves_a_snapshot():
    b = Bench()
    b.server.items = list(MISSION[:2])
    b.feed(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    b.feed(count(1), addr="other", tx=OTHER_TX)  # an upload from someone else lands mid-download
    b.feed(item(wp(0, 1.0, 1.0)), addr="other", tx=OTHER_TX)
    b.take()
    b.feed(mavlink.MAVLink_mission_request_int_message(1, 1, 1, 0))
    ((msg, _),) = b.sent
    assert item_from_msg(msg) == MISSION[1]
    b.take()
    b.feed(mavlink.MAVLink_mission_request_int_message(1, 1, 2, 0))
    assert b.take() == [("MISSION_ACK", m.INVALID_SEQUENCE, "gcs")]


def test_download_of_empty_mission_is_count_zero():
    b = Bench()
    b.feed(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    assert b.take() == [("MISSION_COUNT", None, "gcs")] and b.sent == []


def test_legacy_request_answered_with_legacy_item():
    b = Bench()
    b.server.items = [wp(0, 47.3977, 8.5456)]
    b.feed(mavlink.MAVLink_mission_request_message(1, 1, 0, 0))
    ((msg, _),) = b.sent
    assert msg.get_type() == "MISSION_ITEM" and msg.frame == m.FRAME_GLOBAL_RELATIVE_ALT
    assert msg.x == pytest.approx(47.3977) and msg.y == pytest.approx(8.5456)


def test_conversions():
    for it in MISSION:
        assert same([item_from_msg(wire(item_to_msg(it, 1, 1)))], [it])
    legacy = item_from_msg(wire(item_to_legacy_msg(MISSION[1], 1, 1)))
    assert legacy.frame == m.FRAME_GLOBAL_RELATIVE_ALT  # the float message names the non-_INT frame
    # float32 degrees: a step of 3.8e-6 deg (0.4 m) at 47 deg, so within half of that
    assert abs(legacy.x - MISSION[1].x) <= 19 and abs(legacy.y - MISSION[1].y) <= 19
    with pytest.raises(m.MissionError) as e:
        item_from_msg(mavlink.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, NAN, 8.5, 10))
    assert e.value.result == m.INVALID_PARAM5_X
    huge = item_from_msg(mavlink.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, 1e30, 8.5, 10))
    assert huge.x == 2**31 - 1  # still an int32; check_item rejects it as a latitude


# --- on a real UDP socket --------------------------------------------------------------------------

class UdpServer:
    """MissionServer behind a loopback UDP socket, run in a thread the way the GCS link runs it.

    Each datagram is parsed on its own: a UDP datagram holds whole frames, and a parser that carried a
    bogus partial frame over from a garbage datagram would swallow the valid frames that follow.
    """

    def __init__(self, **kw):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.port = self.sock.getsockname()[1]
        self.tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.accepted: list[list[MissionItem]] = []
        self.server = MissionServer(self._send, time.monotonic, lambda items, kind: self.accepted.append(items),
                                    retry_timeout=RETRY, max_retries=RETRIES, **kw)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _send(self, msg, addr) -> None:
        buf = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        self.sock.sendto(buf, addr)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    data, addr = self.sock.recvfrom(65535)
                except socket.timeout:
                    data = b""
                if data:
                    parser = mavlink.MAVLink(None, 1, 1)
                    parser.robust_parsing = True  # garbage becomes BAD_DATA instead of an exception
                    for msg in parser.parse_buffer(data) or []:
                        self.server.handle(msg, addr)
                self.server.poll()
        except BaseException as e:  # surfaced by close(): a dead thread would only look like timeouts
            self.error = e

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()
        if self.error is not None:
            raise self.error


@pytest.fixture
def udp():
    server = UdpServer()
    conns = []

    def connect(source_system=255, source_component=190):
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{server.port}", source_system=source_system,
                                          source_component=source_component)
        conn.target_system, conn.target_component = 1, 1
        conns.append(conn)
        return conn

    server.connect = connect
    yield server
    for conn in conns:
        conn.close()
    server.close()


FAST = dict(timeout=1.0, retry_interval=0.1)


def expect(conn, types, timeout=1.0, where=None):
    """The next message of `types` (and matching `where`), or fail."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type=types, blocking=True, timeout=left)
        if msg is not None and (where is None or where(msg)):
            return msg
    pytest.fail(f"no {types} within {timeout} s")


def test_upload_then_download(udp):
    gcs = udp.connect()
    seen = []
    upload_mission(gcs, MISSION, progress=lambda sent, total: seen.append((sent, total)), **FAST)
    assert seen == [(i, 5) for i in range(1, 6)]
    assert same(udp.server.items, MISSION) and same(udp.accepted[-1], MISSION)
    assert same(download_mission(gcs, **FAST), MISSION)


def test_clear_and_empty_upload(udp):
    gcs = udp.connect()
    upload_mission(gcs, MISSION, **FAST)
    clear_mission(gcs, **FAST)
    assert udp.server.items == [] and download_mission(gcs, **FAST) == []
    upload_mission(gcs, MISSION, **FAST)
    upload_mission(gcs, [], **FAST)  # count 0 also clears
    assert udp.server.items == [] and udp.accepted[-1] == []


@pytest.mark.parametrize("bad, result", [
    (MissionItem(1, REL, 999, z=10.0), m.UNSUPPORTED),  # a command we cannot fly
    (wp(1, frame=1), m.UNSUPPORTED_FRAME),  # MAV_FRAME_LOCAL_NED
    (wp(1, lat=91.0), m.INVALID_PARAM5_X),
    (wp(1, alt=NAN), m.INVALID_PARAM7),
])
def test_bad_item_rejected_and_old_mission_kept(udp, bad, result):
    gcs = udp.connect()
    upload_mission(gcs, OLD, **FAST)
    with pytest.raises(MissionTransferError) as e:
        upload_mission(gcs, [MISSION[0], bad, MISSION[2]], **FAST)
    assert e.value.result == result and mavlink.enums["MAV_MISSION_RESULT"][result].name in str(e.value)
    assert same(udp.server.items, OLD) and len(udp.accepted) == 1
    assert same(download_mission(gcs, **FAST), OLD)


def test_too_many_items(udp):
    gcs = udp.connect()
    with pytest.raises(MissionTransferError, match="MAV_MISSION_NO_SPACE"):
        upload_mission(gcs, [wp(i) for i in range(m.MAX_ITEMS + 1)], **FAST)
    assert udp.server.items == [] and not udp.server.uploading


def test_client_stops_mid_transfer(udp):
    gcs = udp.connect()
    upload_mission(gcs, OLD, **FAST)
    gcs.mav.send(count(3))
    assert expect(gcs, "MISSION_REQUEST_INT").seq == 0
    gcs.mav.send(item(MISSION[0]))
    requests = []
    while (msg := expect(gcs, ["MISSION_REQUEST_INT", "MISSION_ACK"])).get_type() != "MISSION_ACK":
        requests.append(msg.seq)
    assert requests == [1] * (1 + RETRIES)  # the request, then each retry
    assert (msg.type, msg.mission_type) == (m.OPERATION_CANCELLED, 0)
    assert same(udp.server.items, OLD) and not udp.server.uploading


def test_duplicate_and_out_of_order_items(udp):
    gcs = udp.connect()
    gcs.mav.send(count(3))
    expect(gcs, "MISSION_REQUEST_INT", where=lambda r: r.seq == 0)
    gcs.mav.send(item(MISSION[0]))
    expect(gcs, "MISSION_REQUEST_INT", where=lambda r: r.seq == 1)
    gcs.mav.send(item(MISSION[0]))  # duplicate
    gcs.mav.send(item(MISSION[2]))  # out of order
    expect(gcs, "MISSION_REQUEST_INT", where=lambda r: r.seq == 1)  # asked for again, not aborted
    gcs.mav.send(item(MISSION[1]))
    expect(gcs, "MISSION_REQUEST_INT", where=lambda r: r.seq == 2)
    gcs.mav.send(item(MISSION[2]))
    ack = expect(gcs, "MISSION_ACK")
    assert ack.type == m.ACCEPTED and same(udp.server.items, MISSION[:3])


def test_other_mission_types_unsupported(udp):
    gcs = udp.connect()
    for msg in (count(3, mission_type=3), mavlink.MAVLink_mission_request_list_message(1, 1, 3)):
        gcs.mav.send(msg)
        ack = expect(gcs, "MISSION_ACK")
        assert (ack.type, ack.mission_type) == (m.UNSUPPORTED, msg.mission_type)
    assert not udp.server.uploading


def test_second_gcs_denied_while_first_uploads(udp):
    first, second = udp.connect(), udp.connect(245, 190)
    first.mav.send(count(2))
    expect(first, "MISSION_REQUEST_INT")
    with pytest.raises(MissionTransferError, match="MAV_MISSION_DENIED"):
        upload_mission(second, OLD, **FAST)
    first.mav.send(item(MISSION[0]))
    expect(first, "MISSION_REQUEST_INT", where=lambda r: r.seq == 1)
    first.mav.send(item(MISSION[1]))
    assert expect(first, "MISSION_ACK").type == m.ACCEPTED
    assert same(udp.server.items, MISSION[:2])


def test_legacy_float_upload_and_download(udp):
    gcs = udp.connect()
    # What an old client sends: non-_INT frames, degrees exactly representable in float32.
    legacy = [MissionItem(0, m.FRAME_GLOBAL_RELATIVE_ALT, m.NAV_TAKEOFF, param1=0.0, z=10.0),
              wp(1, 47.5, 8.25, 15.0, frame=m.FRAME_GLOBAL_RELATIVE_ALT)]
    gcs.mav.send(count(2))
    for i in range(2):
        req = expect(gcs, ["MISSION_REQUEST_INT", "MISSION_REQUEST"], where=lambda r, i=i: r.seq == i)
        assert req.get_type() == ("MISSION_REQUEST_INT" if i == 0 else "MISSION_REQUEST")
        gcs.mav.send(item_to_legacy_msg(legacy[i], 1, 1))
    assert expect(gcs, "MISSION_ACK").type == m.ACCEPTED
    assert same(udp.server.items, legacy)
    gcs.mav.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    assert expect(gcs, "MISSION_COUNT").count == 2
    gcs.mav.send(mavlink.MAVLink_mission_request_message(1, 1, 1, 0))
    back = expect(gcs, "MISSION_ITEM")
    assert (back.frame, back.x, back.y, back.z) == (m.FRAME_GLOBAL_RELATIVE_ALT, 47.5, 8.25, 15.0)


def test_garbage_does_not_break_the_server(udp):
    gcs = udp.connect()
    good = count(0).pack(mavlink.MAVLink(None, 255, 190))
    for junk in (b"\x00\x01 hello", bytes(range(256)), bytes([0xFD, 0xFF]) + bytes(10), good[:-3],
                 good[:-1] + bytes([good[-1] ^ 0xFF])):
        gcs.write(junk)
    upload_mission(gcs, MISSION, **FAST)
    assert same(download_mission(gcs, **FAST), MISSION)


def test_client_times_out_without_vehicle():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # a port nobody answers on
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sock.getsockname()[1]}", source_system=255)
    conn.target_system, conn.target_component = 1, 1
    try:
        start = time.monotonic()
        with pytest.raises(MissionTransferError, match="no answer") as e:
            download_mission(conn, timeout=0.3, retry_interval=0.1)
        assert e.value.result is None and time.monotonic() - start < 1.0
        sent = 0
        sock.settimeout(0.01)
        while True:
            try:
                sock.recvfrom(65535)
                sent += 1
            except socket.timeout:
                break
        assert sent >= 3  # the request, then resends
    finally:
        conn.close()
        sock.close()
