"""Parse `ros2msg` schema text (a `.msg` plus `MSG:` sections) into field lists.

The reader decodes CDR from the schema stored in the bag itself, so that a bag stays readable
without the interface packages that recorded it. Accepts both rosbag2's layout (original `.msg`
text with comments, `MSG: pkg/Type`) and the normalised one `rosbags` writes (`MSG: pkg/Type`,
no comments); `MSG: pkg/msg/Type` is accepted too.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import DefinitionError
from .msgdefs import PRIMITIVE_TYPES, split_type_name

__all__ = ["Field", "normalise_type", "parse_schema"]

_SEPARATOR = re.compile(r"^={3,}\s*$", re.MULTILINE)
_CONSTANT = re.compile(r"^\S+\s+[A-Za-z][A-Za-z0-9_]*\s*=")
_FIELD_TYPE = re.compile(
    r"^(?P<base>[A-Za-z][A-Za-z0-9_/]*)(?:<=(?P<strbound>\d+))?"
    r"(?:\[(?P<bounded><=)?(?P<size>\d*)\])?$")


@dataclass(frozen=True)
class Field:
    """One field: `base` is a primitive or a full `pkg/msg/Type`; `kind` is scalar, array or sequence.

    `size` is the length of a fixed array (kind "array") and None otherwise; a bounded sequence
    `T[<=N]` is serialised like an unbounded one, so it is a plain "sequence" here.
    """

    name: str
    base: str
    kind: str
    size: int | None = None

    @property
    def is_primitive(self) -> bool:
        return self.base in PRIMITIVE_TYPES or self.base == "wstring"


def normalise_type(name: str) -> str:
    """`pkg/Type` or `pkg/msg/Type` -> `pkg/msg/Type`."""
    pkg, namespace, type_ = split_type_name(name)
    return f"{pkg}/{namespace}/{type_}"


def _parse_fields(text: str, type_name: str) -> list[tuple[str, str, str, int | None]]:
    fields = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#") or _CONSTANT.match(line):
            continue
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2:
            raise DefinitionError(f"cannot parse line {raw!r} in the definition of {type_name}")
        match = _FIELD_TYPE.match(tokens[0])
        if match is None:
            raise DefinitionError(f"cannot parse field type {tokens[0]!r} in the definition of {type_name}")
        if match["size"] is None:
            kind, size = "scalar", None
        elif match["size"] and not match["bounded"]:
            kind, size = "array", int(match["size"])
        elif match["size"] or not match["bounded"]:
            kind, size = "sequence", None
        else:
            raise DefinitionError(f"bad bound in {tokens[0]!r} in the definition of {type_name}")
        fields.append((tokens[1], match["base"], kind, size))
    return fields


def _resolve(base: str, package: str, known: set[str], type_name: str) -> str:
    if base in PRIMITIVE_TYPES or base == "wstring":
        return base
    if "/" in base:
        return normalise_type(base)
    local = f"{package}/msg/{base}"
    if local not in known and base == "Header":
        return "std_msgs/msg/Header"     # ROS 1 habit that some hand-written definitions keep
    return local


def parse_schema(schema_name: str, text: str) -> dict[str, list[Field]]:
    """All types defined by one schema, keyed by `pkg/msg/Type`; the root is `schema_name`."""
    sections = _SEPARATOR.split(text)
    raw: dict[str, str] = {normalise_type(schema_name): sections[0]}
    for section in sections[1:]:
        body = section.lstrip("\r\n")
        header, _, rest = body.partition("\n")
        header = header.strip()
        if header.startswith("IDL:"):
            raise DefinitionError(f"schema of {schema_name} is IDL, only ros2msg is supported")
        if not header.startswith("MSG:"):
            raise DefinitionError(f"schema of {schema_name}: section without 'MSG:' line: {header!r}")
        raw[normalise_type(header[4:].strip())] = rest
    known = set(raw)
    types: dict[str, list[Field]] = {}
    for name, body in raw.items():
        package = name.split("/", 1)[0]
        types[name] = [Field(fname, _resolve(base, package, known, name), kind, size)
                       for fname, base, kind, size in _parse_fields(body, name)]
    for name, fields in types.items():
        for f in fields:
            if not f.is_primitive and f.base not in types:
                raise DefinitionError(
                    f"schema of {schema_name}: {name}.{f.name} has type {f.base}, which the schema "
                    f"does not define (defined: {', '.join(sorted(types))})")
    return types
