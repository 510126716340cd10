"""Write a rosbag2 (Jazzy, storage `mcap`) bag from already CDR-serialised messages.

The recorder node gets raw bytes from `raw=True` subscriptions, so nothing here needs rclpy.
What matches rosbag2's MCAP storage plugin: the file `<bag>/<bag>_0.mcap`; header profile `ros2`;
one schema per type (encoding `ros2msg`, data = `message_definition`); one channel per topic
(message encoding `cdr`, metadata `offered_qos_profiles` and `topic_type_hash`); a `rosbag2`
metadata record holding `serialized_metadata` on close; and `metadata.yaml` version 9.
The MCAP file is written by `mcap.writer.Writer` (uncompressed chunks with CRCs, rosbag2's
default). For a recorder that may be killed: chunks are written as they fill, `flush()` closes the
open chunk (`Writer.flush`) and rewrites metadata.yaml, and metadata.yaml is replaced atomically,
so a hard kill loses at most the open chunk. The library puts a topic's schema and channel records
into the next chunk, so a killed recording names a topic in its MCAP once that topic has a message
on disk; metadata.yaml names every registered topic from the first flush on.
"""
from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType

from mcap.writer import CompressionType, Writer

from .errors import BagWriteError
from .metadata import dump_yaml, metadata_dict, parse_qos, write_metadata
from .msgdefs import message_definition, normalise_type, type_hash

__all__ = ["DEFAULT_CHUNK_SIZE", "BagWriter"]

DEFAULT_CHUNK_SIZE = 768 * 1024   # the MCAP C++ writer's default, which rosbag2 keeps


class BagWriter:
    """A rosbag2 MCAP bag being recorded; use as a context manager or call `close()`."""

    def __init__(self, path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 library: str = "yaw_retuner", custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists() and not (self.path.is_dir() and not any(self.path.iterdir())):
            raise BagWriteError(f"bag directory {self.path} already exists and is not empty: not overwriting")
        if chunk_size <= 0:
            raise BagWriteError(f"chunk_size must be positive, got {chunk_size}")
        self.path.mkdir(parents=True, exist_ok=True)
        self.mcap_path = self.path / f"{self.path.name}_0.mcap"
        self._custom: dict[str, str] = {}
        for key, value in (custom_data or {}).items():
            self.set_custom_data(key, value)
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, dict] = {}      # name -> {type, channel, qos, hash, count}
        self._start = self._end = 0
        self._count = 0
        self._closed = False
        self._file = open(self.mcap_path, "xb")
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._mcap.start(profile="ros2", library=library)
        self._file.flush()
        write_metadata(self.path, self._info())

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()       # also on error: a finished bag beats a truncated one

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        return self._count

    def set_custom_data(self, key: str, value: str) -> None:
        """A `custom_data` entry of metadata.yaml (e.g. the twin's true parameters)."""
        if not isinstance(key, str) or not isinstance(value, str):
            raise BagWriteError(f"custom_data needs str keys and values, got {key!r}: {value!r}")
        self._custom[key] = value

    def add_topic(self, name: str, type_name: str, qos_yaml: str | None = None) -> None:
        """Register a topic; `qos_yaml` is the offered_qos_profiles string (see `qos_yaml()`).

        None records an empty profile list, which `ros2 bag play` answers with its defaults.
        Registering the same topic again with the same type is a no-op.
        """
        with self._lock:
            self._check_open()
            full_type = normalise_type(type_name)
            if name in self._topics:
                if self._topics[name]["type"] != full_type:
                    raise BagWriteError(f"topic {name} is already registered with type "
                                        f"{self._topics[name]['type']}, not {full_type}")
                return
            qos_text = qos_yaml if qos_yaml is not None else ""
            profiles = parse_qos(qos_text)
            if qos_yaml is None:
                qos_text = dump_yaml([])
            digest = type_hash(full_type)
            if full_type not in self._schemas:
                text = message_definition(full_type)
                self._schemas[full_type] = self._mcap.register_schema(full_type, "ros2msg", text.encode("utf-8"))
            channel = self._mcap.register_channel(
                name, "cdr", self._schemas[full_type],
                {"offered_qos_profiles": qos_text, "topic_type_hash": digest})
            self._topics[name] = {"type": full_type, "channel": channel, "qos": profiles,
                                  "hash": digest, "count": 0}

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialised message; times are integer nanoseconds (log = receive time)."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise BagWriteError(f"message data for {topic} must be CDR bytes, got {type(data).__name__}")
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        for label, value in (("log_time_ns", log_time_ns), ("publish_time_ns", publish)):
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**64:
                raise BagWriteError(f"{label} for {topic} must be an int in [0, 2**64), got {value!r}")
        with self._lock:
            self._check_open()
            info = self._topics.get(topic)
            if info is None:
                raise BagWriteError(f"topic {topic} was not added (known: {', '.join(self._topics) or 'none'})")
            info["count"] += 1
            self._mcap.add_message(info["channel"], log_time=log_time_ns, data=bytes(data),
                                   publish_time=publish, sequence=info["count"])
            self._start = log_time_ns if self._count == 0 else min(self._start, log_time_ns)
            self._end = max(self._end, log_time_ns)
            self._count += 1

    def flush(self) -> None:
        """Put every message written so far on disk and rewrite metadata.yaml to match."""
        with self._lock:
            self._check_open()
            self._mcap.flush()
            write_metadata(self.path, self._info())

    def close(self) -> None:
        """Finish the MCAP (metadata record, summary, footer) and write the final metadata.yaml."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                info = self._info()
                self._mcap.add_metadata("rosbag2", {"serialized_metadata": dump_yaml(info)})
                self._mcap.finish()
            finally:
                self._file.close()
            write_metadata(self.path, info)

    def _check_open(self) -> None:
        if self._closed:
            raise BagWriteError(f"bag {self.path} is closed: cannot write to it")

    def _info(self) -> dict:
        topics = [{"name": name, "type": t["type"], "offered_qos_profiles": t["qos"],
                   "type_description_hash": t["hash"], "count": t["count"]}
                  for name, t in self._topics.items()]
        return metadata_dict(self.mcap_path.name, topics, self._start, self._end, self._count,
                             self._custom)
