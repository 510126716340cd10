"""A small chunked MCAP file writer built on the `mcap` package's record classes.

Why not `mcap.writer.Writer`: it cannot close a chunk on demand, and a recorder must be able to
push everything so far to disk (`flush_chunk`) so that a hard kill loses only the open chunk.
Layout: magic, Header, then Schema/Channel records as soon as they are registered (outside any
chunk, so a truncated file still names every topic), Chunk + MessageIndex records, and on
`finish` the Metadata, DataEnd, summary (schemas, channels, statistics, chunk and metadata
indexes, summary offsets) and Footer. Chunks are uncompressed, like rosbag2's default, but carry
a CRC so that a reader can tell a damaged chunk from a good one.
"""
from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, MessageIndex,
                          Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)

__all__ = ["MAGIC", "McapFileWriter"]

MAGIC = b"\x89MCAP0\r\n"


class McapFileWriter:
    """Write one MCAP file to an open binary stream; the caller owns (and closes) the stream."""

    def __init__(self, stream: BinaryIO, profile: str, library: str, chunk_size: int) -> None:
        self._out = stream
        self._chunk_size = chunk_size
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._start = self._end = 0
        self._n_messages = 0
        self._chunk = RecordBuilder()
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start = self._chunk_end = 0
        self._out.write(MAGIC)
        self._write(Header(profile=profile, library=library))

    def _write(self, *records: object) -> int:
        """Write top-level records; returns the offset of the first one."""
        builder = RecordBuilder()
        for record in records:
            record.write(builder)  # type: ignore[attr-defined]
        offset = self._out.tell()
        self._out.write(builder.end())
        return offset

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write(schema)
        return schema.id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int,
                    metadata: dict[str, str]) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata))
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._write(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes,
                    sequence: int) -> None:
        if not self._chunk_index:
            self._chunk_start = self._chunk_end = log_time
        self._chunk_start = min(self._chunk_start, log_time)
        self._chunk_end = max(self._chunk_end, log_time)
        self._chunk_index.setdefault(channel_id, []).append((log_time, self._chunk.count))
        Message(channel_id=channel_id, log_time=log_time, publish_time=publish_time, data=data,
                sequence=sequence).write(self._chunk)
        self._start = log_time if self._n_messages == 0 else min(self._start, log_time)
        self._end = max(self._end, log_time)
        self._n_messages += 1
        self._counts[channel_id] += 1
        if self._chunk.count >= self._chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Close the open chunk (if it holds messages) and push the bytes to the OS."""
        if self._chunk_index:
            data = self._chunk.end()
            chunk = Chunk(compression="", data=data, message_start_time=self._chunk_start,
                          message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data),
                          uncompressed_size=len(data))
            chunk_offset = self._write(chunk)
            chunk_length = self._out.tell() - chunk_offset
            offsets = {}
            for channel_id in sorted(self._chunk_index):
                offsets[channel_id] = self._write(MessageIndex(channel_id, self._chunk_index[channel_id]))
            self._chunk_indexes.append(ChunkIndex(
                message_start_time=self._chunk_start, message_end_time=self._chunk_end,
                chunk_start_offset=chunk_offset, chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._out.tell() - chunk_offset - chunk_length,
                compression="", compressed_size=len(data), uncompressed_size=len(data)))
            self._chunk_index = {}
        self._out.flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.flush_chunk()
        record = Metadata(name=name, metadata=dict(data))
        offset = self._write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._out.tell() - offset,
                                                    name=name))

    def finish(self) -> None:
        """Close the last chunk and write DataEnd, the summary section, Footer and magic."""
        self.flush_chunk()
        self._write(DataEnd(data_section_crc=0))
        summary_start = self._out.tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            if not records:
                return
            begin = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                         group_length=builder.count - begin))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._n_messages, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start, message_end_time=self._end,
            channel_message_counts=dict(self._counts))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._out.write(summary)
        self._write(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                           summary_crc=crc))
        self._out.write(MAGIC)
        self._out.flush()
