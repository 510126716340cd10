"""Decode CDR (XCDR1, as ROS 2 rmw implementations write it) from a parsed message definition.

Our own decoder, so that reading a bag needs neither rclpy nor the interface packages: every
bag carries its schemas. Layout: a 4-byte encapsulation header (0x00 0x01 = little endian,
0x00 0x00 = big endian), then the fields in order, each primitive aligned to its own size
counted from the end of the header; strings are a uint32 length that includes the NUL, then
the bytes; sequences are a uint32 count, then the elements (aligned only when there are any);
fixed arrays have no count; a message with no fields is one uint8.
"""
from __future__ import annotations

import struct
from collections.abc import Callable

from .errors import DefinitionError
from .msgspec import Field, normalise_type, parse_schema

__all__ = ["CdrDecoder", "PRIMITIVE_FORMATS"]

# primitive -> (struct code, size in bytes); byte and char decode as unsigned integers.
PRIMITIVE_FORMATS: dict[str, tuple[str, int]] = {
    "bool": ("?", 1), "byte": ("B", 1), "char": ("B", 1), "int8": ("b", 1), "uint8": ("B", 1),
    "int16": ("h", 2), "uint16": ("H", 2), "int32": ("i", 4), "uint32": ("I", 4),
    "int64": ("q", 8), "uint64": ("Q", 8), "float32": ("f", 4), "float64": ("d", 8)}
_HEADER = 4
_ENDIAN = {0: ">", 1: "<"}   # representation identifier: CDR_BE, CDR_LE

Reader = Callable[[bytes, int, str], tuple[object, int]]


def _align(pos: int, size: int) -> int:
    return pos + (-(pos - _HEADER) % size)


def _read_string(buf: bytes, pos: int, e: str) -> tuple[str, int]:
    pos = _align(pos, 4)
    (length,) = struct.unpack_from(e + "I", buf, pos)
    pos += 4
    if pos + length > len(buf):
        raise struct.error(f"string of {length} bytes runs past the end of the message")
    text = bytes(buf[pos:pos + max(length - 1, 0)]).decode("utf-8")
    return text, pos + length


def _primitive(base: str) -> Reader:
    if base == "string":
        return _read_string
    if base == "wstring":
        raise DefinitionError("wstring fields are not supported")
    code, size = PRIMITIVE_FORMATS[base]

    def read(buf: bytes, pos: int, e: str) -> tuple[object, int]:
        pos = _align(pos, size)
        return struct.unpack_from(e + code, buf, pos)[0], pos + size
    return read


def _count(buf: bytes, pos: int, e: str, fixed: int | None) -> tuple[int, int]:
    """Element count of an array: fixed, or a sequence's uint32 length prefix."""
    if fixed is not None:
        return fixed, pos
    pos = _align(pos, 4)
    (n,) = struct.unpack_from(e + "I", buf, pos)
    return n, pos + 4


def _repeat(one: Reader, fixed: int | None) -> Reader:
    """Array or sequence of elements read one by one (strings, nested messages)."""
    def read_many(buf: bytes, pos: int, e: str) -> tuple[object, int]:
        n, pos = _count(buf, pos, e, fixed)
        out = []
        for _ in range(n):
            value, pos = one(buf, pos, e)
            out.append(value)
        return out, pos
    return read_many


def _primitive_block(base: str, count_fixed: int | None) -> Reader:
    """Fixed array (count_fixed) or sequence (None) of one primitive; strings go one by one."""
    if base in ("string", "wstring"):
        return _repeat(_primitive(base), count_fixed)
    code, size = PRIMITIVE_FORMATS[base]

    def read_block(buf: bytes, pos: int, e: str) -> tuple[object, int]:
        n, pos = _count(buf, pos, e, count_fixed)
        if n == 0:
            return [], pos
        pos = _align(pos, size)
        if pos + n * size > len(buf):
            raise struct.error(f"{n} x {base} run past the end of the message")
        return list(struct.unpack_from(f"{e}{n}{code}", buf, pos)), pos + n * size
    return read_block


class CdrDecoder:
    """Decode one topic's messages: `CdrDecoder(schema_name, schema_text).decode(data) -> dict`."""

    def __init__(self, schema_name: str, schema_text: str) -> None:
        self.type_name = normalise_type(schema_name)
        self.types: dict[str, list[Field]] = parse_schema(schema_name, schema_text)
        self._readers: dict[str, Reader] = {}
        self._root = self._struct(self.type_name, ())

    def _field(self, f: Field, stack: tuple[str, ...]) -> Reader:
        if f.is_primitive:
            return _primitive(f.base) if f.kind == "scalar" else _primitive_block(f.base, f.size)
        one = self._struct(f.base, stack)
        return one if f.kind == "scalar" else _repeat(one, f.size)

    def _struct(self, type_name: str, stack: tuple[str, ...]) -> Reader:
        if type_name in self._readers:
            return self._readers[type_name]
        if type_name in stack:
            raise DefinitionError(f"{type_name} contains itself: {' -> '.join(stack + (type_name,))}")
        fields = self.types[type_name]
        if not fields:                       # empty message: rosidl adds one uint8 member
            reader = _primitive("uint8")

            def read_empty(buf: bytes, pos: int, e: str) -> tuple[object, int]:
                return {}, reader(buf, pos, e)[1]
            self._readers[type_name] = read_empty
            return read_empty
        parts = [(f.name, self._field(f, stack + (type_name,))) for f in fields]

        def read_struct(buf: bytes, pos: int, e: str) -> tuple[object, int]:
            out = {}
            for name, read in parts:
                out[name], pos = read(buf, pos, e)
            return out, pos
        self._readers[type_name] = read_struct
        return read_struct

    def decode(self, data: bytes | memoryview) -> dict:
        """One serialised message (with its encapsulation header) -> nested dicts and lists."""
        return self.decode_with_end(data)[0]

    def decode_with_end(self, data: bytes | memoryview) -> tuple[dict, int]:
        """The message and the offset where it ends; trailing bytes after it are ignored.

        `rclpy.serialization.serialize_message` pads some messages to Fast-CDR's size estimate
        (JointState with empty float64 lists gains 8 bytes); DDS delivers only `data[:end]`.
        """
        buf = bytes(data)
        if len(buf) < _HEADER:
            raise DefinitionError(f"{self.type_name}: message of {len(buf)} bytes has no CDR header")
        endian = _ENDIAN.get(buf[1]) if buf[0] == 0 else None
        if endian is None:
            raise DefinitionError(f"{self.type_name}: unsupported CDR encapsulation {buf[:2].hex()}")
        try:
            value, end = self._root(buf, _HEADER, endian)
        except (struct.error, UnicodeDecodeError) as exc:
            raise DefinitionError(
                f"{self.type_name}: {len(buf)}-byte message does not match its definition ({exc})") from exc
        return value, end  # type: ignore[return-value]
