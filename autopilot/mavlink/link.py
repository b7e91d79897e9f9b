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
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

Address = tuple[str, int]
MAX_DATAGRAM = 65535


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
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises assorted errors on hostile bytes
                msgs = []
            msgs = [m for m in msgs if m.get_type() != "BAD_DATA"]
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
        data = msg.pack(self._packer)
        # pack() stamps the sequence number but only MAVLink.send() advances it; without this every
        # frame is seq 0 and no receiver (QGC's link quality, the log review) can count losses.
        self._packer.seq = (self._packer.seq + 1) % 256
        try:
            self.sock.sendto(data, addr)
            self.sent += 1
        except OSError:  # nobody listening there (yet): UDP is fire and forget
            return
        if self.tap is not None:
            self.tap("tx", msg, data, addr)

    def close(self) -> None:
        self.sock.close()
