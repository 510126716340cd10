"""One topic's decoded messages, and their numeric columns for analysis.

`arrays()` turns the messages into numpy columns keyed by dotted field paths, because replay and
scoring work on time series (`angular_velocity.z`, `stamp_ns`, `position.kp`), not on dicts.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .errors import DefinitionError
from .msgdefs import PRIMITIVE_TYPES

__all__ = ["Field", "TopicData", "schema_fields"]

_FLOAT = {"float32", "float64"}
_INT = {"byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64"}
_HEADER = "std_msgs/msg/Header"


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


def _base(desc: tuple) -> str:
    from rosbags.typesys.base import Nodetype
    node, value = desc
    return value[0] if node == Nodetype.BASE else value


def schema_fields(schema_name: str, text: str) -> dict[str, list[Field]]:
    """The fields of every type an `ros2msg` schema defines (parsed by rosbags), keyed by `pkg/msg/Type`."""
    from rosbags.typesys import TypesysError, get_types_from_msg   # imported when a bag is read (~0.2 s)
    from rosbags.typesys.base import Nodetype
    try:
        types = get_types_from_msg(text, schema_name)
    except (TypesysError, ValueError) as exc:
        raise DefinitionError(f"schema of {schema_name} cannot be parsed: {exc}") from exc
    out: dict[str, list[Field]] = {}
    for name, (_, fields) in types.items():
        out[name] = []
        for fname, (node, value) in fields:
            if node in (Nodetype.BASE, Nodetype.NAME):
                out[name].append(Field(fname, _base((node, value)), "scalar"))
            elif node == Nodetype.ARRAY:
                out[name].append(Field(fname, _base(value[0]), "array", int(value[1])))
            else:
                out[name].append(Field(fname, _base(value[0]), "sequence"))
    for name, fields in out.items():
        for f in fields:
            if not f.is_primitive and f.base not in out:
                raise DefinitionError(
                    f"schema of {schema_name}: {name}.{f.name} has type {f.base}, which the schema "
                    f"does not define (defined: {', '.join(sorted(out))})")
    return out


def _dtype(base: str) -> type | None:
    """Column dtype of a primitive: wide enough to hold every value exactly; None if not numeric."""
    if base == "bool":
        return np.bool_
    if base in _FLOAT:
        return np.float64
    if base in _INT:
        return np.int64
    if base == "uint64":
        return np.uint64
    return None


def _leaves(types: dict[str, list[Field]], type_name: str,
            prefix: tuple[str, ...]) -> Iterator[tuple[tuple[str, ...], type]]:
    """Paths to numeric scalars and fixed numeric arrays, through nested (non-sequence) messages."""
    for f in types.get(type_name, []):
        path = prefix + (f.name,)
        if f.is_primitive:
            dtype = _dtype(f.base)
            if dtype is not None and f.kind in ("scalar", "array"):
                yield path, dtype
        elif f.kind == "scalar":
            yield from _leaves(types, f.base, path)


@dataclass
class TopicData:
    """Messages of one topic in file order, with their log (receive) and publish times in ns.

    The messages are mcap_ros2's decoded objects (fields as attributes: `msg.header.stamp.sec`).
    `definition` maps type names to fields (from the bag's own schema); `arrays()` needs it.
    """

    name: str
    type: str
    messages: list = field(default_factory=list, repr=False)
    log_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    publish_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    definition: dict[str, list[Field]] = field(default_factory=dict, repr=False)

    @property
    def count(self) -> int:
        return len(self.messages)

    def arrays(self) -> dict[str, np.ndarray]:
        """Numeric columns, one row per message.

        Every numeric scalar leaf under its dotted path (`header.stamp.sec`), fixed numeric
        arrays as (n, N) columns, `stamp_ns` (int64) when the type has a std_msgs Header, and
        for messages with a `name` list, each numeric list parallel to it as one column per name
        (`position.kp`), NaN where a message lacks that name.
        """
        n = len(self.messages)
        out: dict[str, np.ndarray] = {}
        for path, dtype in _leaves(self.definition, self.type, ()):
            values = []
            for msg in self.messages:
                value = msg
                for key in path:
                    value = getattr(value, key)
                values.append(list(value) if isinstance(value, bytes) else value)
            column = np.array(values, dtype=dtype)
            out[".".join(path)] = column if n else column.reshape((0,) + column.shape[1:])
        fields = {f.name: f for f in self.definition.get(self.type, [])}
        header = fields.get("header")
        if header is not None and header.base == _HEADER and header.kind == "scalar":
            out["stamp_ns"] = (out["header.stamp.sec"].astype(np.int64) * 1_000_000_000
                               + out["header.stamp.nanosec"].astype(np.int64))
        names = fields.get("name")
        if names is not None and names.base == "string" and names.kind == "sequence":
            out.update(self._named_columns([f.name for f in fields.values() if f.kind == "sequence"
                                            and f.is_primitive and _dtype(f.base) is not None]))
        return out

    def _named_columns(self, vector_fields: list[str]) -> dict[str, np.ndarray]:
        columns: dict[str, np.ndarray] = {}
        for i, msg in enumerate(self.messages):
            labels = msg.name
            for vf in vector_fields:
                values = getattr(msg, vf)
                if len(values) != len(labels):
                    continue          # e.g. JointState.velocity left empty
                for label, value in zip(labels, values):
                    key = f"{vf}.{label}"
                    if key not in columns:
                        columns[key] = np.full(len(self.messages), np.nan)
                    columns[key][i] = value
        return columns
