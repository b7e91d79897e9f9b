"""MAVLink 2 endpoints on plain sockets: UdpLink (receive from anyone, reply to the sender) and
TcpLink (one connection: as a client that retries until its peer listens, or as a server that
accepts one peer), both with the same interface, so the simulator link runs over either as PX4's does.

pymavlink's mavutil connections neither report who sent a message nor survive garbage well, so these
keep the socket themselves. UDP parses each datagram with a fresh parser: a malformed datagram (or a
frame split by a bad peer) can cost only itself, never the messages after it. TCP is a stream: one
parser per connection resynchronises on the next start byte after garbage.

The hot path, a lockstep step's frames, skips pymavlink's generic code both ways: the unsigned MAVLink 2
frames of known messages are decoded and packed with per-message layouts worked out once from
pymavlink's own tables (the same message objects, the same bytes: tests/test_link_parsing.py), the CRC
in Rust (fastcrc); everything else (MAVLink 1, signed, damaged, text fields) goes through pymavlink.
A reader of fields only (SimLink) asks for Views: the same fields, no message object; a datagram of a
shape the link has read before (a step's frames, the same ones step after step) is checked against it
and unpacked in one pass (_Shape). Both links send a step's messages in one write.

`Waiter` is how a lockstep peer waits for the other's answer (see its docstring).

`tap`, if set, sees the raw traffic: tap(direction, msg, data, addr) with direction "rx" or "tx"
and the exact frame bytes for each message sent, tap.frames("rx", msgs, addr, run) for the messages of
each read (`run`: the bytes of the read's leading frames, which the layouts decoded; the others' are
msg.get_msgbuf()), tap.frames("tx", (), addr, run) for the frames of payloads sent (send_payloads),
and tap("rx", None, data, addr) for a received datagram that held no valid frame
(logging/mavlink_log.py records both links this way; the link itself stays free of logging).
"""

from __future__ import annotations

import inspect
import operator
import os
import select
import socket
import struct
import time
from typing import Callable

import fastcrc

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

Address = tuple[str, int]
MAX_DATAGRAM = 65535
SEND_DATAGRAM_MAX = 1472  # frames sent per datagram, in bytes: one Ethernet frame's UDP payload, no IP fragments
CONNECT_TIMEOUT_S = 0.5
SPIN_S = 0.002  # Waiter: how long a lockstep peer's answer is polled for before the wait blocks
QUICKACK = getattr(socket, "TCP_QUICKACK", None)  # Linux only
QUICKACK_GAP_S = 0.1  # TcpLink: two reads this close with no answer between: a peer that writes a step in pieces
_V2_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_V2_HEAD = struct.Struct("<7B3s")  # the same header to pack, the message id as the wire's 3 bytes (one pack a frame)
_MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2
_CRC = struct.Struct("<H")
_crc16 = fastcrc.crc16.mcrf4xx  # MAVLink's X.25 CRC, as pymavlink computes it with fastcrc


class _Layout:
    """One message type's decoding, worked out once: what pymavlink's MAVLink.decode() does per frame."""

    __slots__ = ("cls", "unpack", "unpack_from", "size", "extra", "names", "build", "fields", "direct", "state",
                 "payload", "encode", "wire_id", "view")

    def __init__(self, cls):
        self.cls, self.unpack, self.unpack_from, self.size = cls, cls.unpacker.unpack, cls.unpacker.unpack_from, cls.unpacker.size
        self.extra = bytes((cls.crc_extra,))
        lengths = cls.lengths
        # (index into the unpacked tuple, array length or 1) in the constructor's argument order
        self.fields = [(sum(lengths[:o]), lengths[o]) for o in cls.orders]
        # Without text (which its constructor decodes) a message's state is made directly: the
        # constructor's (`s`, below) and the fields picked from the unpacked tuple, by an expression
        # made once: {**s, "time_usec": t[0], "q": list(t[1:5]), ...}.
        self.direct = "char" not in "".join(cls.fieldtypes)
        self.names = tuple(cls.fieldnames)
        picks = ", ".join(f"{name!r}: t[{i}]" if n == 1 else f"{name!r}: list(t[{i}:{i + n}])"
                          for name, (i, n) in zip(self.names, self.fields))
        self.build = eval(f"lambda t, s: {{**s, {picks}}}")  # noqa: S307 (our own text, from pymavlink's tables)
        # and the other way, as the class's pack() does: the payload in wire order
        wire = ", ".join(f"m.{name}" if n == 1 else ", ".join(f"m.{name}[{k}]" for k in range(n))
                         for name, n in zip(cls.ordered_fieldnames, lengths))
        self.payload = eval(f"lambda m, pack=cls.unpacker.pack: pack({wire})")  # noqa: S307
        # and from the constructor's arguments (its names, order and defaults), for Encoder: the
        # payload as it goes on the wire, trailing zeros cut as MAVLink 2 does (not the first byte)
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        args = ", ".join(p.name if p.default is p.empty else f"{p.name}=_D[{i}]" for i, p in enumerate(params))
        wire = ", ".join(name if n == 1 else ", ".join(f"{name}[{k}]" for k in range(n))
                         for name, n in zip(cls.ordered_fieldnames, lengths))
        self.encode = eval(f'lambda {args}: _pack({wire}).rstrip(b"\\x00") or b"\\x00"',  # noqa: S307
                           {"_pack": cls.unpacker.pack, "_D": [p.default for p in params]})
        self.wire_id = cls.id.to_bytes(3, "little")  # as the header carries it
        self.view = _view_class(cls, self.names, self.fields) if self.direct else None
        # What the constructor sets besides the fields (type, field list, instance field...): copied
        # into each decoded message instead of running the constructor per frame.
        state = self.cls(*self._args(self.unpack(bytes(self.size)))).__dict__
        self.state = {k: v for k, v in state.items() if k not in self.names}

    def _args(self, t: tuple) -> list:
        args = [t[i] if n == 1 or isinstance(t[i], bytes) else list(t[i:i + n]) for i, n in self.fields]
        return [a.rstrip(b"\x00") if isinstance(a, bytes) else a for a in args]


class View(tuple):
    """A received message's fields, read as a pymavlink message's (msg.time_usec, msg.get_type()): the
    unpacked payload itself, each field a property of the message's own View class. What receive(
    views=True) gives for the frames the fast path decodes, instead of message objects, which carry
    their header, bytes and a dict of fields: the third of the cost a reader of fields needs. No
    header (get_srcSystem(), get_seq()...) and no bytes (the tap has them): anything that needs
    more receives pymavlink's messages."""

    __slots__ = ()
    msgname = ""
    _id = -1
    _fieldnames: list = []

    def get_type(self) -> str:
        return self.msgname

    def get_msgId(self) -> int:  # noqa: N802 (pymavlink's name)
        return self._id

    def get_fieldnames(self) -> list:
        return self._fieldnames


def _view_class(cls, names: tuple, fields: list) -> type:
    """The View class of a message class: its fields (index into the unpacked tuple, array length)."""
    attrs = {"__slots__": (), "msgname": cls.msgname, "_id": cls.id, "_fieldnames": list(names)}
    for name, (i, n) in zip(names, fields):
        attrs[name] = property(operator.itemgetter(i) if n == 1 else lambda v, i=i, n=n: list(v[i:i + n]))
    return type(f"{cls.msgname}_view", (View,), attrs)


_LAYOUTS: dict[int, _Layout] = {}


def _layout(msgid: int) -> _Layout | None:
    layout = _LAYOUTS.get(msgid)
    if layout is None and msgid in mavlink.mavlink_map:
        layout = _LAYOUTS[msgid] = _Layout(mavlink.mavlink_map[msgid])
    return layout


def _frame_at(data: bytes, at: int) -> tuple[_Layout, tuple, int] | None:
    """(layout, header fields, end) of the unsigned MAVLink 2 frame of a known message at data[at:],
    its CRC checked; None for anything else (MAVLink 1, signed, unknown id, cut short, bad CRC), which
    pymavlink's own parser then handles."""
    if len(data) - at < 12:
        return None
    head = _V2_HEADER.unpack_from(data, at)  # magic, len, incompat, compat, seq, sysid, compid, msgid
    end = at + 12 + head[1]
    if head[0] != _MAGIC_V2 or head[2] != 0 or end > len(data):
        return None
    msgid = head[7] | (head[8] << 16)
    layout = _LAYOUTS.get(msgid) or _layout(msgid)
    if layout is None or _crc16(data[at + 1:end - 2] + layout.extra) != data[end - 2] | (data[end - 1] << 8):
        return None
    return layout, head, end


def _unpacked(layout: _Layout, data: bytes, at: int, mlen: int) -> tuple:
    """The payload's fields of the frame at data[at:], the trailing zeros cut on the wire put back."""
    if mlen >= layout.size:
        return layout.unpack_from(data, at + 10)
    return layout.unpack(data[at + 10:at + 10 + mlen] + bytes(layout.size - mlen))


def _message(layout: _Layout, data: bytes, at: int, head: tuple, end: int) -> mavlink.MAVLink_message:
    """The message object pymavlink's decode() gives for the checked frame at data[at:end]."""
    _, mlen, incompat, compat, seq, sysid, compid, low, high = head
    frame = bytearray(data[at:end])
    t = _unpacked(layout, data, at, mlen)
    if layout.direct:
        msg = layout.cls.__new__(layout.cls)
        msg.__dict__ = state = layout.build(t, layout.state)  # the constructor's _signed = False included
    else:
        msg = layout.cls(*layout._args(t))
        state = msg.__dict__
        state["_signed"] = False
    state["_msgbuf"] = frame
    state["_payload"] = frame[10:-2]
    state["_crc"] = frame[-2] | (frame[-1] << 8)
    state["_header"] = mavlink.MAVLink_header(low | (high << 16), incompat, compat, mlen, seq, sysid, compid)
    return msg


def _decode_v2(data: bytes, at: int) -> tuple[mavlink.MAVLink_message, int] | None:
    """The unsigned MAVLink 2 frame of a known message at data[at:] (see _frame_at), and where the
    next begins. Gives the same message object pymavlink's decode() does."""
    checked = _frame_at(data, at)
    if checked is None:
        return None
    layout, head, end = checked
    return _message(layout, data, at, head, end), end


def pack(msg: mavlink.MAVLink_message, packer: mavlink.MAVLink) -> bytes:
    """msg.pack(packer) (the same bytes and message state) with the precompiled layout, and the
    packer's sequence number advanced, as MAVLink.send() does; signing or text fields: pymavlink's."""
    msgid = type(msg).id  # the class's: some messages have a field named id
    layout = _LAYOUTS.get(msgid) or _layout(msgid)
    if layout is None or not layout.direct or packer.signing.sign_outgoing:
        seq = packer.seq
        frame = msg.pack(packer)
        packer.seq = (seq + 1) % 256
        return frame
    payload = layout.payload(msg).rstrip(b"\x00") or b"\x00"  # MAVLink 2 cuts trailing zeros (not the first byte)
    seq, sysid, compid = packer.seq, packer.srcSystem, packer.srcComponent
    packer.seq = (seq + 1) % 256
    frame, crc = _frame(layout, payload, seq, sysid, compid)
    state = msg.__dict__
    state["_header"] = mavlink.MAVLink_header(msgid, 0, 0, len(payload), seq, sysid, compid)
    state["_payload"], state["_msgbuf"], state["_crc"] = payload, bytearray(frame), crc
    return frame


def _frame(layout: _Layout, payload: bytes, seq: int, sysid: int, compid: int) -> tuple[bytes, int]:
    """The unsigned MAVLink 2 frame of a payload (trailing zeros cut), and its CRC."""
    head = _V2_HEAD.pack(_MAGIC_V2, len(payload), 0, 0, seq, sysid, compid, layout.wire_id) + payload
    crc = _crc16(head[1:] + layout.extra)
    return head + _CRC.pack(crc), crc


def _frames(payloads, packer: mavlink.MAVLink) -> list[bytes]:
    """The frames of [(Encoder, payload), ...], the packer's sequence number advanced over them."""
    if packer.signing.sign_outgoing:
        return [encoder.frame(payload, packer) for encoder, payload in payloads]
    seq, sysid, compid = packer.seq, packer.srcSystem, packer.srcComponent
    frames = []
    for encoder, payload in payloads:
        frames.append(_frame(encoder.layout, payload, seq, sysid, compid)[0])
        seq = (seq + 1) % 256
    packer.seq = seq
    return frames


class Encoder:
    """One message type's frames straight from its field values, without a message object:
    `encoder.payload(...)` takes the message class's constructor arguments (names, order, defaults)
    and gives the payload its pack() puts on the wire; a link's `send_payloads` frames them with its
    packer. The same bytes as pack() of the message (tests/test_link_parsing.py), at a fraction of
    the cost: what the simulator sends every lockstep step. Messages with text fields have none."""

    def __init__(self, cls: type[mavlink.MAVLink_message]):
        self.layout = _layout(cls.id)
        if self.layout is None or self.layout.cls is not cls or not self.layout.direct:
            raise ValueError(f"{cls.__name__} has text fields or is not in the dialect: pack it with pymavlink")
        self.payload = self.layout.encode

    def frame(self, payload: bytes, packer: mavlink.MAVLink) -> bytes:
        """The payload's frame from `packer` (its sequence number advanced; signed if it signs)."""
        layout = self.layout
        if packer.signing.sign_outgoing:  # pymavlink signs: the message object, back from its payload
            return pack(layout.cls(*layout._args(layout.unpack(payload.ljust(layout.size, b"\x00")))), packer)
        seq = packer.seq
        packer.seq = (seq + 1) % 256
        return _frame(layout, payload, seq, packer.srcSystem, packer.srcComponent)[0]


def _decode_frames(data: bytes, out: list) -> int:
    """Appends the frames at the start of data that _decode_v2 decodes; where they stop."""
    at, n = 0, len(data)
    while at < n:
        decoded = _decode_v2(data, at)
        if decoded is None:
            break
        out.append(decoded[0])
        at = decoded[1]
    return at


class _Shape:
    """One datagram's frames, as _decode_views found them: Views all, whole, back to back. A simulator
    sends a step's frames in the same order and lengths step after step (two or three shapes a
    flight), so a later datagram of the same length is checked against this one in one call (each
    frame's magic, length, incompat flags and message id where this one had them) and its payloads
    then unpacked where they are, each CRC checked as _frame_at checks it: what passes is what
    _frame_at would pass frame by frame, the same Views. None where anything differs: the datagram
    is then decoded frame by frame."""

    __slots__ = ("header", "expected", "frames")

    def __init__(self, data: bytes, frames: list[tuple[_Layout, int, int]]):
        self.header = operator.itemgetter(*(at + i for _, at, _ in frames for i in (0, 1, 2, 7, 8, 9)))
        self.expected = self.header(data)
        self.frames = [self._frame(layout, at, end) for layout, at, end in frames]

    @staticmethod
    def _frame(layout: _Layout, at: int, end: int) -> tuple:
        """Where the frame's CRC is computed from and found, its payload's place and the zeros cut from
        it on the wire (as _unpacked puts them back), its CRC extra, View and unpacker."""
        mlen = end - at - 12
        return (at + 1, end - 2, at + 10, at + 10 + min(mlen, layout.size), bytes(max(layout.size - mlen, 0)),
                layout.extra, layout.view, layout.unpack)

    def views(self, data: bytes) -> list | None:
        if self.header(data) != self.expected:
            return None
        out = []
        for start, crc, payload, stop, zeros, extra, view, unpack in self.frames:
            if _crc16(data[start:crc] + extra) != data[crc] | (data[crc + 1] << 8):
                return None
            out.append(view(unpack(data[payload:stop] + zeros)))
        return out


SHAPES_MAX = 16  # datagram shapes a link remembers (_Shape), the first seen: hostile input cannot grow it


def _decode_views(data: bytes, out: list, shapes: dict[int, _Shape] | None = None) -> int:
    """_decode_frames() with Views for the messages without text (a lockstep step's four frames: the
    receive path's largest cost was building their message objects). `shapes`: the link's _Shapes
    by datagram length, looked up first and added to."""
    shape = shapes.get(len(data)) if shapes is not None else None
    if shape is not None and (views := shape.views(data)) is not None:
        out += views
        return len(data)
    at, frames = 0, []
    while (checked := _frame_at(data, at)) is not None:
        layout, head, end = checked
        if layout.view is None:  # text: pymavlink's message
            out.append(_message(layout, data, at, head, end))
            frames = None
        else:
            out.append(layout.view(_unpacked(layout, data, at, head[1])))
            if frames is not None:
                frames.append((layout, at, end))
        at = end
    if shapes is not None and frames and at == len(data) and shape is None and len(shapes) < SHAPES_MAX:
        shapes[at] = _Shape(data, frames)
    return at


def parse_datagram(data: bytes, views: bool = False, shapes: dict | None = None) -> list[mavlink.MAVLink_message]:
    """Every valid frame of one datagram. The frames a lockstep link carries are decoded here with
    precompiled layouts (as Views, if asked); from the first frame that is not such (or is damaged)
    on, pymavlink's robust parser takes the rest, with a fresh parser: garbage costs only its own
    datagram. `shapes`: the datagram shapes seen (views only; see _Shape)."""
    return _parse_datagram(data, views, shapes)[0]


def _parse_datagram(data: bytes, views: bool, shapes: dict | None = None) -> tuple[list, int]:
    """parse_datagram()'s messages, and where the frames the layouts decoded end."""
    out: list = []
    at = _decode_views(data, out, shapes) if views else _decode_frames(data, out)
    if at < len(data):
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        out += _parse(parser, data[at:])
    return out, at


def _received(link, msgs: list, data: bytes, at: int, addr: Address, out: list) -> None:
    """A read's messages counted, shown to the link's tap (with the bytes of the frames before `at`,
    which the layouts decoded; a read without a valid frame as its raw bytes) and added to `out`
    with their sender."""
    if not msgs:
        link.bad_datagrams += 1
    if link.tap is not None:
        if msgs:
            link.tap.frames("rx", msgs, addr, data if at == len(data) else data[:at])
        else:
            link.tap("rx", None, data, addr)
    link.received += len(msgs)
    out += [(msg, addr) for msg in msgs]


class UdpLink:
    def __init__(self, bind: Address, system_id: int = 1, component_id: int = 1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.address: Address = self.sock.getsockname()
        self._packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.received = 0
        self.sent = 0
        self.bad_datagrams = 0
        self.tap: Callable[[str, object, bytes, Address], None] | None = None
        self._shapes: dict[int, _Shape] = {}  # the datagram shapes received (views)

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def packer(self) -> mavlink.MAVLink:
        """What packs (and, with a key, signs) every frame this link sends (signing.py)."""
        return self._packer

    def receive(self, views: bool = False) -> list[tuple[mavlink.MAVLink_message, Address]]:
        """Every message waiting on the socket, with its sender; never raises on bad input. `views`:
        the fast path's messages without text as Views (see View)."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionResetError:  # ICMP port unreachable from an earlier send
                continue
            msgs, at = _parse_datagram(data, views, self._shapes)
            _received(self, msgs, data, at, addr, out)

    def send(self, msg: mavlink.MAVLink_message, addr: Address | None) -> None:
        self.send_all((msg,), addr)

    def send_all(self, msgs, addr: Address | None) -> None:
        """The messages as consecutive frames of one datagram, or of as few as SEND_DATAGRAM_MAX allows
        (a lockstep step's messages, the telemetry due at once: one wake-up of the receiver instead
        of one per message; MAVLink receivers parse every frame of a datagram)."""
        if addr is None:  # no peer yet
            return
        # pack() advances the sequence number: without that every frame is seq 0 and no receiver (QGC's
        # link quality, the log review) can count losses.
        self._send_frames([pack(msg, self._packer) for msg in msgs], msgs, addr)

    def send_payloads(self, payloads, addr: Address | None) -> None:
        """send_all() for messages given as [(Encoder, payload), ...] (a simulator step's)."""
        if addr is None:
            return
        self._send_frames(_frames(payloads, self._packer), None, addr)

    def _send_frames(self, frames: list, msgs, addr: Address) -> None:
        try:
            start = 0
            while start < len(frames):  # as many whole frames per datagram as one Ethernet frame holds
                end, size = start + 1, len(frames[start])
                while end < len(frames) and size + len(frames[end]) <= SEND_DATAGRAM_MAX:
                    size += len(frames[end])
                    end += 1
                self.sock.sendto(frames[start] if end == start + 1 else b"".join(frames[start:end]), addr)
                self.sent += end - start
                start = end
        except OSError:  # nobody listening there (yet): UDP is fire and forget
            return
        _tap_sent(self.tap, frames, msgs, addr)

    def close(self) -> None:
        self.sock.close()


def _tap_sent(tap, frames: list, msgs, addr: Address) -> None:
    """The tap's "tx" calls for frames sent; those sent as payloads (no message objects) go to it as
    one run of frames, as a read's do (tap.frames), not decoded back into messages."""
    if tap is not None:
        if msgs is None:
            tap.frames("tx", (), addr, frames[0] if len(frames) == 1 else b"".join(frames))
            return
        for msg, data in zip(msgs, frames):
            tap("tx", msg, data, addr)


def _parse(parser, data: bytes) -> list:
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:  # pymavlink raises assorted errors on hostile bytes
        msgs = []
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


class TcpLink:
    """MAVLink 2 over one TCP connection. `listen=False`: connect to `address`, retried by `maintain()`
    (at most every RETRY_S) until the peer listens, and again if it goes away; `listen=True`: bind
    `address` and accept one peer (`accept(timeout)`). Sends go to the connected peer (the address
    argument of `send` is ignored); without a connection they are dropped, as UDP would lose them."""

    RETRY_S = 0.5

    def __init__(self, address: Address, listen: bool = False, system_id: int = 1, component_id: int = 1):
        self.target = address
        self.listening = listen
        self.sock: socket.socket | None = None
        self.peer: Address | None = None
        # select() needs a descriptor while unconnected: one that never becomes readable
        self._idle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._server: socket.socket | None = None
        if listen:
            self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._server.bind(address)
            self._server.listen(1)
        self.address: Address = self._server.getsockname() if self._server else address
        self._packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser = None
        self.quickack = False  # each read acknowledged at once (receive())
        self._unanswered_read = None  # when the last read not answered since was
        self._next_try = 0.0
        self.connections = 0
        self.received = 0
        self.sent = 0
        self.bad_datagrams = 0  # reads that held no valid frame
        self._shapes: dict[int, _Shape] = {}  # the read shapes received (views; a step's read is its datagram)
        self.tap: Callable[[str, object, bytes, Address], None] | None = None

    @property
    def connected(self) -> bool:
        return self.sock is not None

    def fileno(self) -> int:
        return self.sock.fileno() if self.sock is not None else self._idle.fileno()

    def maintain(self) -> bool:
        """Client: try to connect if not connected (rate-limited). True when connected."""
        if self.sock is None and not self.listening and time.monotonic() >= self._next_try:
            self._next_try = time.monotonic() + self.RETRY_S
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.settimeout(CONNECT_TIMEOUT_S)
            try:
                sock.connect(self.target)
            except OSError:  # nobody listening yet
                sock.close()
                return False
            self._attach(sock, self.target)
        return self.sock is not None

    def accept(self, timeout: float | None = None) -> bool:
        """Server, not connected: wait up to `timeout` s for a peer. True when connected. While one
        is connected, no other is accepted (they wait in the backlog): none can take its place."""
        if self.sock is not None:
            return True
        self._server.settimeout(timeout)
        try:
            sock, addr = self._server.accept()
        except (TimeoutError, BlockingIOError, InterruptedError):
            return False
        self._attach(sock, addr)
        return True

    def _attach(self, sock: socket.socket, peer: Address) -> None:
        sock.settimeout(None)  # blocking sends: a frame is never half written
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # lockstep: every frame at once
        self.sock, self.peer = sock, peer
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.quickack, self._unanswered_read = False, None
        self.connections += 1

    def _drop(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = self.peer = None
        self._next_try = time.monotonic() + self.RETRY_S

    def receive(self, views: bool = False) -> list[tuple[mavlink.MAVLink_message, Address]]:
        """Every message waiting on the connection, with the peer's address; never raises on bad input.
        `views`: the fast path's messages without text as Views (see View).
        A read shorter than the buffer was all there was: no second read (a system call and an
        exception per lockstep step) to learn that; select() tells when there is more."""
        out = []
        while self.sock is not None:
            try:
                data = self.sock.recv(MAX_DATAGRAM, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                data = b""
            if not data:  # the peer closed the connection
                self._drop()
                return out
            if QUICKACK is not None:
                # Acknowledge at once, if the peer needs it: one without TCP_NODELAY (pymavlink's tcpin,
                # so RotorPy) that writes a step in pieces holds the next piece until our ACK, which
                # Linux would otherwise delay by up to 40 ms. Such a peer shows itself by a second read
                # before our answer (a lockstep peer's re-sent step comes much later); from then on
                # every read is acknowledged. Otherwise the answer carries the ACK: a QUICKACK would
                # cost a segment each way, ~1.3 us of this thread a step.
                if not self.quickack:
                    now = time.monotonic()
                    last, self._unanswered_read = self._unanswered_read, now
                    self.quickack = last is not None and now - last < QUICKACK_GAP_S
                if self.quickack:
                    self.sock.setsockopt(socket.IPPROTO_TCP, QUICKACK, 1)
            # Whole frames at the start of a read decode fast; from a frame split across reads or
            # garbage on, pymavlink's parser takes the stream until its buffer is empty again.
            msgs: list = []
            at = 0
            if self._parser.buf_len() == 0:
                at = _decode_views(data, msgs, self._shapes) if views else _decode_frames(data, msgs)
            if at < len(data):
                msgs += _parse(self._parser, data[at:])
            _received(self, msgs, data, at, self.peer, out)
            if len(data) < MAX_DATAGRAM:
                break
        return out

    def send(self, msg: mavlink.MAVLink_message, addr: Address | None = None) -> None:
        self.send_all((msg,), addr)

    def send_all(self, msgs, addr: Address | None = None) -> None:
        """The messages in one write (a lockstep step's: one segment, one wake-up of the receiver
        instead of one per message)."""
        if self.sock is not None:
            self._send_frames([pack(msg, self._packer) for msg in msgs], msgs)

    def send_payloads(self, payloads, addr: Address | None = None) -> None:
        """send_all() for messages given as [(Encoder, payload), ...] (a simulator step's)."""
        if self.sock is not None:
            self._send_frames(_frames(payloads, self._packer), None)

    def _send_frames(self, frames: list, msgs) -> None:
        try:
            self.sock.sendall(frames[0] if len(frames) == 1 else b"".join(frames))
            self.sent += len(frames)
            self._unanswered_read = None
        except OSError:
            self._drop()
            return
        _tap_sent(self.tap, frames, msgs, self.peer)

    def close(self) -> None:
        self._drop()
        self._idle.close()
        if self._server is not None:
            self._server.close()


class Waiter:
    """select() for lockstep peers, which answer each other hundreds of times a second: while the
    peer has lately answered within SPIN_S, the wait polls, yielding the core to whatever else is
    runnable, instead of sleeping. A sleeping process takes 50-150 us here to be woken (a loopback
    round trip between two Python processes: ~100 us blocking, ~10 us polling), at 400 steps a
    simulated second a fifth of the lockstep's time. Once a wait outlasts SPIN_S (a paced simulator, a
    held step, a ground station's socket) waits block until one is quick again."""

    def __init__(self, spin_s: float = SPIN_S):
        self.spin_s = spin_s
        self._quick = spin_s > 0

    @property
    def polling(self) -> bool:
        """Whether the next wait polls (its peer answered within spin_s the last time)."""
        return self._quick

    def wait(self, sources: list, timeout: float, poll: bool = True) -> list:
        """The readable ones among `sources` (anything with fileno()), within `timeout` seconds.
        `poll=False`: block even for a quick peer (one its caller knows to be paced by the wall clock,
        where a poll between its steps only spins away a core)."""
        start = time.monotonic()
        if self._quick and poll:
            end = start + min(self.spin_s, timeout)
            while True:
                ready = select.select(sources, [], [], 0)[0]
                if ready:
                    return ready
                if time.monotonic() >= end:
                    break
                os.sched_yield()
        left = timeout - (time.monotonic() - start)
        ready = select.select(sources, [], [], left)[0] if left > 0 else []
        self._quick = self.spin_s > 0 and bool(ready) and time.monotonic() - start < self.spin_s
        return ready


def parse_endpoint(text: str) -> tuple[str, Address]:
    """'tcp:HOST:PORT' or 'udp:HOST:PORT' -> (scheme, (host, port)); ValueError with the form otherwise."""
    scheme, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("tcp", "udp") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"a simulator link is tcp:HOST:PORT or udp:HOST:PORT, not {text!r}")
    return scheme, (host, int(port))
