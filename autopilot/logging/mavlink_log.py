"""Raw MAVLink of a link into the flight log: one JSON channel per link, the type in each message.

`MavlinkRecorder` is a `UdpLink.tap`. Each frame that crossed the link becomes one `MavlinkFrame` on
/mavlink/<link> (e.g. /mavlink/sim, /mavlink/gcs), stamped with the autopilot's sim time: the header
fields to count, filter and spot losses by (name, msgid, sysid, compid, seq), and the exact bytes on
the wire in base64, so a flight can be replayed or parsed again at protocol level:

    from pymavlink.dialects.v20 import common
    msg = common.MAVLink(None).parse_char(base64.b64decode(record["frame"]))

A received datagram that held no valid frame is kept too, as name "BAD_DATA" with msgid -1.

Frames are not decoded into fields here: formatting the header costs ~1 us, while pymavlink's
to_dict plus JSON costs ~16 us per message, and this runs for ~1,200 frames per simulated second.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass
from typing import Any, Callable

from autopilot.logging.schema import json_schema
from autopilot.mavlink.link import mavlink

_STATUSTEXT = mavlink.MAVLink_statustext_message
_RUN_HEADER = struct.Struct("<BBHB")  # a MAVLink 2 frame's sysid, compid, msgid (24 bit), from its 6th byte
_MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2

BAD_DATA = "BAD_DATA"
MAX_BAD_DATAGRAM = 280  # a MAVLink 2 frame's maximum: garbage beyond it says nothing more


@dataclass(frozen=True, slots=True)
class MavlinkFrame:
    """One MAVLink frame as it crossed a link (the schema of /mavlink/<link>)."""

    t: float  # s, autopilot sim time when the frame was received or sent
    direction: str  # "rx" or "tx"
    peer: str  # "host:port" it came from or went to
    name: str  # message type, e.g. "HIL_SENSOR"; "BAD_DATA" for a datagram without a valid frame
    msgid: int  # -1 for BAD_DATA
    sysid: int
    compid: int
    seq: int  # the sender's 8-bit sequence number: gaps in rx are losses
    frame: str  # base64 of the bytes on the wire


def frame_schema() -> dict:
    schema = json_schema(MavlinkFrame)
    # Tells Foxglove (and any JSON Schema reader) that the string holds bytes.
    schema["properties"]["frame"]["contentEncoding"] = "base64"
    return schema


class MavlinkRecorder:
    """A link's tap: tap(direction, msg, data, addr) per frame, tap.frames(direction, msgs, addr, run) for
    the messages of one read. `clock` gives sim time (s) for the stamps.

    A read's records are formatted at the log's next drain (FlightLog.write_later), once the step is
    answered: on the receive path the read is only stamped and queued (a step's four frames: ~2 us
    instead of ~9), its header fields read from its bytes later.

    `on_statustext(t, severity, text, source)` is told about every STATUSTEXT received, so that
    /log (foxglove.Log) shows what the simulator or a ground station said.
    """

    def __init__(self, flight_log: Any, link: str, clock: Callable[[], float],
                 on_statustext: Callable[[float, int, str, str], None] | None = None):
        self.flight_log = flight_log
        self.link = link
        self.clock = clock
        self.on_statustext = on_statustext
        self._channel = flight_log.json_channel(f"/mavlink/{link}", MavlinkFrame.__name__, frame_schema())
        self._last_t_ns = 0
        # The frames of one datagram share time, direction and peer: their record's start is made once.
        self._key: tuple | None = None
        self._t, self._t_ns = 0.0, 0
        self._prefix: bytes | None = None
        self._named: dict[int, bytes] = {}  # by message id: its '"name":...,"msgid":...,', made once
        self._heads: dict[bytes, bytes] = {}  # by a frame's sysid, compid, msgid bytes: _head()
        self._tails: dict[tuple, bytes] = {}  # by direction and peer: their part of a record's start
        self._t_key, self._t_text = None, b""  # the time of the latest start made, and its text
        self._said: list = []  # STATUSTEXTs received, told on_statustext once their records are written
        self._write = flight_log.write_encoded
        self._write_later = flight_log.write_later

    def __call__(self, direction: str, msg: Any, data: bytes, addr: tuple[str, int]) -> None:
        """One frame (data, its bytes), or msg None: a datagram without a valid frame. A frame sent is
        formatted now (the answer is out; queued for the drain it would cost the drain more than it
        saves here), from its bytes when it is what the links pack, a whole unsigned MAVLink 2 frame."""
        self._stamp(direction, addr)
        if msg is None:
            self._write(self._channel, self._t_ns, b'%s"name":"%s","msgid":-1,"sysid":0,"compid":0,"seq":0,"frame":"%s"}' % (
                self._start_now(), BAD_DATA.encode(), binascii.b2a_base64(data[:MAX_BAD_DATAGRAM], newline=False)))
            return
        if type(data) is bytes and _whole_unsigned_v2(data):
            self._write(self._channel, self._t_ns, *self._records((self._t, direction, addr, (msg,), data)))
        else:
            self._write(self._channel, self._t_ns, self._record(self._start_now(), msg, data))
        if direction == "rx" and self.on_statustext is not None and msg.get_type() == "STATUSTEXT":
            self._said.append(msg)
            self._tell()

    def frames(self, direction: str, msgs: list, addr: tuple[str, int], run: bytes = b"") -> None:
        """The messages of one read: first those of `run`, the bytes of the read's leading whole
        unsigned MAVLink 2 frames (the link's fast path; its messages need not be pymavlink's), then
        the others, each with its own bytes (msg.get_msgbuf()). As many records as calls of the
        recorder would make, formatted at the drain; a read with a STATUSTEXT now, to tell it."""
        self._stamp(direction, addr)
        if direction == "rx" and self.on_statustext is not None and _STATUSTEXT in map(type, msgs):
            self._write(self._channel, self._t_ns, *self._records((self._t, direction, addr, msgs, run)))
            self._said += [msg for msg in msgs if type(msg) is _STATUSTEXT]
            self._tell()
        else:
            self._write_later(self._channel, self._t_ns, self._records, (self._t, direction, addr, msgs, run))

    def _stamp(self, direction: str, addr: tuple[str, int]) -> None:
        t = self.clock()
        if (t, direction, addr) != self._key:
            self._key = (t, direction, addr)
            t_ns = self.flight_log.time_ns(t)
            if t_ns is None:  # keep the frame at the last good time rather than lose it
                t_ns = self._last_t_ns
                t = t_ns * 1e-9
            self._last_t_ns = self._t_ns = t_ns
            self._t = t
            self._prefix = None  # made when a record needs it

    def _start_now(self) -> bytes:
        """The start of the records of the current stamp (_stamp)."""
        if self._prefix is None:
            self._prefix = self._start(self._t, self._key[1], self._key[2])
        return self._prefix

    def _records(self, read: tuple) -> list[bytes]:
        """The records of one read (frames()'s arguments, stamped)."""
        t, direction, addr, msgs, run = read
        prefix, heads, out = self._start(t, direction, addr), self._heads, []
        at, n, k = 0, len(run), 0
        while at < n:  # each frame's header from its bytes: seq, then sysid, compid, msgid (_head)
            end = at + 12 + run[at + 1]
            head = heads.get(run[at + 5:at + 10]) or self._head(run[at + 5:at + 10])
            out.append(_line(prefix, head, run[at + 4], run[at:end]))
            at, k = end, k + 1
        out += [self._record(prefix, msg, msg.get_msgbuf()) for msg in msgs[k:]]
        return out

    def _start(self, t: float, direction: str, addr: tuple[str, int]) -> bytes:
        """What the records of frames that crossed together begin with; a step's reads and sends share
        their time's text."""
        if not (t == self._t_key and type(t) is float and t):  # equal but written apart: 0.0, -0.0; 1, 1.0
            self._t_key, self._t_text = t, b'{"t":%r,' % t
        tail = self._tails.get((direction, addr))
        if tail is None:
            tail = self._tails[(direction, addr)] = ('"direction":"%s","peer":"%s:%d",' % (
                direction, addr[0], addr[1])).encode()
        return self._t_text + tail

    def _head(self, key: bytes) -> bytes:
        """A record's fields from its name to its seq's key, for a frame's sysid, compid and msgid bytes."""
        sysid, compid, low, high = _RUN_HEADER.unpack(key)
        msgid = low | (high << 16)
        named = self._named.get(msgid) or self._name(msgid, mavlink.mavlink_map[msgid].msgname)
        head = self._heads[key] = _head_text(named, sysid, compid)
        return head

    def _record(self, prefix: bytes, msg: Any, data: bytes) -> bytes:
        msgid = msg.get_msgId()
        named = self._named.get(msgid) or self._name(msgid, msg.get_type())
        return _line(prefix, _head_text(named, msg.get_srcSystem(), msg.get_srcComponent()), msg.get_seq(), data)

    def _name(self, msgid: int, name: str) -> bytes:
        named = self._named[msgid] = b'"name":"%s","msgid":%d,' % (name.encode(), msgid)
        return named

    def _tell(self) -> None:
        for msg in self._said:
            text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
            self.on_statustext(self._t, int(msg.severity), text.rstrip("\x00"),
                               f"{self.link}:{msg.get_srcSystem()}/{msg.get_srcComponent()}")
        self._said.clear()


def _whole_unsigned_v2(data: bytes) -> bool:
    """data is one whole unsigned MAVLink 2 frame (what frames()'s run holds)."""
    return len(data) > 11 and data[0] == _MAGIC_V2 and not data[2] and len(data) == 12 + data[1]


def _head_text(named: bytes, sysid: int, compid: int) -> bytes:
    """A record's fields from its name to its seq's key."""
    return b'%s"sysid":%d,"compid":%d,"seq":' % (named, sysid, compid)


def _line(prefix: bytes, head: bytes, seq: int, frame: bytes) -> bytes:
    """One frame's record: its stamp's start, its head (_head_text), its seq, its bytes."""
    return b'%s%s%d,"frame":"%s"}' % (prefix, head, seq, binascii.b2a_base64(frame, newline=False))
