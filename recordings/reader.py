"""Reading MCAP files record by record, tolerating a truncated tail.

Every tool reads a recording with :func:`scan`: one pass over the file's records in order,
chunks decompressed and CRC-checked, no use of the summary section.  The same pass serves complete
files and files whose writer was killed (no summary, no footer, a partial last record): the scan
stops at the first record that is incomplete or fails its CRC and says where.  Record bodies are
parsed with the ``mcap`` library's record classes.
"""
from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata,
                          Schema)
from mcap.stream_reader import breakup_chunk

from fleet.wire.errors import UserError

MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 1 << 30  # a chunk holds one tick; a larger declared size is a decompression bomb


@dataclass(frozen=True)
class RawMessage:
    """One message as stored: its channel's topic, times, sequence and payload bytes."""

    topic: str
    channel_id: int
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class McapContents:
    """Everything readable in one MCAP file, in file order."""

    path: Path
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[RawMessage] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    chunks: int = 0
    complete: bool = False        # a footer and the closing magic were read
    stop_offset: int = 0          # where reading stopped (file size when complete)
    stop_reason: str = ""         # why it stopped early ('' when complete)
    segments: list[tuple[str, bool, str]] = field(default_factory=list)  # (path, complete, why)
    boundaries: list[int] = field(default_factory=list)  # index in messages where segment 1, 2... start

    def channel_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for m in self.messages:
            out[m.topic] = out.get(m.topic, 0) + 1
        return out


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise UserError(str(path), "no such file") from None
    except IsADirectoryError:
        raise UserError(str(path), "is a directory, not an MCAP file") from None
    except OSError as exc:
        raise UserError(str(path), f"cannot read: {exc.strerror}") from None


def segment_path(path: str | Path, n: int) -> Path:
    """Segment ``n`` of a recording: ``run.mcap`` itself for 0, then ``run.1.mcap``, ``run.2.mcap``
    (a recorder restarted by ``fleet run --restart`` continues in the next one)."""
    p = Path(path)
    return p if n == 0 else p.with_name(f"{p.stem}.{n}{p.suffix}")


def segments(path: str | Path) -> list[Path]:
    """``path`` and every consecutive numbered segment of it that exists."""
    out = [Path(path)]
    while segment_path(path, len(out)).is_file():
        out.append(segment_path(path, len(out)))
    return out


def scan(path: str | Path) -> McapContents:
    """Read every complete, CRC-valid record of ``path`` and of its numbered segments, as one
    recording (messages in segment order); raises UserError if one is not MCAP.  A segment cut
    short by its recorder's death is expected: the whole is complete when the last one is."""
    parts = [scan_file(p) for p in segments(path)]
    out = parts[0]
    out.segments = [(str(c.path), c.complete, c.stop_reason) for c in parts]
    by_topic = {ch.topic: cid for cid, ch in out.channels.items()}
    for c in parts[1:]:
        remap = {}
        for cid, ch in c.channels.items():
            if ch.topic not in by_topic:
                new = by_topic[ch.topic] = max(out.channels, default=0) + 1
                out.channels[new] = Channel(id=new, topic=ch.topic, message_encoding=ch.message_encoding,
                                            metadata=ch.metadata,
                                            schema_id=ch.schema_id and _schema(out, c, ch.schema_id))
            remap[cid] = by_topic[ch.topic]
        out.boundaries.append(len(out.messages))
        out.messages += [RawMessage(m.topic, remap[m.channel_id], m.log_time, m.publish_time,
                                    m.sequence, m.data) for m in c.messages]
        out.metadata += [m for m in c.metadata if m.name != "run"]
        out.attachments += c.attachments
        out.chunks += c.chunks
        out.complete, out.stop_offset, out.stop_reason = c.complete, c.stop_offset, c.stop_reason
    return out


def _schema(out: McapContents, seg: McapContents, sid: int) -> int:
    """The id in ``out`` of segment ``seg``'s schema ``sid`` (added when new)."""
    s = seg.schemas[sid]
    for oid, o in out.schemas.items():
        if (o.name, o.encoding, o.data) == (s.name, s.encoding, s.data):
            return oid
    new = max(out.schemas, default=0) + 1
    out.schemas[new] = Schema(id=new, data=s.data, encoding=s.encoding, name=s.name)
    return new


def scan_file(path: str | Path) -> McapContents:
    """Read every complete, CRC-valid record of the one file ``path`` (see :func:`scan`)."""
    path = Path(path)
    data = _read_bytes(path)
    if not data.startswith(MAGIC):
        raise UserError(str(path), "not an MCAP file (bad magic)")
    out = McapContents(path)
    pos, end = len(MAGIC), len(data)
    while True:
        if pos + 9 > end:
            out.stop_reason = "truncated: no footer" if pos == end else "truncated inside a record header"
            break
        opcode, length = struct.unpack_from("<BQ", data, pos)
        body_start = pos + 9
        if body_start + length > end:
            out.stop_reason = f"truncated inside a record (opcode {opcode:#x}, {length} bytes)"
            break
        body = data[body_start:body_start + length]
        try:
            done = _take(out, opcode, body)
        except Exception as exc:  # a corrupt record: mcap raises several unrelated types
            out.stop_reason = f"corrupt record (opcode {opcode:#x}) at byte {pos}: {exc}"
            break
        pos = body_start + length
        if done:
            out.complete = data[pos:pos + len(MAGIC)] == MAGIC
            if not out.complete:
                out.stop_reason = "no closing magic after the footer"
            else:
                pos += len(MAGIC)
            break
    out.stop_offset = pos
    return out


def _take(out: McapContents, opcode: int, body: bytes) -> bool:
    """Add one record to ``out``; True at the footer."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.HEADER:
        out.header = Header.read(stream)
    elif opcode == Opcode.SCHEMA:
        s = Schema.read(stream)
        out.schemas[s.id] = s
    elif opcode == Opcode.CHANNEL:
        c = Channel.read(stream)
        out.channels[c.id] = c
    elif opcode == Opcode.MESSAGE:
        _message(out, Message.read(stream, len(body)))
    elif opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        if chunk.uncompressed_size > MAX_CHUNK_BYTES:
            raise ValueError(f"chunk of {chunk.uncompressed_size} bytes uncompressed, the limit is "
                             f"{MAX_CHUNK_BYTES}")
        records = breakup_chunk(chunk, validate_crc=True)
        out.chunks += 1
        for r in records:
            if isinstance(r, Schema):
                out.schemas[r.id] = r
            elif isinstance(r, Channel):
                out.channels[r.id] = r
            elif isinstance(r, Message):
                _message(out, r)
    elif opcode == Opcode.METADATA:
        out.metadata.append(Metadata.read(stream))
    elif opcode == Opcode.ATTACHMENT:
        out.attachments.append(Attachment.read(stream))
    elif opcode == Opcode.DATA_END:
        DataEnd.read(stream)
    elif opcode == Opcode.FOOTER:
        Footer.read(stream)
        return True
    return False  # indexes, statistics and summary offsets are derived data: skipped


def _message(out: McapContents, m: Message) -> None:
    ch = out.channels.get(m.channel_id)
    if ch is None:
        raise ValueError(f"message on unknown channel {m.channel_id}")
    out.messages.append(RawMessage(ch.topic, m.channel_id, m.log_time, m.publish_time, m.sequence, m.data))
