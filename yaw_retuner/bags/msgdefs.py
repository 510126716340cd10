"""Message definitions and type hashes from the installed interface files, as rosbag2 stores them.

rosbag2 (Jazzy, `rosbag2_cpp::LocalMessageDefinitionSource`) writes an MCAP schema of encoding
`ros2msg` as the type's own `.msg` text, then for each nested type not yet emitted (depth first,
the dependencies of one definition in sorted order) a newline, a line of 80 `=`, a line
`MSG: <type as spelled in the field>` and that type's `.msg` text. The same rules are followed
here, byte for byte, so that tools comparing definitions see what a real recorder writes.
"""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

from .errors import DefinitionError, MessageTypeNotFound

__all__ = ["PRIMITIVE_TYPES", "message_definition", "normalise_type", "search_prefixes", "split_type_name",
           "type_hash"]

SEPARATOR = "=" * 80
PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string"})
# rosbag2's MSG_FIELD_TYPE_REGEX: the first word of each line (comments start with '#', never match).
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+", re.ASCII)
_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")
_MAX_DEPTH = 50


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """`sensor_msgs/msg/Imu` or `sensor_msgs/Imu` -> ("sensor_msgs", "msg", "Imu")."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise DefinitionError(f"message type {type_name!r} is not of the form pkg/msg/Type or pkg/Type")
    pkg, namespace, name = match.groups()
    return pkg, namespace or "msg", name


def normalise_type(name: str) -> str:
    """`pkg/Type` or `pkg/msg/Type` -> `pkg/msg/Type`."""
    pkg, namespace, type_ = split_type_name(name)
    return f"{pkg}/{namespace}/{type_}"


def search_prefixes() -> list[Path]:
    """Install prefixes searched for `share/<pkg>/...`: AMENT_PREFIX_PATH first, then sys.prefix."""
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(Path(sys.prefix))
    unique: list[Path] = []
    for p in prefixes:
        if p not in unique:
            unique.append(p)
    return unique


def _interface_file(type_name: str, suffix: str) -> Path:
    pkg, namespace, name = split_type_name(type_name)
    relative = Path("share", pkg, namespace, name + suffix)
    tried = [prefix / relative for prefix in search_prefixes()]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    raise MessageTypeNotFound(
        f"no {suffix} file for message type {type_name}: looked for "
        + ", ".join(str(t) for t in tried) + " (set AMENT_PREFIX_PATH to add install prefixes)")


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        dep = match.group(1)
        if dep in PRIMITIVE_TYPES:
            continue
        deps.add(dep if "/" in dep else f"{package}/{dep}")
    return sorted(deps)   # std::set<std::string> order: byte-wise


def message_definition(type_name: str) -> str:
    """The full `ros2msg` schema text of `type_name`, exactly as rosbag2 Jazzy writes it."""
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise DefinitionError(f"nested types of {type_name} recurse deeper than {_MAX_DEPTH} levels")
        text = _interface_file(name, ".msg").read_bytes().decode("utf-8")
        result = text
        for dep in _dependencies(text, split_type_name(name)[0]):
            if dep not in seen:
                seen.add(dep)
                result += f"\n{SEPARATOR}\nMSG: {dep}\n" + append(dep, depth - 1)
        return result

    return append(type_name, _MAX_DEPTH)


def type_hash(type_name: str) -> str:
    """The `RIHS01_...` type description hash that rosidl generated for `type_name`."""
    pkg, namespace, name = split_type_name(type_name)
    full = f"{pkg}/{namespace}/{name}"
    path = _interface_file(type_name, ".json")
    try:
        hashes = json.loads(path.read_text("utf-8"))["type_hashes"]
        return next(h["hash_string"] for h in hashes if h["type_name"] == full)
    except (ValueError, KeyError, TypeError, StopIteration) as exc:
        raise DefinitionError(f"{path} holds no type hash for {full}") from exc
