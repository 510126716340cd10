"""rosbag2 Jazzy metadata: `metadata.yaml` (version 9) and the QoS profile strings.

The YAML is written by PyYAML's `safe_dump` in rosbag2's key order; `ros2 bag info`, rosbags and
mcap readers parse it like the file rosbag2 itself writes (yaml-cpp's layout differs only in
indentation and quoting).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import yaml

from ..files import atomic_write_text
from .errors import BagError

__all__ = ["METADATA_FILE", "dump_yaml", "load_metadata", "metadata_dict", "parse_qos", "qos_yaml",
           "write_metadata"]

METADATA_FILE = "metadata.yaml"
VERSION = 9
# RMW_DURATION_INFINITE, as rmw reports an unset deadline / lifespan / lease duration.
INFINITE = {"sec": 9223372036, "nsec": 854775807}
_CHOICES = {
    "history": ("keep_last", "keep_all", "system_default", "unknown"),
    "reliability": ("reliable", "best_effort", "system_default", "best_available", "unknown"),
    "durability": ("volatile", "transient_local", "system_default", "best_available", "unknown"),
    "liveliness": ("automatic", "manual_by_topic", "system_default", "best_available", "unknown"),
}


def dump_yaml(value: object) -> str:
    """Block-style YAML in the key order given, no line folding, no trailing newline."""
    return yaml.safe_dump(value, sort_keys=False, allow_unicode=True, default_flow_style=False,
                          width=2 ** 31 - 1).rstrip("\n")


def qos_yaml(reliability: str = "reliable", durability: str = "volatile", depth: int = 10,
             history: str = "keep_last", liveliness: str = "automatic") -> str:
    """One offered QoS profile as rosbag2 Jazzy stores it in the MCAP channel metadata.

    A YAML list of one mapping; deadline, lifespan and liveliness lease are RMW's "infinite",
    which is what rmw reports for publishers that leave them unset.
    """
    given = {"history": history, "reliability": reliability, "durability": durability,
             "liveliness": liveliness}
    for key, val in given.items():
        if val not in _CHOICES[key]:
            raise BagError(f"QoS {key} {val!r} is not one of {', '.join(_CHOICES[key])}")
    if not isinstance(depth, int) or isinstance(depth, bool) or depth < 0:
        raise BagError(f"QoS depth must be an integer >= 0, got {depth!r}")
    profile = {"history": history, "depth": depth, "reliability": reliability,
               "durability": durability, "deadline": dict(INFINITE), "lifespan": dict(INFINITE),
               "liveliness": liveliness, "liveliness_lease_duration": dict(INFINITE),
               "avoid_ros_namespace_conventions": False}
    return dump_yaml([profile])


def parse_qos(text: str) -> list[dict]:
    """An offered_qos_profiles string -> list of profile mappings (empty string -> [])."""
    if not text.strip():
        return []
    try:
        profiles = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BagError(f"offered_qos_profiles is not YAML: {exc}") from exc
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise BagError(f"offered_qos_profiles must be a YAML list of mappings, got {text!r}")
    return profiles


def metadata_dict(file_name: str, topics: Sequence[Mapping[str, object]], start_ns: int,
                  end_ns: int, count: int, custom_data: Mapping[str, str] | None) -> dict:
    """The `rosbag2_bagfile_information` mapping of a one-file MCAP bag, in rosbag2's key order.

    `topics` items hold name, type, offered_qos_profiles (list), type_description_hash, count.
    """
    duration = max(0, end_ns - start_ns) if count else 0
    start = start_ns if count else 0
    info = {
        "version": VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t["name"], "type": t["type"], "serialization_format": "cdr",
                                "offered_qos_profiles": list(t["offered_qos_profiles"]),  # type: ignore[call-overload]
                                "type_description_hash": t["type_description_hash"]},
             "message_count": t["count"]} for t in topics],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": "jazzy",
    }
    return info


def write_metadata(bag_dir: Path, info: Mapping[str, object]) -> None:
    """Write metadata.yaml atomically (temp file + os.replace): a reader never sees half a file."""
    atomic_write_text(bag_dir / METADATA_FILE, dump_yaml({"rosbag2_bagfile_information": info}) + "\n", perm=0o666)


def load_metadata(path: Path) -> dict:
    """Parse a metadata.yaml; BagError (with the reason) when it is not rosbag2 metadata."""
    try:
        doc = yaml.safe_load(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise BagError(f"{path.name} cannot be parsed: {exc}") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("rosbag2_bagfile_information"), dict):
        raise BagError(f"{path.name} has no 'rosbag2_bagfile_information' mapping")
    return doc
