"""MCAP flight log: every bus topic as a JSON channel, stamped with simulation time.

Layout (DESIGN.md, "MCAP log (contract)"): one channel per topic, message encoding "json", one
"jsonschema" schema per message dataclass (named after it, e.g. "VehicleState"), log_time =
publish_time = sim time in ns, a metadata record "quadpilot" right after the header.

The writer is foxglove-sdk's (Rust, the `mcap` crate; about a third of the Python writer's cost per
message), in a context of the log's own, so that nothing else logged through foxglove (the live view)
lands in the file. It writes the header's library as "foxglove-sdk-python/<version> ...".

Crash safety: MCAP buffers messages in memory until a chunk is written, so a SIGKILL loses the open
chunk. The chunk is therefore closed and handed to the OS at least once per `flush_period_s` of sim
time (checked on every write; a chunk is cut after the first message at or past the period) and of wall time (a background thread, which also covers a stalled
loop that publishes nothing). Data handed to the OS survives the death of the process; it is not
fsync'ed, so a power cut may still lose it. `autopilot.logging.reader.read_log` reads such a file.
"""

from __future__ import annotations

import atexit
import json
import math
import operator
import os
import threading
import time
from typing import Any, Callable, Mapping

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from autopilot.logging.schema import _field_names, json_schema, to_json_bytes

METADATA_NAME = "quadpilot"
# Topics that are not logged: the navigator's horizon is /reference plus what follows it (and the
# NMPC's own prediction is /nmpc/prediction), the active plan is an object (drawn as /navigator/path).
NOT_LOGGED = frozenset({"/reference/horizon", "/navigator/plan"})
# Topics published every sensor step but logged only when something besides their time changed.
LOGGED_ON_CHANGE = frozenset({"/vehicle/status"})

MAX_PENDING = 1024  # messages queued before a write drains them itself (a caller that never drains)
# Sim times outside [0, _MAX_T) s cannot be an MCAP uint64 ns timestamp (or are NaN); such a message
# is logged at the previous message's time rather than raising inside someone's publish().
_MAX_T = 1.8e10


class _Channel:
    __slots__ = ("log", "cls", "on_change")

    def __init__(self, channel: foxglove.Channel, cls: type | str, on_change: bool = False) -> None:
        # log(data, t_ns): publish_time = log_time, sequence 1, 2, ... The Rust channel's own: the
        # Python wrapper's checks of what it is given cost half as much again per message.
        self.log = channel.base.log
        self.cls = cls
        self.on_change = on_change  # a LOGGED_ON_CHANGE topic's (attach())


class FlightLog:
    """Writes message dataclasses from `autopilot.msgs` to an MCAP file.

    Thread-safe. Use as a context manager or call `close()`; a log left open is closed at interpreter
    exit. Writes after `close()` are dropped silently, because a bus keeps calling its subscribers
    during shutdown and has no unsubscribe.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, str] | None = None,
        *,
        flush_period_s: float = 1.0,
        chunk_size: int = 4 * 1024 * 1024,
    ) -> None:
        """Create (truncate) `path` and write the header and the "quadpilot" metadata record.

        `metadata` values are converted with str(). `chunk_size` (bytes, uncompressed) only bounds
        a chunk's size; chunks are normally cut by the flush period first.
        """
        self.path = os.fspath(path)
        self._period = float(flush_period_s)
        self._period_ns = round(self._period * 1e9)
        self._context = foxglove.Context()
        # zstd level 1: a fifth less time per message than the default level 3, in files no larger
        # (the raw frames' noise does not compress either way); no zstd threads: the cores run the loop
        options = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=chunk_size, profile="",
                                   compression_level=1, compression_threads=0)
        self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._context,
                                          writer_options=options)
        try:
            self._writer.write_metadata(METADATA_NAME, {str(k): str(v) for k, v in (metadata or {}).items()})
            self._writer.flush()  # header and metadata on disk before the first message
        except BaseException:
            self._writer.close()
            raise

        self._lock = threading.Lock()
        self._closed = False
        self._channels: dict[str, _Channel] = {}
        self._schemas: dict[type, foxglove.Schema] = {}
        self._named_schemas: dict[str, foxglove.Schema] = {}  # schemas of json_channel topics, by name
        self._last_t_ns = 0  # of the latest message handed to the writer
        self._dirty = False  # messages in the open chunk
        # What was logged since the last drain, in order, encoded then (drain): (topic, message) from
        # attach(), whose channel and change are judged at the drain; (channel, message) from write();
        # (channel, t_ns, bytes or (encode, arg)) from write_encoded() and write_later(). Times become
        # ns at the drain. One list for the log's life: attach(), write_encoded() and write_later()
        # append to it without the lock (list.append is atomic), the drain removes what it took.
        self._pending: list[tuple] = []
        self._last_recorded: dict[str, tuple] = {}  # LOGGED_ON_CHANGE topics: what was last logged
        # The sim-time schedule is in integer ns so that float round-off in t cannot postpone a
        # flush by a sample. Starting at -1: the first message is flushed at once, so even a log
        # killed within its first second holds the schema, the channel and a message.
        self._next_flush_ns = -1
        self._drained = False  # drain() has been called: the chunks are cut there
        self._flush_t = self._flush_time()
        self._last_flush_wall = time.monotonic()

        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="flight-log-flush", daemon=True)
        self._flusher.start()
        atexit.register(self.close)

    # --- writing (hot path) ------------------------------------------------------------------

    def write(self, topic: str, msg: Any) -> None:
        """Log one message dataclass on `topic`, at log_time = publish_time = msg.t (s) in ns.

        The first message of a topic registers its channel (and its type's schema). Raises TypeError
        if `msg` is not a message dataclass or a topic's type changes. The message is encoded later
        (`drain`): messages are immutable, and the autopilot's loop drains once it has answered
        the simulator's step, so that encoding overlaps the simulator's work instead of adding to it.
        """
        with self._lock:
            if self._closed:
                return
            self._add_locked((self._channel_of(topic, msg), msg), msg.t)

    def json_channel(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> Any:
        """Register `topic` for messages that the caller encodes itself (`write_encoded`), with
        its own JSON Schema under `schema_name` (e.g. a Foxglove well-known schema). Returns the
        handle to write with; registering a topic again returns the same handle."""
        with self._lock:
            ch = self._channels.get(topic)
            if ch is not None:
                if ch.cls is not schema_name:
                    raise TypeError(f"topic {topic!r} is already registered with another schema")
                return ch
            known = self._named_schemas.get(schema_name)
            if known is None:
                known = self._named_schemas[schema_name] = _schema(schema_name, schema)
            # The schema name stands in for the class: write() refuses such a topic.
            ch = _Channel(self._channel(topic, known), schema_name)
            self._channels[topic] = ch
            return ch

    def write_encoded(self, channel: Any, t_ns: int, *data: bytes) -> None:
        """Log JSON bytes already encoded for a `json_channel` at log_time = publish_time = t_ns, one
        message per argument (the frames of a datagram: one lock for all).

        The hot path of adapters that format their messages directly; t_ns must come from
        `time_ns` so that the time inside a message and its log_time agree."""
        if self._closed:
            return
        t = t_ns * 1e-9
        for item in data:
            self._queue((channel, t_ns, item), t)

    def write_later(self, channel: Any, t_ns: int, encode: Any, arg: Any) -> None:
        """write_encoded() of the messages encode(arg) gives (a list of JSON bytes), called at the next
        drain: a hot path's formatting done once the step is answered, in the same place in the log.
        encode runs under the log's lock (it must not write to the log), on either thread that drains."""
        if not self._closed:
            self._queue((channel, t_ns, (encode, arg)), t_ns * 1e-9)

    @staticmethod
    def time_ns(t: float) -> int | None:
        """Sim time t (s) as an MCAP timestamp in ns, or None if it cannot be one (NaN, < 0)."""
        return round(t * 1e9) if 0.0 <= t < _MAX_T else None

    def _add_locked(self, entry: tuple, t: float) -> None:
        """Queue an entry of sim time t (s); drain if its chunk is due or the queue is full."""
        self._pending.append(entry)
        if t >= self._flush_t or len(self._pending) >= MAX_PENDING:
            self._drain_locked()

    def _queue(self, entry: tuple, t: float) -> None:
        """Queue an entry of sim time t (s) without the lock (list.append is atomic); drain if its
        chunk is due or the queue is full."""
        pending = self._pending
        pending.append(entry)
        if t >= self._flush_t or len(pending) >= MAX_PENDING:
            self._drain_due()

    def _drain_due(self) -> None:
        """A queued entry's chunk is due or the queue is full: drain now (a caller that never drains
        has it on disk too)."""
        with self._lock:
            if not self._closed:
                self._drain_locked()

    def drain(self) -> None:
        """Encode and hand the queued messages to the MCAP writer (into the open chunk), closing the
        chunk on the sim-time schedule: after the first message at or past `flush_period_s` from the
        last flush, as if each had been written when it was logged.

        From a caller's first drain on, publications no longer cut a due chunk themselves: its drains
        do (the loop's, once a step is answered), in the same place in the file."""
        with self._lock:
            if not self._closed:
                self._drained = True
                self._flush_t = math.inf
                self._drain_locked()

    def _drain_locked(self) -> None:
        pending = self._pending
        if not pending:
            return
        taken = pending[:]
        del pending[:len(taken)]  # what was appended meanwhile (another thread) stays for the next drain
        last, channels, due = self._last_t_ns, self._channels, self._next_flush_ns
        # The message encoded last and its bytes: the truth configuration publishes one state on
        # /vehicle/truth and on /estimator/state. Within one drain only, so it is what encoding each
        # would give (both are encoded here, now).
        encoded_msg, encoded = None, b""
        logged = False  # since the last cut: the chunk is dirty
        error = None  # a publication this log cannot take (not a message dataclass, a topic's type changed)
        for entry in taken:
            ch = entry[0]
            if type(ch) is str:  # (topic, message) from attach(): its channel and change judged here
                msg = entry[1]
                ch = channels.get(ch)
                if ch is None or ch.cls is not type(msg) or ch.on_change:
                    try:
                        ch = self._judge(entry[0], msg)
                    except TypeError as exc:  # said once the rest is logged
                        error = error or exc
                        continue
                    if ch is None:  # unchanged
                        continue
            elif len(entry) == 2:  # (channel, message) from write()
                msg = entry[1]
            else:  # (channel, t_ns, bytes or (encode, arg)) from write_encoded() and write_later()
                t_ns, item = entry[1], entry[2]
                if t_ns > last:
                    last = t_ns
                if type(item) is bytes:
                    ch.log(item, t_ns)
                else:  # write_later's
                    log = ch.log
                    for data in item[0](item[1]):
                        log(data, t_ns)
                if t_ns >= due:
                    due, logged = self._cut_locked(last), False
                else:
                    logged = True
                continue
            t = msg.t
            if 0.0 <= t < _MAX_T:  # else at the previous message's time
                last = round(t * 1e9)
            if msg is not encoded_msg:
                encoded_msg, encoded = msg, to_json_bytes(msg)
            ch.log(encoded, last)
            if last >= due:
                due, logged = self._cut_locked(last), False
            else:
                logged = True
        self._last_t_ns = last
        if logged:
            self._dirty = True
        if error is not None:
            raise error

    def _cut_locked(self, last_t_ns: int) -> int:
        """The drain's cut of a due chunk after a message at last_t_ns; the next cut's time."""
        self._last_t_ns = last_t_ns
        self._dirty = True
        self._cut_chunk()
        return self._next_flush_ns

    def _judge(self, topic: str, msg: Any) -> _Channel | None:
        """The channel of an attach() entry whose topic is new, changed type or is logged on change:
        None if it is unchanged; TypeError if the type changed."""
        if topic in LOGGED_ON_CHANGE:  # judged before the type, as a message of another type changes it
            key = (type(msg), _change_key(type(msg))(msg))
            if self._last_recorded.get(topic) == key:
                return None
            self._last_recorded[topic] = key
        return self._channel_of(topic, msg)

    def attach(self, bus: Any) -> None:
        """Log the topics published on `bus` (an `autopilot.bus.Bus`) from now on: all but NOT_LOGGED,
        and LOGGED_ON_CHANGE ones when they change. A publication only queues the message: which
        channel, whether it changed, its encoding are the drain's."""
        pending = self._pending
        append = pending.append

        def record(topic: str, msg: Any) -> None:  # _queue inlined: every publication comes here
            if topic not in NOT_LOGGED and not self._closed:
                append((topic, msg))
                if msg.t >= self._flush_t or len(pending) >= MAX_PENDING:
                    self._drain_due()

        bus.subscribe_all(record)

    def _channel_of(self, topic: str, msg: Any) -> _Channel:
        """`topic`'s channel for `msg`, registered with its first message; TypeError if the type changed."""
        ch = self._channels.get(topic)
        if ch is None:
            return self._register(topic, type(msg))
        if ch.cls is not type(msg):
            raise TypeError(
                f"topic {topic!r} carries {getattr(ch.cls, '__name__', ch.cls)}, got {type(msg).__name__}"
            )
        return ch

    def _register(self, topic: str, cls: type) -> _Channel:
        known = self._schemas.get(cls)
        if known is None:
            known = self._schemas[cls] = _schema(cls.__name__, json_schema(cls))
        ch = _Channel(self._channel(topic, known), cls, topic in LOGGED_ON_CHANGE)
        self._channels[topic] = ch
        return ch

    def _channel(self, topic: str, schema: foxglove.Schema) -> foxglove.Channel:
        return foxglove.Channel(topic, message_encoding="json", schema=schema, context=self._context)

    # --- other records ------------------------------------------------------------------------

    def add_attachment(
        self, name: str, data: bytes, media_type: str = "application/octet-stream"
    ) -> None:
        """Store a file (mission plan, config, ...) in the log, at the latest message's sim time."""
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: flight log is closed")
            self._flush_locked()  # keep file order = time order: earlier messages go first (drains)
            self._writer.attach(log_time=self._last_t_ns, create_time=time.time_ns(), name=name,
                                media_type=media_type, data=bytes(data))
            self._writer.flush()

    # --- flushing -------------------------------------------------------------------------------

    def flush(self) -> None:
        """Write the open chunk and hand everything to the OS now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._drain_locked()
        self._cut_chunk()

    def _cut_chunk(self) -> None:
        if self._dirty:
            self._writer.flush()  # closes the chunk and hands it to the OS
            self._dirty = False
        self._next_flush_ns = self._last_t_ns + self._period_ns
        self._flush_t = self._flush_time()
        self._last_flush_wall = time.monotonic()

    def _flush_time(self) -> float:
        """The sim time (s) at which a publication drains, the chunk being due: below it no message
        reaches _next_flush_ns (compared in s, not converted to ns); never once the caller drains."""
        return math.inf if self._drained else (self._next_flush_ns - 1) * 1e-9

    def _flush_loop(self) -> None:
        """Wall-clock flusher: runs once a period has passed without a flush."""
        while not self._stop.wait(max(0.0, self._last_flush_wall + self._period - time.monotonic())):
            with self._lock:
                if self._closed:
                    return
                # A write may have flushed while this thread waited for the lock
                if time.monotonic() >= self._last_flush_wall + self._period:
                    self._flush_locked()

    # --- closing --------------------------------------------------------------------------------

    def close(self) -> None:
        """Write the last chunk, the summary and the footer, and close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._drain_locked()
            finally:
                self._closed = True
                self._writer.close()  # a complete file even if the drain found a message it cannot log
        self._stop.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join()
        atexit.unregister(self.close)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_CHANGE_KEYS: dict[type, Callable[[Any], Any]] = {}


def _change_key(cls: type) -> Callable[[Any], Any]:
    """What a LOGGED_ON_CHANGE message is judged by: its fields but t, read at once (attrgetter)."""
    key = _CHANGE_KEYS.get(cls)
    if key is None:
        names = [n for n in _field_names(cls) if n != "t"]
        key = _CHANGE_KEYS[cls] = operator.attrgetter(*names) if names else type
    return key


def _schema(name: str, schema: Mapping[str, Any]) -> foxglove.Schema:
    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema, separators=(",", ":")).encode())
