"""Read a rosbag2 MCAP bag into decoded messages, without rclpy.

Records come from our own scan of the file (`mcap_scan`, which recovers more of a damaged file
than the library readers); messages are decoded by mcap_ros2's CDR decoder and their fields
described by rosbags' parser, both from the schemas stored in the bag itself, so a bag stays
readable without the interface packages that recorded it. Reading is forgiving where a recording can plausibly be
damaged (a killed recorder, a copy cut short, a lost metadata.yaml): it reads what is intact and says in `Bag.problems`
what it skipped. It raises `BagError` only when there is nothing to read at all.
"""
from __future__ import annotations

import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap_ros2.decoder import DecoderFactory

from .errors import BagError, BagNotFound, MissingTopics
from .mcap_scan import McapContents, scan_mcap
from .metadata import METADATA_FILE, load_metadata
from .msgdefs import normalise_type
from .topic import TopicData, schema_fields

__all__ = ["Bag", "read_bag", "require_topics", "locate_bag"]


@dataclass
class Bag:
    """A bag as read: topics by name, every survived problem in plain words, and the metadata."""

    path: Path
    topics: dict[str, TopicData] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    metadata: dict | None = None
    files: list[Path] = field(default_factory=list)


def _files_from_metadata(bag_dir: Path, info: dict) -> list[Path]:
    storage = info.get("storage_identifier")
    if storage != "mcap":
        raise BagError(f"bag {bag_dir} uses storage {storage!r}: only 'mcap' bags can be read")
    if info.get("compression_mode") == "file":
        raise BagError(f"bag {bag_dir} is compressed per file ({info.get('compression_format')}): "
                       "decompress it first")
    names = info.get("relative_file_paths") or [f.get("path") for f in info.get("files") or []]
    files, inside = [], bag_dir.resolve()
    for name in names:
        candidates = [bag_dir / str(name), bag_dir.parent / str(name)]   # old bags: "<bag>/<file>"
        outside = [c for c in candidates if not c.resolve().is_relative_to(inside)]
        if len(outside) == len(candidates):       # "../x", an absolute path, a link out: not this bag's file
            raise BagError(f"metadata.yaml of {bag_dir} names {name}, which lies outside the bag directory: "
                           "refused")
        found = next((c for c in candidates if c not in outside and c.is_file()), None)
        if found is None:
            raise BagNotFound(f"metadata.yaml of {bag_dir} names {name}, which is missing from {bag_dir}")
        files.append(found)
    return files


def locate_bag(path: Path, problems: list[str]) -> tuple[Path, list[Path], dict | None]:
    """The bag directory, its .mcap files and the parsed metadata.yaml (None if unusable)."""
    if not path.exists():
        raise BagNotFound(f"bag {path} does not exist")
    if path.is_file() and path.name != METADATA_FILE:
        return path.parent, [path], None          # a single .mcap given directly
    bag_dir = path if path.is_dir() else path.parent
    meta_path = bag_dir / METADATA_FILE
    metadata = None
    if meta_path.is_file():
        try:
            metadata = load_metadata(meta_path)
        except BagError as exc:
            problems.append(f"{exc}: read the .mcap files found in {bag_dir.name} instead")
    if metadata is not None:
        files = _files_from_metadata(bag_dir, metadata["rosbag2_bagfile_information"])
        if files:
            return bag_dir, files, metadata
        problems.append(f"metadata.yaml of {bag_dir.name} lists no files: read the .mcap files found there")
    files = sorted(bag_dir.glob("*.mcap"))
    if not files:
        raise BagNotFound(f"{bag_dir} is not a bag: it holds neither a usable metadata.yaml nor any .mcap file")
    if not meta_path.is_file():
        problems.append(f"metadata.yaml missing: read {', '.join(f.name for f in files)} directly")
    return bag_dir, files, metadata


def _embedded_metadata(contents: McapContents) -> dict | None:
    """rosbag2's `rosbag2` / `serialized_metadata` record, as a metadata.yaml-shaped dict."""
    for record in contents.metadata:
        text = record.metadata.get("serialized_metadata") if record.name == "rosbag2" else None
        if text:
            try:
                info = yaml.safe_load(text)
            except yaml.YAMLError:
                continue
            if isinstance(info, dict):
                return {"rosbag2_bagfile_information": info}
    return None


# What a malformed schema or message makes mcap_ros2 raise: its own error, its parser's and CDR reader's.
_SCHEMA_ERRORS = (BagError, McapError, UnicodeDecodeError, ValueError, KeyError, IndexError, TypeError)
_DECODE_ERRORS = (McapError, struct.error, UnicodeDecodeError, ValueError, KeyError, IndexError,
                  TypeError, OverflowError, MemoryError)


def _decode_file(path: Path, contents: McapContents, bag: Bag,
                 raw: dict[str, tuple[list, list, list]], failures: dict[str, list[str]]) -> None:
    """Decode one file's messages into `raw[topic]` = (messages, log times, publish times)."""
    factory = DecoderFactory()
    decoders: dict[int, Callable[[bytes], object] | None] = {}
    for channel in contents.channels.values():
        schema = contents.schemas.get(channel.schema_id)
        type_name = schema.name if schema else "?"
        if channel.topic not in bag.topics:
            try:
                type_name = normalise_type(type_name)
            except BagError:
                pass
            bag.topics[channel.topic] = TopicData(channel.topic, type_name)
            raw[channel.topic] = ([], [], [])
        why = None
        if schema is None:
            why = "its channel has no schema"
        elif schema.encoding != "ros2msg":
            why = f"its schema encoding is {schema.encoding!r}, not 'ros2msg'"
        elif channel.message_encoding != "cdr":
            why = f"its message encoding is {channel.message_encoding!r}, not 'cdr'"
        decoder = None
        if why is None:
            try:
                bag.topics[channel.topic].definition = schema_fields(
                    normalise_type(schema.name), schema.data.decode("utf-8"))   # type: ignore[union-attr]
                decoder = factory.decoder_for(channel.message_encoding, schema)
            except _SCHEMA_ERRORS as exc:
                why = f"its schema cannot be used ({exc})"
        if why is not None:
            bag.problems.append(f"{path.name}: cannot decode {channel.topic}: {why}")
        decoders[channel.id] = decoder
    unknown = 0
    for message in contents.messages:
        channel = contents.channels.get(message.channel_id)
        if channel is None:
            unknown += 1
            continue
        decoder = decoders[channel.id]
        if decoder is None:
            failures.setdefault(channel.topic, []).append("no decoder")
            continue
        try:
            decoded = decoder(message.data)
        except _DECODE_ERRORS as exc:
            failures.setdefault(channel.topic, []).append(f"{type(exc).__name__}: {exc}")
            continue
        msgs, logs, pubs = raw[channel.topic]
        msgs.append(decoded)
        logs.append(message.log_time)
        pubs.append(message.publish_time)
    if unknown:
        bag.problems.append(f"{path.name}: skipped {unknown} messages on unknown channels")


def _check_counts(bag: Bag, failures: dict[str, list[str]]) -> None:
    info = (bag.metadata or {}).get("rosbag2_bagfile_information") or {}
    for entry in info.get("topics_with_message_count") or []:
        try:
            name = entry["topic_metadata"]["name"]
            expected = int(entry["message_count"])
        except (KeyError, TypeError, ValueError):
            continue
        got = bag.topics[name].count + len(failures.get(name, [])) if name in bag.topics else 0
        if got < expected:
            bag.problems.append(f"{name}: metadata says {expected} messages, the bag holds {got}")
        elif got > expected:
            bag.problems.append(f"{name}: the bag holds {got} messages, metadata lists only {expected} "
                                "(metadata written before the recording stopped?)")


def read_bag(path: str | Path) -> Bag:
    """Read a bag directory (or one .mcap file); see `Bag.problems` for what was skipped."""
    problems: list[str] = []
    bag_dir, files, metadata = locate_bag(Path(path), problems)
    bag = Bag(path=bag_dir, problems=problems, metadata=metadata, files=files)
    raw: dict[str, tuple[list, list, list]] = {}
    failures: dict[str, list[str]] = {}
    embedded = None
    for file in files:
        contents = scan_mcap(file)
        bag.problems.extend(contents.problems)
        if contents.profile not in (None, "ros2"):
            bag.problems.append(f"{file.name} has MCAP profile {contents.profile!r}, not 'ros2'")
        embedded = embedded or _embedded_metadata(contents)
        _decode_file(file, contents, bag, raw, failures)
    for name, (msgs, logs, pubs) in raw.items():
        topic = bag.topics[name]
        topic.messages = msgs
        topic.log_time_ns = np.array(logs, dtype=np.int64)
        topic.publish_time_ns = np.array(pubs, dtype=np.int64)
    for name, errors in failures.items():
        bag.problems.append(f"{name}: {len(errors)} messages could not be decoded and were skipped "
                            f"(first: {errors[0]})")
    if bag.metadata is None:
        bag.metadata = embedded
    else:
        _check_counts(bag, failures)
    return bag


def require_topics(bag: Bag, names: Iterable[str], min_messages: int = 1) -> dict[str, TopicData]:
    """The named topics; MissingTopics lists those absent (or with < min_messages) and those present."""
    names = list(names)
    lacking = []
    for name in names:
        if name not in bag.topics:
            lacking.append(f"{name} (absent)")
        elif bag.topics[name].count < min_messages:
            lacking.append(f"{name} ({bag.topics[name].count} messages)")
    if lacking:
        if not bag.topics:                   # nothing readable at all: say why, not which topics are missing
            files = ", ".join(f.name for f in bag.files) or str(bag.path)
            if bag.files and all(f.stat().st_size == 0 for f in bag.files):
                raise MissingTopics(f"bag {bag.path}: {files} is empty (0 bytes)")
            raise MissingTopics(f"bag {bag.path}: no message could be read ({'; '.join(bag.problems) or files})")
        present = ", ".join(f"{n} ({t.count})" for n, t in bag.topics.items())
        raise MissingTopics(f"bag {bag.path} lacks {', '.join(lacking)}; it has {present}")
    return {name: bag.topics[name] for name in names}
