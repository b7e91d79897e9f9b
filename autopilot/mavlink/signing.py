"""MAVLink 2 message signing on the ground-station link, as PX4's (docs.px4.io, mavlink/message_signing).

No key: every message is accepted and nothing is signed. With a key (from `--signing-key FILE`, or
set by SETUP_SIGNING), everything sent is signed and a received message is dropped and counted unless
it carries a valid signature with a timestamp newer than the last one of its stream (link id, system,
component); only PX4's allowlist (HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION) passes unsigned.

SETUP_SIGNING is taken unsigned only while no key is set; once one is, it must be signed with that key
(an all-zero key and timestamp turns signing off); never while armed. The key file is PX4's layout
(32-byte key, then the timestamp, uint64 little-endian, in 10 us units since 2015-01-01), mode 0600;
its timestamp is written when a key is set and at shutdown; after a restart a new stream must be newer
than it, so that no frame accepted before the restart is taken again.

The link's own packer (pymavlink's MAVLink object) signs and keeps the stream timestamps.
"""

from __future__ import annotations

import hashlib
import os
import struct
import time
from pathlib import Path
from typing import Callable

from autopilot.mavlink.link import mavlink
from autopilot.param_store import replace_file

KEY_FILE_NAME = "mavlink-signing-key.bin"  # PX4's name for it
_KEY_FILE = struct.Struct("<32sQ")
EPOCH_2015 = 1420070400  # the signing timestamp's epoch, Unix time
SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # link id, 6-byte timestamp, 6-byte signature
ALLOWED_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS,
                              mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink.MAVLINK_MSG_ID_COLLISION})
REASONS = {"unsigned": "unsigned", "bad_signature": "with a wrong signature", "replayed": "replayed (old timestamp)"}


class SigningKeyError(ValueError):
    pass


def wall_timestamp(now: float | None = None) -> int:
    """The signing timestamp of the wall clock: 10 us units since 2015-01-01."""
    return int((max(time.time() if now is None else now, EPOCH_2015) - EPOCH_2015) * 100_000)


def load_key(path: str | Path) -> tuple[bytes, int] | None:
    """(key, timestamp) of a key file; None if the file says signing is off (all zero)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror or exc}") from None
    if len(data) != _KEY_FILE.size:
        raise SigningKeyError(f"signing key {path}: {len(data)} bytes, not {_KEY_FILE.size} "
                              "(a 32-byte key and an 8-byte timestamp, PX4's mavlink-signing-key.bin)")
    key, timestamp = _KEY_FILE.unpack(data)
    return None if key == bytes(32) and timestamp == 0 else (key, timestamp)


def save_key(path: str | Path, key: bytes, timestamp: int) -> None:
    """Write the key file, readable by its owner only (0600; a new folder 0700)."""
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    replace_file(path, _KEY_FILE.pack(key, timestamp))  # a crash mid-write must not leave half a key


def create_key(path: str | Path) -> bytes:
    key = os.urandom(32)
    save_key(path, key, wall_timestamp())
    return key


def signature_valid(key: bytes, frame: bytes) -> bool:
    """MAVLink 2's signature: the first 6 bytes of SHA-256(key + the frame up to the signature)."""
    return hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def is_signed(frame: bytes) -> bool:
    return (len(frame) > SIGNATURE_LEN + 12 and frame[0] == mavlink.PROTOCOL_MARKER_V2
            and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED))


class Signing:
    """The signing state of one link. `packer`: the link's pymavlink MAVLink object (it signs what the
    link sends); `path`: where the key is kept (None: in memory only); say(level, text) reports."""

    def __init__(self, packer, path: str | Path | None, say: Callable[[str, str], None] = lambda *_: None,
                 clock: Callable[[], float] = time.time):
        self.packer, self.path, self.say, self._clock = packer, path, say, clock
        self.dropped = dict.fromkeys(REASONS, 0)
        self._floor = 0  # a new stream's first timestamp must be above this (the key file's timestamp)
        self._key = None
        stored = load_key(path) if path is not None and Path(path).exists() else None
        if stored is not None:
            self._set(*stored, floor=stored[1])

    @property
    def active(self) -> bool:
        return self._key is not None

    def _set(self, key: bytes | None, timestamp: int, floor: int = 0) -> None:
        s = self.packer.signing
        self._key, self._floor = key, floor
        s.secret_key, s.sign_outgoing = key, key is not None
        s.timestamp = max(timestamp + 1, wall_timestamp(self._clock()))
        s.stream_timestamps = {}

    def tick(self) -> None:
        """Outgoing timestamps keep up with the wall clock (pymavlink adds only 1 per frame): a
        receiver takes a new stream only if it is at most a minute behind its own clock."""
        if self._key is not None:
            s = self.packer.signing
            s.timestamp = max(s.timestamp, wall_timestamp(self._clock()))

    def accept(self, msg) -> bool:
        """Whether a received message may be acted on; a dropped one is counted (and reported at the
        1st, 10th, 100th, ... of its kind)."""
        if self._key is None:
            return True
        frame = bytes(msg.get_msgbuf())
        reason = self._check(frame, msg)
        if reason is None or msg.get_msgId() in ALLOWED_UNSIGNED:
            return True
        n = self.dropped[reason] = self.dropped[reason] + 1
        if n in (1, 10, 100, 1000, 10000, 100000):
            self.say("warning", f"Signing: {n} message{'s' * (n > 1)} {REASONS[reason]} dropped "
                                f"(last {msg.get_type()} from system {msg.get_srcSystem()})")
        return False

    def _check(self, frame: bytes, msg) -> str | None:
        if not is_signed(frame):
            return "unsigned"
        # The signature first: pymavlink's check_signature records a stream's timestamp before it
        # checks the signature, so a forged frame with a future timestamp would lock the stream out.
        if not signature_valid(self._key, frame):
            return "bad_signature"
        stream = (frame[-13], msg.get_srcSystem(), msg.get_srcComponent())
        if stream not in self.packer.signing.stream_timestamps:
            timestamp = int.from_bytes(frame[-12:-6], "little")
            if timestamp <= self._floor:  # from before the key file's timestamp: a replay across a restart
                return "replayed"
        return None if self.packer.check_signature(bytearray(frame), *stream[1:]) else "replayed"

    def setup(self, msg, armed: bool) -> None:
        """SETUP_SIGNING addressed to us (when a key is set, it arrives here only if signed with it)."""
        if armed:
            self.say("warning", "Signing: SETUP_SIGNING refused while armed")
            return
        key, timestamp = bytes(msg.secret_key), int(msg.initial_timestamp)
        if key == bytes(32) and timestamp == 0:
            if self._key is not None:
                self._set(None, 0)
                self._save(bytes(32), 0)
                self.say("warning", "Signing: off, unsigned messages accepted")
            return
        self._set(key, timestamp)
        self._save(key, self.packer.signing.timestamp)
        where = f"kept in {self.path}" if self.path is not None else "in memory only: no parameter file"
        self.say("info", f"Signing: key set ({where}); unsigned messages are dropped")

    def _save(self, key: bytes, timestamp: int) -> None:
        if self.path is not None:
            save_key(self.path, key, timestamp)

    def close(self) -> None:
        """At shutdown: the timestamp reached goes to the key file (PX4 does so too)."""
        if self._key is not None:
            self._save(self._key, max(self.packer.signing.timestamp, wall_timestamp(self._clock())))
