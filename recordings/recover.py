"""``fleet recover BROKEN.mcap FIXED.mcap``: salvage what a killed writer left behind.

The broken file is read record by record (:func:`recordings.reader.scan`) up to the first record
that is incomplete or fails its CRC; everything before it -- header, metadata, attachments,
schemas, channels and the messages of every complete chunk -- is rewritten into a new, complete and
indexed file with the same channels, times and sequence numbers.  A recorder flushes one chunk per
tick, so at most the tick in progress when it died is lost.  Recovering a complete file copies it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from fleet.wire import keys
from fleet.wire.errors import UserError
from recordings.model import message_tick
from recordings.reader import McapContents, scan


@dataclass(frozen=True)
class RecoverReport:
    messages: int
    ticks: int
    last_tick: int | None
    was_complete: bool
    stop_reason: str
    bytes_read: int
    bytes_total: int

    def __str__(self) -> str:
        state = "was already complete" if self.was_complete else f"broken ({self.stop_reason})"
        return (f"recovered {self.messages} messages, {self.ticks} ticks"
                + (f" (last tick {self.last_tick})" if self.last_tick is not None else "")
                + f"; the source {state}, {self.bytes_read} of {self.bytes_total} bytes readable")


def write_contents(c: McapContents, out: Path) -> None:
    """Rewrite everything in ``c`` as a complete, indexed MCAP file."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fh = open(out, "wb")
    except OSError as exc:
        raise UserError(str(out), f"cannot write: {exc.strerror}") from None
    with fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile=c.header.profile if c.header else "", library=c.header.library if c.header else "")
        for m in c.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        for a in c.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in sorted(c.schemas.items())}
        channel_ids = {cid: w.register_channel(ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                                               dict(ch.metadata))
                       for cid, ch in sorted(c.channels.items())}
        for m in c.messages:
            w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


def recover(src: str | Path, dst: str | Path) -> RecoverReport:
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise UserError(str(dst), "the output must differ from the broken input")
    c = scan(src)
    write_contents(c, dst)
    ticks = sorted({t for m in c.messages if m.topic == keys.TICK
                    for t in [message_tick(m.topic, m.data)] if t is not None})
    return RecoverReport(len(c.messages), len(ticks), ticks[-1] if ticks else None, c.complete,
                         c.stop_reason, c.stop_offset, src.stat().st_size)
