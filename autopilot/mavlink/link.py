"""A MAVLink 2 endpoint on a plain UDP socket: receive from anyone, reply to the sender.

pymavlink's mavutil udpin connection neither reports who sent a message nor survives garbage well,
so this keeps the socket itself and parses each datagram with a fresh parser: a malformed datagram
(or a frame split by a bad peer) can cost only itself, never the messages after it.

`tap`, if set, sees the raw traffic: tap(direction, msg, data, addr) with direction "rx" or "tx",
the exact frame bytes, and msg None for a received datagram that held no valid frame (the logger
records both links this way; the link itself stays free of logging).
"""

from __future__ import annotations

import os
import socket
import struct
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

Address = tuple[str, int]
MAX_DATAGRAM = 65535
_V2_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_CRC = struct.Struct("<H")


class _Layout:
    """One message type's decoding, worked out once: what pymavlink's MAVLink.decode() does per frame."""

    __slots__ = ("cls", "unpack", "size", "crc_extra", "fields", "plain")

    def __init__(self, cls):
        self.cls, self.unpack, self.size, self.crc_extra = cls, cls.unpacker.unpack, cls.unpacker.size, cls.crc_extra
        lengths = cls.lengths
        # (index into the unpacked tuple, array length or 1) in the constructor's argument order
        self.fields = [(sum(lengths[:o]), lengths[o]) for o in cls.orders]
        self.plain = all(n == 1 for n in lengths) and "char" not in "".join(cls.fieldtypes)


_LAYOUTS: dict[int, _Layout] = {}


def _layout(msgid: int) -> _Layout | None:
    layout = _LAYOUTS.get(msgid)
    if layout is None and msgid in mavlink.mavlink_map:
        layout = _LAYOUTS[msgid] = _Layout(mavlink.mavlink_map[msgid])
    return layout


def _decode_v2(data: bytes, at: int) -> tuple[mavlink.MAVLink_message, int] | None:
    """The unsigned MAVLink 2 frame of a known message at data[at:], and where the next begins;
    None for anything else (MAVLink 1, signed, unknown id, cut short, bad CRC), which pymavlink's own
    parser then handles as before. Gives the same message object pymavlink's decode() does."""
    if len(data) - at < 12:
        return None
    magic, mlen, incompat, compat, seq, sysid, compid, low, high = _V2_HEADER.unpack_from(data, at)
    end = at + 12 + mlen
    if magic != mavlink.PROTOCOL_MARKER_V2 or incompat != 0 or end > len(data):
        return None
    msgid = low | (high << 16)
    layout = _layout(msgid)
    if layout is None:
        return None
    frame = bytearray(data[at:end])
    crc = _CRC.unpack_from(frame, 10 + mlen)[0]
    if mavlink.x25crc(frame[1:10 + mlen] + bytes((layout.crc_extra,))).crc != crc:
        return None
    payload = frame[10:10 + mlen]
    body = payload if mlen >= layout.size else payload + bytes(layout.size - mlen)  # trailing zeros cut
    t = layout.unpack(body[:layout.size])
    if layout.plain:
        args = [t[i] for i, _ in layout.fields]
    else:
        args = [t[i] if n == 1 or isinstance(t[i], bytes) else list(t[i:i + n]) for i, n in layout.fields]
        args = [a.rstrip(b"\x00") if isinstance(a, bytes) else a for a in args]
    msg = layout.cls(*args)
    msg._signed = False
    msg._msgbuf = frame
    msg._payload = payload
    msg._crc = crc
    msg._header = mavlink.MAVLink_header(msgid, incompat, compat, mlen, seq, sysid, compid)
    return msg, end


def parse_datagram(data: bytes) -> list[mavlink.MAVLink_message]:
    """Every valid frame of one datagram. The frames a lockstep link carries are decoded here with
    precompiled layouts; from the first frame that is not such (or is damaged) on, pymavlink's
    robust parser takes the rest, with a fresh parser: garbage costs only its own datagram."""
    out = []
    at = 0
    while at < len(data):
        decoded = _decode_v2(data, at)
        if decoded is None:
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            try:
                out += [m for m in parser.parse_buffer(data[at:]) or [] if m.get_type() != "BAD_DATA"]
            except Exception:  # pymavlink raises assorted errors on hostile bytes
                pass
            break
        out.append(decoded[0])
        at = decoded[1]
    return out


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

    def fileno(self) -> int:
        return self.sock.fileno()

    def receive(self) -> list[tuple[mavlink.MAVLink_message, Address]]:
        """Every message waiting on the socket, with its sender; never raises on bad input."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionResetError:  # ICMP port unreachable from an earlier send
                continue
            msgs = parse_datagram(data)
            if not msgs:
                self.bad_datagrams += 1
            tap = self.tap
            if tap is not None:
                for msg in msgs:
                    tap("rx", msg, msg.get_msgbuf(), addr)
                if not msgs:
                    tap("rx", None, data, addr)
            for msg in msgs:
                self.received += 1
                out.append((msg, addr))

    def send(self, msg: mavlink.MAVLink_message, addr: Address) -> None:
        self.send_all((msg,), addr)

    def send_all(self, msgs, addr: Address) -> None:
        """The messages as consecutive frames of one datagram (a lockstep step's messages: one
        wake-up of the receiver instead of one per message; MAVLink receivers parse every frame
        of a datagram)."""
        frames = []
        for msg in msgs:
            frames.append(msg.pack(self._packer))
            # pack() stamps the sequence number but only MAVLink.send() advances it; without this every
            # frame is seq 0 and no receiver (QGC's link quality, the log review) can count losses.
            self._packer.seq = (self._packer.seq + 1) % 256
        try:
            self.sock.sendto(frames[0] if len(frames) == 1 else b"".join(frames), addr)
            self.sent += len(frames)
        except OSError:  # nobody listening there (yet): UDP is fire and forget
            return
        if self.tap is not None:
            for msg, data in zip(msgs, frames):
                self.tap("tx", msg, data, addr)

    def close(self) -> None:
        self.sock.close()
