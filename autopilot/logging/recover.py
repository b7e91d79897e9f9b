"""`quadpilot log recover IN OUT`: rewrite a log cut short (SIGKILL, full disk) as a complete MCAP.

A killed FlightLog leaves every closed chunk on disk but no summary, index or footer, which some
readers (the indexed `mcap` reader, Foxglove's seek) need. This reads what is readable front to back
(`reader.RecordStream`: a torn last chunk fails its CRC and is dropped whole) and writes it again with
mcap's Writer: the same header, schemas, channels, messages (log_time, publish_time and sequence
kept), metadata and attachments, then the summary and footer. Any channel encoding is copied; the
file need not be a quadpilot log. A complete input gives an equivalent complete output.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from autopilot.logging.reader import LogError, RecordStream


@dataclass(frozen=True)
class Recovered:
    messages: int
    channels: int
    attachments: int
    metadata: int
    last_log_time_ns: int | None
    truncated: bool  # the input was cut short
    error: str | None  # why reading the input stopped, when truncated


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Recovered:
    """Copy the readable part of MCAP file `src` to a complete MCAP file `dst` (overwritten).

    Raises LogError if `src` is not MCAP, or if `src` and `dst` are the same file (the copy would
    destroy what it reads); OSError if either cannot be opened.
    """
    src, dst = os.fspath(src), os.fspath(dst)
    if os.path.exists(dst) and os.path.samefile(src, dst):
        raise LogError(f"{src}: recover needs a different output file")
    counts = {"messages": 0, "channels": 0, "attachments": 0, "metadata": 0}
    last_t = None
    with open(src, "rb") as f:
        stream = RecordStream(f, src)
        schemas: dict[int, int] = {0: 0}  # input id -> output id; 0 is "no schema" in both
        channels: dict[int, int] = {}
        with open(dst, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            started = False
            for record in stream:
                if isinstance(record, Header):
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                    continue
                if not started:  # not reached for a valid file: the header is the first record
                    writer.start(profile="", library="")
                    started = True
                if isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        raise LogError(f"{src}: message on unknown channel {record.channel_id}")
                    writer.add_message(channel, record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    counts["messages"] += 1
                    last_t = record.log_time if last_t is None else max(last_t, record.log_time)
                elif isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schemas.get(record.schema_id, 0),
                        dict(record.metadata))
                    counts["channels"] += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    counts["metadata"] += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
                    counts["attachments"] += 1
            if not started:  # an empty input still gives a valid (empty) MCAP
                writer.start(profile="", library="")
            writer.finish()
    return Recovered(last_log_time_ns=last_t, truncated=stream.truncated, error=stream.error, **counts)
