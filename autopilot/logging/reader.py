"""Read a quadpilot MCAP flight log into Python lists and numpy arrays; needs only mcap and numpy.

A log written by `FlightLog` and cut short (SIGKILL, full disk) has no summary or footer and may end
in a partial chunk. The file is therefore always read front to back with mcap's streaming reader,
which needs neither: reading stops at the first record that cannot be read, and `Log.truncated`
says the footer was never reached. Chunk CRCs are checked, so a torn chunk is dropped whole
rather than yielding garbage. For a complete file this gives the same messages the summary would.

The records inside a chunk (nine in ten of them messages) are walked here, not by mcap: its
reader builds a Message object through a byte stream per record, which made reading a flight's
log take half as long as flying it. A message comes out as (channel id, bytes), and one on a topic
not asked for costs a slice.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Collection, Iterator

import numpy as np
import orjson
from mcap import stream_reader as mcap_stream
from mcap.exceptions import UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(Exception):
    """The file is not a readable MCAP flight log (not merely cut short)."""


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: dict[str, Any] | None  # decoded JSON Schema for "jsonschema" schemas, else None


@dataclass(frozen=True)
class LogAttachment:
    name: str
    media_type: str
    data: bytes
    log_time_ns: int


@dataclass
class Log:
    path: str
    topics: dict[str, list[dict[str, Any]]] = field(default_factory=dict)  # file (= time) order
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    attachments: list[LogAttachment] = field(default_factory=list)
    library: str = ""
    truncated: bool = False
    error: str | None = None  # why reading stopped early, when truncated
    # array()'s stacks, by topic and field, with the message list and length they were made from
    _arrays: dict[tuple[str, str], tuple[list, int, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    def array(self, topic: str, name: str) -> np.ndarray:
        """Field `name` of every message on `topic`, stacked: shape (n,) for a scalar field, (n, k)
        for a k-vector. Numbers are float64 with null as nan; all-bool fields give a bool array and
        string fields a str array. A new array each call; the stacking is done once (figures ask for
        a topic's times again and again)."""
        msgs = self.topics.get(topic)
        if msgs is None:
            raise KeyError(f"{self.path}: no topic {topic!r} (has {', '.join(sorted(self.topics))})")
        made = self._arrays.get((topic, name))
        if made is None or made[0] is not msgs or made[1] != len(msgs):
            made = self._arrays[topic, name] = (msgs, len(msgs), self._stack(topic, name, msgs))
        return made[2].copy()

    def _stack(self, topic: str, name: str, msgs: list[dict[str, Any]]) -> np.ndarray:
        try:
            values = [m[name] for m in msgs]
        except KeyError:
            raise KeyError(f"{self.path}: topic {topic!r} has no field {name!r}") from None
        if not values:
            return np.empty(0)
        types = set(map(type, values))  # JSON's: bool, int, float, str, list, dict, NoneType
        if types == {bool}:
            return np.array(values, dtype=bool)
        # Strings first: numpy would silently parse a numeric-looking string as a float
        if str in types:
            if types == {str}:
                return np.array(values, dtype=str)
            return np.array(values, dtype=object)
        try:
            return np.array(values, dtype=float)  # None -> nan, also inside vectors
        except (TypeError, ValueError):  # ragged vectors
            return np.array(values, dtype=object)


class RecordStream:
    """The records of an open MCAP file, front to back, stopping at the first one that cannot be read.

    After iterating, `truncated` says whether the footer was never reached and `error` why reading
    stopped. Raises LogError if the file does not start like MCAP (an empty file, or one cut
    inside the magic, is merely truncated). Shared by `read_log` and `recover`.
    """

    def __init__(self, f: Any, path: str, raw_messages: bool = False) -> None:
        """raw_messages: a chunk's messages come as (channel_id, data) tuples, not Message records."""
        self.path = path
        self._raw = raw_messages
        self.truncated = False
        self.error: str | None = None
        self._f = f
        head = f.read(len(MCAP_MAGIC))
        self._empty = head != MCAP_MAGIC
        if self._empty:
            if not MCAP_MAGIC.startswith(head):
                raise LogError(f"{path}: not an MCAP file (starts with {head[:8]!r})")
            self.truncated = True
            self.error = f"file ends after {len(head)} bytes"
        f.seek(0)

    def __iter__(self) -> Iterator[Any]:
        if self._empty:
            return
        # A record cannot be longer than the file; the limit stops a torn length field from making
        # the reader allocate gigabytes.
        size_limit = max(os.fstat(self._f.fileno()).st_size, 1)
        reader = _IndexSkipping if self._raw else StreamReader
        records = reader(self._f, emit_chunks=self._raw, validate_crcs=True, record_size_limit=size_limit).records
        while True:
            try:
                record = next(records)
                inner = _chunk_records(record) if self._raw and type(record) is Chunk else None
            except StopIteration:  # footer and closing magic read: the file is complete
                return
            except Exception as e:  # noqa: BLE001
                # Whatever a cut or torn record raises (EndOfFile, struct.error, a zstd or CRC error,
                # bad UTF-8...) depends on where the cut falls; all mean "the readable part ends here".
                self.truncated = True
                mod = type(e).__module__
                kind = type(e).__name__ if mod == "builtins" else f"{mod}.{type(e).__name__}"
                self.error = f"{kind}: {e}"
                return
            if inner is None:
                yield record
            else:
                yield from inner


class _IndexSkipping(StreamReader):
    """mcap's reader, leaving the message index records after each chunk unparsed (read through, so
    the data section's CRC still covers them): they index what _chunk_records walks anyway, and
    parsing their (time, offset) pairs a field at a time took as long as the messages."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


_RECORD = struct.Struct("<BQ")  # opcode, length
_CHANNEL_ID = struct.Struct("<H")
_MESSAGE_HEAD = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time


def _chunk_records(chunk: Chunk) -> list:
    """A chunk's records, whole or not at all (a CRC or parse error raises before any is given):
    messages as (channel_id, data), schemas and channels as mcap parses them."""
    # decompressed as mcap does, with the codecs it found
    if chunk.compression == "zstd":
        if mcap_stream.zstandard is None:
            raise UnsupportedCompressionError("zstandard")
        data = mcap_stream.zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        if mcap_stream.lz4 is None:
            raise UnsupportedCompressionError("lz4")
        data = mcap_stream.lz4.decompress(chunk.data)
    else:
        data = chunk.data
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=zlib.crc32(data), record=chunk)
    out, at, end = [], 0, len(data)
    head, channel_id = _RECORD.unpack_from, _CHANNEL_ID.unpack_from
    message = Opcode.MESSAGE
    while at < end:
        opcode, length = head(data, at)
        start, at = at + 9, at + 9 + length
        if at > end:
            raise struct.error(f"a record of {length} bytes runs past its chunk's end")
        if opcode == message:
            if length < _MESSAGE_HEAD:
                raise struct.error(f"a message record of {length} bytes")
            out.append((channel_id(data, start)[0], data[start + _MESSAGE_HEAD:at]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            # rare (a chunk's first use of a topic): parsed by mcap, as one record of an uncompressed chunk
            out += breakup_chunk(Chunk(compression="", data=data[start - 9:at], message_end_time=0,
                                       message_start_time=0, uncompressed_crc=0, uncompressed_size=0))
    return out


def read_log(path: str | os.PathLike[str],
             topics: Collection[str] | Callable[[str], bool] | None = None) -> Log:
    """Read every message, metadata record and attachment of the MCAP file at `path`.

    `topics`, if given (names, or a predicate on the name), limits the messages decoded to those
    topics; the channels of all are still listed. A review need not parse what it does not use.
    Never raises for a file that was cut short (sets `truncated`). Raises LogError for a file that
    is not MCAP or holds a non-JSON channel; OSError if it cannot be opened.
    """
    path = os.fspath(path)
    log = Log(path=path)
    with open(path, "rb") as f, _decoding_untracked():
        stream = RecordStream(f, path, raw_messages=True)
        wanted = topics if topics is None or callable(topics) else set(topics).__contains__
        _Decoder(log, wanted).run(stream)
    log.truncated, log.error = stream.truncated, stream.error
    return log


@contextlib.contextmanager
def _decoding_untracked() -> Iterator[None]:
    """A log decoded out of the cyclic garbage collector's way. Its messages (dicts and lists, no
    cycles) are hundreds of thousands of new objects: the collections they set off, then and later,
    scanned them again and again, at half the cost of reading a flight's log. So the collector is
    off while they are made, then they are frozen (gc.freeze: never scanned; freed by their reference
    counts as ever). A collection first leaves no garbage cycle among what is frozen with them."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was_enabled:
            gc.enable()


class _Decoder:
    def __init__(self, log: Log, topics: Callable[[str], bool] | None) -> None:
        self.log = log
        self.wanted = topics
        self.schemas: dict[int, Schema] = {}
        self.by_channel: dict[int, list[dict[str, Any]] | None] = {}

    def run(self, records: Any) -> None:
        log = self.log
        by_channel, loads = self.by_channel, orjson.loads
        for record in records:
            if type(record) is tuple or isinstance(record, Message):
                channel_id, data = record if type(record) is tuple else (record.channel_id, record.data)
                try:
                    msgs = by_channel[channel_id]
                except KeyError:
                    raise LogError(f"{log.path}: message on unknown channel {channel_id}") from None
                if msgs is None:  # a topic not asked for
                    continue
                try:
                    msgs.append(loads(data))  # 4x the standard library's speed, same values
                except ValueError as e:
                    raise LogError(f"{log.path}: undecodable JSON message: {e}") from None
            elif isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self._channel(record)
            elif isinstance(record, Metadata):
                log.metadata.setdefault(record.name, {}).update(record.metadata)
            elif isinstance(record, Attachment):
                log.attachments.append(
                    LogAttachment(record.name, record.media_type, record.data, record.log_time)
                )
            elif isinstance(record, Header):
                log.library = record.library

    def _channel(self, ch: Channel) -> None:
        log = self.log
        if ch.message_encoding != "json":
            raise LogError(
                f"{log.path}: channel {ch.topic!r} has message encoding {ch.message_encoding!r}; "
                "only JSON channels can be read"
            )
        schema = self.schemas.get(ch.schema_id)
        decoded = None
        if schema is not None and schema.encoding == "jsonschema":
            try:
                decoded = json.loads(schema.data)
            except ValueError as e:
                raise LogError(f"{log.path}: schema {schema.name!r} is not JSON: {e}") from None
        log.channels[ch.topic] = ChannelInfo(
            topic=ch.topic,
            message_encoding=ch.message_encoding,
            schema_name=schema.name if schema is not None else "",
            schema_encoding=schema.encoding if schema is not None else "",
            schema=decoded,
        )
        if self.wanted is not None and not self.wanted(ch.topic):
            self.by_channel[ch.id] = None
            return
        # Several channels may share a topic in MCAP; their messages go to one list.
        self.by_channel[ch.id] = log.topics.setdefault(ch.topic, [])
