"""Read every intact record of an MCAP file, surviving truncation and damaged chunks.

A linear scan with `mcap.stream_reader.StreamReader` (chunks emitted whole, so that each one can
be checked and skipped alone). The summary section is not needed: a recording that was killed
has none. What could not be read is described in `problems`, in plain words.
"""
from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from .errors import NotAnMcapFile

__all__ = ["McapContents", "scan_mcap"]

MAGIC = b"\x89MCAP0\r\n"
_READ_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, MemoryError, zlib.error)


@dataclass
class McapContents:
    """Schemas and channels by id, messages in file order, and what went wrong."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    profile: str | None = None
    data_end: bool = False        # the data section ended: every message was read
    complete: bool = False        # the footer was read
    problems: list[str] = field(default_factory=list)


def _add(contents: McapContents, record: object) -> None:
    if isinstance(record, Message):
        contents.messages.append(record)
    elif isinstance(record, Schema):
        contents.schemas.setdefault(record.id, record)
    elif isinstance(record, Channel):
        contents.channels.setdefault(record.id, record)
    elif isinstance(record, Metadata):
        contents.metadata.append(record)


def _record_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ") + " record"
    except ValueError:
        return f"record of unknown opcode 0x{opcode:02x}"


def _why_stopped(name: str, contents: McapContents, data_offset: int, size: int,
                 exc: BaseException, fh: BinaryIO, n: int | None = None) -> str:
    """Plain words for a scan that stopped at `data_offset` (the end of the last good record)."""
    n = len(contents.messages) if n is None else n
    if contents.complete:
        return f"{name} is truncated inside its closing magic, after the footer: read everything"
    if contents.data_end:
        return f"{name} is truncated in its summary section, after all {n} messages: read them all"
    if data_offset >= size:
        return (f"{name} ends after {n} messages without a summary and footer "
                f"(recording not closed cleanly?): read all {size} bytes")
    fh.seek(data_offset)
    head = fh.read(9)
    if len(head) < 9:
        return (f"{name} is truncated after {n} messages (a record header at byte {data_offset} "
                f"is cut off, file has {size} bytes): read up to there")
    opcode, length = struct.unpack("<BQ", head)
    if data_offset + 9 + length > size:
        return (f"{name} is truncated after {n} messages ({_record_name(opcode)} at byte {data_offset} "
                f"needs {length} bytes, only {size - data_offset - 9} left): read up to there")
    return (f"{name} has a corrupt {_record_name(opcode)} at byte {data_offset} ({exc or 'unreadable'}): "
            f"read the {n} messages before it")


def scan_mcap(path: Path) -> McapContents:
    """Every readable record of `path`; raises NotAnMcapFile only when the magic is wrong."""
    contents = McapContents()
    size = path.stat().st_size
    name = path.name
    with open(path, "rb") as fh:
        magic = fh.read(len(MAGIC))
        if magic != MAGIC:
            if len(magic) < len(MAGIC) and MAGIC.startswith(magic):
                contents.problems.append(f"{name} is truncated to {size} bytes, inside the MCAP magic: "
                                         "no messages")
                return contents
            raise NotAnMcapFile(f"{path} is not an MCAP file: it does not start with the MCAP magic "
                                f"({size} bytes)")                      # none of its bytes quoted: not ours
        fh.seek(0)
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=size)
        good_end = len(MAGIC)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except _READ_ERRORS as exc:
                        contents.problems.append(
                            f"{name}: the chunk ending at byte {fh.tell()} is damaged ({exc}): skipped it")
                        inner = []
                    for item in inner:
                        _add(contents, item)
                elif isinstance(record, Footer):
                    contents.complete = True
                elif isinstance(record, DataEnd):
                    contents.data_end = True
                elif isinstance(record, Header):
                    contents.profile = record.profile
                else:
                    _add(contents, record)
                good_end = fh.tell()
        except _READ_ERRORS as exc:
            before = len(contents.messages)
            salvaged = _salvage_chunk(fh, good_end, contents)
            problem = _why_stopped(name, contents, good_end, size, exc, fh, before)
            if salvaged:
                problem += f"; {salvaged} more messages recovered from the cut-off chunk"
            contents.problems.append(problem)
    return contents


def _salvage_chunk(fh: BinaryIO, offset: int, contents: McapContents) -> int:
    """Messages of an uncompressed chunk cut off at the end of the file (a killed or cut-short copy).

    Chunk layout: opcode, length, start/end time, uncompressed size, CRC, compression (string),
    records length, records. The whole records that made it to disk are parsed one by one.
    """
    fh.seek(offset)
    head = fh.read(9)
    if len(head) < 9 or head[0] != Opcode.CHUNK:
        return 0
    body = fh.read()
    try:
        (clen,) = struct.unpack_from("<I", body, 28)
        compression = body[32:32 + clen].decode()
        start = 32 + clen + 8
    except (struct.error, UnicodeDecodeError):
        return 0
    if compression != "" or start >= len(body):
        return 0
    n = 0
    try:
        for record in StreamReader(io.BytesIO(body[start:]), skip_magic=True).records:
            _add(contents, record)
            n += isinstance(record, Message)
    except _READ_ERRORS:
        pass
    return n
