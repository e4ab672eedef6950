"""Lean MCAP writer and reader shared by the recorder, replay, report and bench.

Why not only ``mcap.writer.Writer`` / ``mcap.reader``: their per-message Python objects
cap them at ~200 k msg/s written and ~100 k msg/s read, below what the recorder and the
replay must sustain (issue 5). This module writes the hot records (Message, Chunk,
MessageIndex) with ``struct`` into one buffer and reads chunks with ``struct.unpack_from``;
every other record is built and parsed by the mcap library's own record classes
(``mcap.records``), so the layout is the library's. Files are MCAP v0 with zstd chunks,
message indexes, a summary (schemas, channels, statistics, chunk/attachment/metadata
indexes, summary offsets) and a footer CRC; the tests read them back with
``mcap.reader.make_reader``.

Times are integer nanoseconds (``log_time_ns``, ``publish_time_ns``). Errors in a file
raise :class:`McapFormatError` (a ``ValueError``) naming the file, the byte offset and
what is wrong; :func:`scan` reads what a crashed writer left, record by record, and stops
at the first incomplete or corrupt one.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import BinaryIO, Final

import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from swarm.errors import SwarmError

__all__ = [
    "MAGIC",
    "ChannelInfo",
    "McapFormatError",
    "McapWriter",
    "RawMessage",
    "Recording",
    "ScanResult",
    "open_recording",
    "scan",
]

MAGIC: Final[bytes] = b"\x89MCAP0\r\n"
_OPLEN: Final = struct.Struct("<BQ")  # opcode, record length
_MSG: Final = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MSG_HDR_LEN: Final[int] = _MSG.size  # 31
_CHUNK_HEAD: Final = struct.Struct("<QQQI")  # start, end, uncompressed size, crc
_FOOTER_LEN: Final[int] = 1 + 8 + 20  # opcode + length + (u64, u64, u32)
_U32: Final = struct.Struct("<I")
_U64: Final = struct.Struct("<Q")
_SEQ_MASK: Final[int] = 0xFFFFFFFF  # MCAP sequence is u32; sender seq wraps modulo 2**32


class McapFormatError(SwarmError, ValueError):
    """An MCAP file is not readable as written: ``str(err)`` names the file, offset and reason."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


# ----------------------------------------------------------------------------- writer
def _records(records: Iterable[object]) -> bytes:
    """``records`` (mcap.records objects) serialized one after the other."""
    out = RecordBuilder()
    for record in records:
        record.write(out)  # type: ignore[attr-defined]
    return out.end()


class McapWriter:
    """Chunked, zstd-compressed, fully indexed MCAP writer over a binary stream.

    Schema and channel records go straight to the stream (before any chunk that uses
    them), so a reader that scans the file sequentially after a crash finds them first.
    Messages collect in an in-memory chunk that is closed when it reaches
    ``chunk_size_bytes`` or when the caller calls :meth:`flush` (the recorder does so on a
    timer, which bounds the data at risk in a crash). After each chunk the stream is
    flushed to the OS, so a SIGKILL loses only the open chunk.

    ``sequence`` is stored modulo 2**32 (MCAP's field is u32).
    Raises ``OSError`` from the stream as is (disk full: ENOSPC).
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        chunk_size_bytes: int = 1 << 20,
        zstd_level: int = 1,
        profile: str = "",
        library: str = "fovswarm",
    ) -> None:
        if chunk_size_bytes <= 0:
            raise ValueError(f"chunk_size_bytes must be positive, got {chunk_size_bytes}")
        self._stream = stream
        self._chunk_size = chunk_size_bytes
        self._compressor = zstandard.ZstdCompressor(level=zstd_level)
        self._profile = profile
        self._library = library
        self._pos = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        # The summary's ChunkIndex records, serialized as each chunk closes: a ChunkIndex
        # object with its per-channel dict is ~2.4 KB, the record ~350 bytes, and a
        # recorder holds one per chunk until it closes the file (a 30-minute speed-4
        # soak has ~900; the recorder's RSS grew 169 KiB/min with the objects).
        self._chunk_index_records = bytearray()
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_ns: int | None = None
        self._end_ns = 0
        # open chunk
        self._buf = bytearray()
        self._index: dict[int, list[int]] = {}  # channel -> [log, offset, log, offset, ...]
        self._chunk_start_ns = 0
        self._chunk_end_ns = 0
        self._chunk_count = 0
        self._started = False
        self._finished = False

    # -- plumbing
    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _write_record(self, record: object) -> int:
        """Write one mcap.records record; return its offset."""
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        offset = self._pos
        self._write(builder.end())
        return offset

    # -- public API
    @property
    def message_count(self) -> int:
        """Messages added so far (all channels)."""
        return self._message_count

    @property
    def pending_messages(self) -> bool:
        """True if the open chunk holds messages not yet written."""
        return bool(self._buf)

    def start(self) -> None:
        """Write the magic and the Header record."""
        if self._started:
            raise RuntimeError("McapWriter.start() called twice")
        self._started = True
        self._write(MAGIC)
        self._write_record(Header(profile=self._profile, library=self._library))

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema; returns its id (1, 2, ...)."""
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = schema
        self._write_record(schema)
        return schema_id

    def add_channel(
        self, topic: str, message_encoding: str, schema_id: int,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a channel (schema_id 0 = schemaless); returns its id (1, 2, ...)."""
        if schema_id != 0 and schema_id not in self._schemas:
            raise ValueError(f"channel {topic!r}: unknown schema id {schema_id}")
        channel_id = len(self._channels) + 1
        if channel_id > 0xFFFF:
            raise ValueError(f"channel {topic!r}: more than 65535 channels in one file")
        channel = Channel(
            id=channel_id, topic=topic, message_encoding=message_encoding,
            schema_id=schema_id, metadata=dict(metadata or {}),
        )
        self._channels[channel_id] = channel
        self._counts[channel_id] = 0
        self._write_record(channel)
        return channel_id

    def add_message(
        self, channel_id: int, log_time_ns: int, publish_time_ns: int, sequence: int, data: bytes
    ) -> None:
        """Append one message to the open chunk (closed when it reaches the size bound)."""
        buf = self._buf
        if not buf:
            self._chunk_start_ns = log_time_ns
            self._chunk_end_ns = log_time_ns
        elif log_time_ns < self._chunk_start_ns:
            self._chunk_start_ns = log_time_ns
        self._chunk_end_ns = max(self._chunk_end_ns, log_time_ns)
        index = self._index.get(channel_id)
        if index is None:
            if channel_id not in self._channels:
                raise ValueError(f"unknown channel id {channel_id}")
            index = self._index[channel_id] = []
        index.append(log_time_ns)
        index.append(len(buf))
        buf += _MSG.pack(
            Opcode.MESSAGE, _MSG_HDR_LEN - 9 + len(data), channel_id,
            sequence & _SEQ_MASK, log_time_ns, publish_time_ns,
        )
        buf += data
        self._counts[channel_id] += 1
        self._message_count += 1
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        self._end_ns = max(self._end_ns, log_time_ns)
        if len(buf) >= self._chunk_size:
            self._close_chunk()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record (string -> string map)."""
        record = Metadata(name=name, metadata=dict(data))
        builder = RecordBuilder()
        record.write(builder)
        body = builder.end()
        offset = self._pos
        self._write(body)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(body), name=name))

    def add_attachment(
        self, name: str, media_type: str, data: bytes, *, log_time_ns: int, create_time_ns: int = 0
    ) -> None:
        """Write an Attachment record (with its CRC) and index it."""
        record = Attachment(
            create_time=create_time_ns, log_time=log_time_ns, name=name,
            media_type=media_type, data=data,
        )
        builder = RecordBuilder()
        record.write(builder)
        body = builder.end()
        offset = self._pos
        self._write(body)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=len(body), log_time=log_time_ns, create_time=create_time_ns,
            data_size=len(data), name=name, media_type=media_type,
        ))

    def flush(self) -> None:
        """Close the open chunk (if any) and flush the stream to the OS."""
        self._close_chunk()
        self._stream.flush()

    def _close_chunk(self) -> None:
        if not self._buf:
            return
        raw = bytes(self._buf)
        compressed = self._compressor.compress(raw)
        chunk_offset = self._pos
        head = bytearray()
        body_len = _CHUNK_HEAD.size + 4 + 4 + 8 + len(compressed)
        head += _OPLEN.pack(Opcode.CHUNK, body_len)
        head += _CHUNK_HEAD.pack(self._chunk_start_ns, self._chunk_end_ns, len(raw),
                                 zlib.crc32(raw))
        head += _U32.pack(4) + b"zstd"
        head += _U64.pack(len(compressed))
        self._write(head)
        self._write(compressed)
        chunk_length = self._pos - chunk_offset
        # message indexes, one per channel, right after the chunk
        index_start = self._pos
        offsets: dict[int, int] = {}
        out = bytearray()
        for channel_id, flat in self._index.items():
            offsets[channel_id] = index_start + len(out)
            n = len(flat)
            out += _OPLEN.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 8 * n)
            out += struct.pack("<HI", channel_id, 8 * n)
            out += struct.pack(f"<{n}Q", *flat)
        self._write(out)
        self._chunk_index_records += _records([ChunkIndex(
            message_start_time=self._chunk_start_ns, message_end_time=self._chunk_end_ns,
            chunk_start_offset=chunk_offset, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=len(out),
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(raw),
        )])
        self._chunk_count += 1
        self._buf = bytearray()
        self._index = {}
        self._stream.flush()

    def finish(self) -> None:
        """Close the last chunk, write DataEnd, the summary and the footer; flush."""
        if self._finished:
            return
        self._close_chunk()
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: Iterable[object] | bytes) -> None:
            start = summary.count
            summary.write(records if isinstance(records, bytes) else _records(records))
            if summary.count > start:
                offsets.append(SummaryOffset(
                    group_opcode=opcode, group_start=summary_start + start,
                    group_length=summary.count - start,
                ))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._message_count, schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes), chunk_count=self._chunk_count,
            message_start_time=self._start_ns or 0, message_end_time=self._end_ns,
            channel_message_counts=dict(self._counts),
        )])
        group(Opcode.CHUNK_INDEX, bytes(self._chunk_index_records))
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        summary_data = summary.end()
        crc = zlib.crc32(summary_data)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        self._write(summary_data)
        self._write_record(Footer(
            summary_start=summary_start, summary_offset_start=summary_offset_start,
            summary_crc=crc,
        ))
        self._write(MAGIC)
        self._stream.flush()
        self._finished = True


# ----------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class ChannelInfo:
    """A channel with its schema resolved (schema_id 0: schemaless, empty name/data)."""

    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str
    schema_encoding: str
    schema_data: bytes = field(repr=False)
    metadata: Mapping[str, str]


#: (channel_id, sequence, log_time_ns, publish_time_ns, data)
RawMessage = tuple[int, int, int, int, bytes]


def _chunk_messages(records: bytes, path: str, where: int) -> list[RawMessage]:
    """All Message records of one decompressed chunk, in file order."""
    out: list[RawMessage] = []
    append = out.append
    unpack_msg = _MSG.unpack_from
    unpack_oplen = _OPLEN.unpack_from
    off = 0
    end = len(records)
    while off < end:
        if off + 9 > end:
            raise McapFormatError(path, f"chunk at offset {where}: record header cut short")
        op, length = unpack_oplen(records, off)
        nxt = off + 9 + length
        if nxt > end:
            raise McapFormatError(path, f"chunk at offset {where}: record overruns the chunk")
        if op == Opcode.MESSAGE:
            _, _, channel, seq, log, pub = unpack_msg(records, off)
            append((channel, seq, log, pub, records[off + _MSG_HDR_LEN:nxt]))
        off = nxt
    return out


def _chunk_records(records: bytes, path: str, where: int) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of every record of one decompressed chunk."""
    off, end = 0, len(records)
    while off < end:
        if off + 9 > end:
            raise McapFormatError(path, f"chunk at offset {where}: record header cut short")
        op, length = _OPLEN.unpack_from(records, off)
        if off + 9 + length > end:
            raise McapFormatError(path, f"chunk at offset {where}: record overruns the chunk")
        yield op, records[off + 9:off + 9 + length]
        off += 9 + length


_DCTX = zstandard.ZstdDecompressor()
#: no chunk of ours comes near this; a larger claim is a corrupt header, not a chunk
_MAX_CHUNK_BYTES = 1 << 31


def _decompress_chunk(body: memoryview | bytes, path: str, where: int,
                      check_crc: bool = True) -> tuple[int, int, bytes]:
    """(start_ns, end_ns, records) of a Chunk record body; checks size and CRC."""
    if len(body) < _CHUNK_HEAD.size + 4:
        raise McapFormatError(path, f"chunk at offset {where}: header cut short")
    start_ns, end_ns, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
    off = _CHUNK_HEAD.size
    (clen,) = _U32.unpack_from(body, off)
    off += 4
    if off + clen + 8 > len(body):
        raise McapFormatError(path, f"chunk at offset {where}: compression name runs past "
                                    "the chunk (corrupt header)")
    compression = bytes(body[off:off + clen]).decode("utf-8", "replace")
    off += clen
    (dlen,) = _U64.unpack_from(body, off)
    off += 8
    if size > _MAX_CHUNK_BYTES:
        raise McapFormatError(path, f"chunk at offset {where}: claims {size} uncompressed "
                                    f"bytes (more than {_MAX_CHUNK_BYTES}: corrupt header)")
    data = body[off:off + dlen]
    if len(data) != dlen:
        raise McapFormatError(path, f"chunk at offset {where}: data cut short")
    try:
        if compression == "zstd":
            records = _DCTX.decompress(data, max_output_size=size)
        elif compression == "":
            records = bytes(data)
        elif compression == "lz4":
            import lz4.frame  # optional; the mcap library reads lz4 the same way

            records = lz4.frame.decompress(bytes(data))
        else:
            raise McapFormatError(path, f"chunk at offset {where}: unknown compression "
                                        f"{compression!r}")
    except zstandard.ZstdError as err:
        raise McapFormatError(path, f"chunk at offset {where}: corrupt zstd data ({err})") from None
    if len(records) != size:
        raise McapFormatError(path, f"chunk at offset {where}: decompressed to {len(records)} "
                                    f"bytes, header says {size}")
    if check_crc and crc != 0 and zlib.crc32(records) != crc:
        raise McapFormatError(path, f"chunk at offset {where}: CRC mismatch (corrupt data)")
    return start_ns, end_ns, records


def _parse(cls: type, body: bytes | memoryview) -> object:
    return cls.read(ReadDataStream(io.BytesIO(bytes(body))))  # type: ignore[attr-defined]


@dataclass
class Recording:
    """An MCAP file opened through its summary (indexed).

    ``channels`` by id with schemas resolved; ``metadata``: list of (name, map);
    ``attachments``: list of (name, media_type, data); ``statistics``: the Statistics
    record. Use :meth:`messages` to iterate, and :meth:`close` (or ``with``) when done.
    """

    path: str
    channels: dict[int, ChannelInfo]
    metadata: list[tuple[str, dict[str, str]]]
    attachments: list[tuple[str, str, bytes]]
    statistics: Statistics | None
    _chunks: list[ChunkIndex]
    _buf: mmap.mmap | bytes = field(repr=False)
    _file: BinaryIO | None = field(repr=False, default=None)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the file mapping."""
        if isinstance(self._buf, mmap.mmap):
            self._buf.close()
        if self._file is not None:
            self._file.close()
            self._file = None

    @property
    def start_ns(self) -> int:
        """log_time of the first message (0 for an empty file)."""
        return min((c.message_start_time for c in self._chunks), default=0)

    @property
    def end_ns(self) -> int:
        """log_time of the last message (0 for an empty file)."""
        return max((c.message_end_time for c in self._chunks), default=0)

    def topics(self) -> list[str]:
        """Distinct topics, sorted."""
        return sorted({c.topic for c in self.channels.values()})

    def messages(
        self, *, channel_ids: Iterable[int] | None = None,
        start_ns: int | None = None, end_ns: int | None = None,
    ) -> Iterator[RawMessage]:
        """Messages ordered by log_time (stable: file order among equal times).

        channel_ids: only these channels; start_ns/end_ns: inclusive log_time bounds.
        Raises McapFormatError for a corrupt chunk.
        """
        wanted = None if channel_ids is None else frozenset(channel_ids)
        chunks = sorted(self._chunks, key=lambda c: (c.message_start_time, c.chunk_start_offset))
        if start_ns is not None:
            chunks = [c for c in chunks if c.message_end_time >= start_ns]
        if end_ns is not None:
            chunks = [c for c in chunks if c.message_start_time <= end_ns]
        # chunks that overlap in time need a merge; ours never do (one writer, in order)
        overlapping = any(
            b.message_start_time < a.message_end_time for a, b in pairwise(chunks)
        )
        pending: list[RawMessage] = []
        for chunk in chunks:
            msgs = self._read_chunk(chunk)
            if wanted is not None:
                msgs = [m for m in msgs if m[0] in wanted]
            if start_ns is not None or end_ns is not None:
                lo = start_ns if start_ns is not None else 0
                hi = end_ns if end_ns is not None else 1 << 64
                msgs = [m for m in msgs if lo <= m[2] <= hi]
            if overlapping:
                pending.extend(msgs)
                continue
            if any(b[2] < a[2] for a, b in pairwise(msgs)):
                msgs.sort(key=lambda m: m[2])
            yield from msgs
        if overlapping:
            pending.sort(key=lambda m: m[2])
            yield from pending

    def _read_chunk(self, chunk: ChunkIndex) -> list[RawMessage]:
        buf = self._buf
        off = chunk.chunk_start_offset
        if off + 9 > len(buf):
            raise McapFormatError(self.path, f"chunk index points past the end of the file ({off})")
        op, length = _OPLEN.unpack_from(buf, off)
        if op != Opcode.CHUNK or off + 9 + length > len(buf):
            raise McapFormatError(self.path, f"no chunk record at offset {off} (corrupt index)")
        # a copy of the compressed bytes: no view of the mmap may outlive this call
        body = buf[off + 9:off + 9 + length]
        _, _, records = _decompress_chunk(body, self.path, off)
        return _chunk_messages(records, self.path, off)


def _parse_summary(p: str, summary: bytes, recover_hint: str) -> tuple[
        dict[int, Schema], dict[int, Channel], list[ChunkIndex], list[AttachmentIndex],
        list[MetadataIndex], Statistics | None]:
    """The summary section's records: (schemas, channels, chunk indexes, attachment
    indexes, metadata indexes, statistics); McapFormatError when it does not parse."""
    schemas: dict[int, Schema] = {}
    raw_channels: dict[int, Channel] = {}
    chunks: list[ChunkIndex] = []
    attachment_idx: list[AttachmentIndex] = []
    metadata_idx: list[MetadataIndex] = []
    stats: Statistics | None = None
    off = 0
    try:
        while off < len(summary):
            op, length = _OPLEN.unpack_from(summary, off)
            body = summary[off + 9:off + 9 + length]
            if len(body) != length:
                raise McapFormatError(p, "summary record cut short")
            if op == Opcode.SCHEMA:
                s = _parse(Schema, body)
                schemas[s.id] = s  # type: ignore[attr-defined]
            elif op == Opcode.CHANNEL:
                c = _parse(Channel, body)
                raw_channels[c.id] = c  # type: ignore[attr-defined]
            elif op == Opcode.CHUNK_INDEX:
                chunks.append(_parse(ChunkIndex, body))  # type: ignore[arg-type]
            elif op == Opcode.ATTACHMENT_INDEX:
                attachment_idx.append(_parse(AttachmentIndex, body))  # type: ignore[arg-type]
            elif op == Opcode.METADATA_INDEX:
                metadata_idx.append(_parse(MetadataIndex, body))  # type: ignore[arg-type]
            elif op == Opcode.STATISTICS:
                stats = _parse(Statistics, body)  # type: ignore[assignment]
            off += 9 + length
    except (struct.error, UnicodeDecodeError, ValueError) as err:
        if isinstance(err, McapFormatError):
            raise
        raise McapFormatError(p, f"summary does not parse ({err}){recover_hint}") from None
    return schemas, raw_channels, chunks, attachment_idx, metadata_idx, stats


def open_recording(path: str | os.PathLike[str]) -> Recording:
    """Open a finished MCAP file through its footer and summary.

    Raises:
        McapFormatError: not MCAP, truncated (no footer: the writer did not finish; the
            message says to run ``swarm log recover``), bad summary CRC, or a summary that
            does not parse. FileNotFoundError / IsADirectoryError / PermissionError as is.
    """
    p = str(path)
    f = open(p, "rb")  # noqa: SIM115 - kept open for the mmap's lifetime, closed by close()
    try:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            raise McapFormatError(p, f"not an MCAP file ({size} bytes)")
        buf: mmap.mmap | bytes = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        if buf[:8] != MAGIC:
            raise McapFormatError(p, "not an MCAP file (bad magic at the start)")
        recover_hint = f"; `swarm log recover {p}` rebuilds a valid file from the complete chunks"
        if size < 8 + 9 + _FOOTER_LEN + 8 or buf[size - 8:] != MAGIC:
            raise McapFormatError(p, "truncated: no footer (the recording did not finish"
                                     f" cleanly){recover_hint}")
        foot = size - 8 - _FOOTER_LEN
        op, length = _OPLEN.unpack_from(buf, foot)
        if op != Opcode.FOOTER or length != 20:
            raise McapFormatError(p, f"corrupt footer at offset {foot}{recover_hint}")
        summary_start, _, summary_crc = struct.unpack_from("<QQI", buf, foot + 9)
        if summary_start == 0:
            result = scan(p, _buf=buf)
            if result.error is not None:
                raise McapFormatError(p, result.error + recover_hint)
            return result.as_recording(p, buf, f)
        if not 8 <= summary_start <= foot:
            raise McapFormatError(p, f"footer points to a summary at {summary_start}, outside "
                                     f"the file{recover_hint}")
        summary = bytes(buf[summary_start:foot])
        if summary_crc != 0:
            crc = zlib.crc32(summary)
            crc = zlib.crc32(bytes(buf[foot:foot + 9 + 16]), crc)
            if crc != summary_crc:
                raise McapFormatError(p, f"summary CRC mismatch (corrupt file){recover_hint}")
        schemas, raw_channels, chunks, attachment_idx, metadata_idx, stats = _parse_summary(
            p, summary, recover_hint)
        if not chunks and stats is not None and stats.message_count > 0:
            result = scan(p, _buf=buf)  # summary without chunk indexes: read sequentially
            if result.error is not None:
                raise McapFormatError(p, result.error + recover_hint)
            return result.as_recording(p, buf, f)
        channels = _resolve(p, raw_channels, schemas)
        try:
            metadata = [_read_metadata(p, buf, m) for m in metadata_idx]
            attachments = [_read_attachment(p, buf, a) for a in attachment_idx]
        except (struct.error, UnicodeDecodeError, ValueError, McapError) as err:
            if isinstance(err, McapFormatError):
                raise
            raise McapFormatError(p, f"metadata or attachment does not parse ({err})"
                                     f"{recover_hint}") from None
        return Recording(p, channels, metadata, attachments, stats, chunks, buf, f)
    except BaseException:
        f.close()
        raise


def _resolve(p: str, channels: Mapping[int, Channel], schemas: Mapping[int, Schema]
             ) -> dict[int, ChannelInfo]:
    out: dict[int, ChannelInfo] = {}
    for cid, c in channels.items():
        s = schemas.get(c.schema_id)
        if c.schema_id != 0 and s is None:
            raise McapFormatError(p, f"channel {c.topic!r} refers to missing schema {c.schema_id}")
        out[cid] = ChannelInfo(
            id=cid, topic=c.topic, message_encoding=c.message_encoding, schema_id=c.schema_id,
            schema_name=s.name if s else "", schema_encoding=s.encoding if s else "",
            schema_data=bytes(s.data) if s else b"", metadata=dict(c.metadata),
        )
    return out


def _record_at(p: str, buf: mmap.mmap | bytes, offset: int, opcode: int) -> bytes:
    if offset + 9 > len(buf):
        raise McapFormatError(p, f"index points past the end of the file ({offset})")
    op, length = _OPLEN.unpack_from(buf, offset)
    if op != opcode or offset + 9 + length > len(buf):
        raise McapFormatError(p, f"expected a {Opcode(opcode).name} record at offset {offset}")
    return bytes(buf[offset + 9:offset + 9 + length])


def _read_metadata(p: str, buf: mmap.mmap | bytes, idx: MetadataIndex
                   ) -> tuple[str, dict[str, str]]:
    m = _parse(Metadata, _record_at(p, buf, idx.offset, Opcode.METADATA))
    return m.name, dict(m.metadata)  # type: ignore[attr-defined]


def _read_attachment(p: str, buf: mmap.mmap | bytes, idx: AttachmentIndex
                     ) -> tuple[str, str, bytes]:
    body = _record_at(p, buf, idx.offset, Opcode.ATTACHMENT)
    # the CRC covers every field before it: a flipped byte in the attached scenario
    # must not go unnoticed, since the report judges the flight against it
    if len(body) >= 4:
        (crc,) = _U32.unpack_from(body, len(body) - 4)
        if crc != 0 and zlib.crc32(body[:-4]) != crc:
            raise McapFormatError(p, f"attachment at offset {idx.offset}: CRC mismatch "
                                     "(corrupt data)")
    a = _parse(Attachment, body)
    return a.name, a.media_type, bytes(a.data)  # type: ignore[attr-defined]


# ----------------------------------------------------------------------------- scan
@dataclass
class ScanResult:
    """What a sequential read of a (possibly crashed) MCAP file found.

    ``messages`` in file order from complete chunks only; ``error`` says where and why the
    scan stopped early (None if it reached DataEnd/Footer); ``complete`` is True when it
    reached DataEnd or the footer.
    """

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[RawMessage]
    metadata: list[tuple[str, dict[str, str]]]
    attachments: list[tuple[str, str, bytes, int, int]]  # name, media, data, log, create
    chunks_read: int
    error: str | None
    complete: bool
    bytes_used: int

    def as_recording(self, p: str, buf: mmap.mmap | bytes, f: BinaryIO | None) -> Recording:
        """A Recording over the scanned messages (one synthetic in-memory chunk)."""
        channels = _resolve(p, self.channels, self.schemas)
        rec = _ScannedRecording(p, channels, list(self.metadata),
                                [(a[0], a[1], a[2]) for a in self.attachments], None, [], buf, f)
        rec.scanned = self.messages
        return rec


@dataclass
class _ScannedRecording(Recording):
    scanned: list[RawMessage] = field(default_factory=list, repr=False)

    @property
    def start_ns(self) -> int:
        return min((m[2] for m in self.scanned), default=0)

    @property
    def end_ns(self) -> int:
        return max((m[2] for m in self.scanned), default=0)

    def messages(self, *, channel_ids: Iterable[int] | None = None,
                 start_ns: int | None = None, end_ns: int | None = None) -> Iterator[RawMessage]:
        wanted = None if channel_ids is None else frozenset(channel_ids)
        lo = start_ns if start_ns is not None else 0
        hi = end_ns if end_ns is not None else 1 << 64
        msgs = [m for m in self.scanned
                if (wanted is None or m[0] in wanted) and lo <= m[2] <= hi]
        msgs.sort(key=lambda m: m[2])
        yield from msgs


def scan(path: str | os.PathLike[str], *, _buf: mmap.mmap | bytes | None = None) -> ScanResult:
    """Read an MCAP file record by record from the start, as far as it is intact.

    Stops at the first record that is cut short or does not check out (bad chunk CRC,
    corrupt zstd data, unknown channel), keeping everything before it. Used by
    ``swarm log recover`` and for files written without chunk indexes.

    Raises McapFormatError only if the file does not start with the MCAP magic.
    """
    p = str(path)
    data = Path(p).read_bytes() if _buf is None else _buf
    if bytes(data[:8]) != MAGIC:
        raise McapFormatError(p, "not an MCAP file (bad magic at the start)")
    res = ScanResult({}, {}, [], [], [], 0, None, False, 8)
    off = 8
    size = len(data)
    while True:
        if off + 9 > size:
            if off < size:
                res.error = f"record header at offset {off} cut short (file ends at {size})"
            else:
                res.error = f"file ends at {size} without DataEnd/footer"
            break
        op, length = _OPLEN.unpack_from(data, off)
        if off + 9 + length > size:
            res.error = (f"{_opname(op)} record at offset {off} cut short "
                         f"({size - off - 9} of {length} bytes)")
            break
        body = bytes(data[off + 9:off + 9 + length])
        try:
            if op == Opcode.CHUNK:
                _, _, records = _decompress_chunk(body, p, off)
                msgs: list[RawMessage] = []
                for rop, rbody in _chunk_records(records, p, off):
                    if rop == Opcode.SCHEMA:
                        s = _parse(Schema, rbody)
                        res.schemas[s.id] = s  # type: ignore[attr-defined]
                    elif rop == Opcode.CHANNEL:
                        c = _parse(Channel, rbody)
                        res.channels[c.id] = c  # type: ignore[attr-defined]
                msgs = _chunk_messages(records, p, off)
                unknown = {m[0] for m in msgs} - res.channels.keys()
                if unknown:
                    raise McapFormatError(p, f"chunk at offset {off} uses unknown channel(s) "
                                             f"{sorted(unknown)}")
                res.messages.extend(msgs)
                res.chunks_read += 1
            elif op == Opcode.SCHEMA:
                s = _parse(Schema, body)
                res.schemas[s.id] = s  # type: ignore[attr-defined]
            elif op == Opcode.CHANNEL:
                c = _parse(Channel, body)
                res.channels[c.id] = c  # type: ignore[attr-defined]
            elif op == Opcode.MESSAGE:
                channel, seq, log, pub = struct.unpack_from("<HIQQ", body, 0)
                if channel not in res.channels:
                    raise McapFormatError(
                        p, f"message at offset {off} on unknown channel {channel}")
                res.messages.append((channel, seq, log, pub, body[22:]))
            elif op == Opcode.METADATA:
                m = _parse(Metadata, body)
                res.metadata.append((m.name, dict(m.metadata)))  # type: ignore[attr-defined]
            elif op == Opcode.ATTACHMENT:
                a = _parse(Attachment, body)
                (crc,) = _U32.unpack_from(body, len(body) - 4)
                if crc != 0 and zlib.crc32(body[:-4]) != crc:
                    raise McapFormatError(p, f"attachment at offset {off}: CRC mismatch")
                res.attachments.append((a.name, a.media_type, bytes(a.data),  # type: ignore[attr-defined]
                                        a.log_time, a.create_time))  # type: ignore[attr-defined]
            elif op in (Opcode.DATA_END, Opcode.FOOTER):
                res.complete = True
                res.bytes_used = off
                break
        except (McapFormatError, struct.error, UnicodeDecodeError, ValueError) as err:
            reason = err.reason if isinstance(err, McapFormatError) else str(err)
            res.error = f"{_opname(op)} record at offset {off}: {reason}"
            break
        off += 9 + length
        res.bytes_used = off
    return res


def _opname(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"unknown (opcode {op:#x})"
