"""Reading and writing the per-sample messages straight as their CDR bytes (raw subscriptions and publishes).

At 5,000 steps/s the conversion of each received message into a Python object (Imu: header, quaternion,
three vectors, three covariance arrays) costs more than everything the nodes do with it; the hot
subscriptions therefore take the serialized bytes and read only the fields they use. Layout (XCDR1, as
Fast DDS sends it): a 4-byte encapsulation header, then fields at their natural alignment counted from
the end of that header. Big-endian or unexpected data falls back to the full deserialisation; a test
checks both paths against rclpy's `deserialize_message` for many messages.

The publishers of the loop's messages (the yaw rate, the speed, the reference, the steer, /clock) send bytes
too: `CdrWriter` serializes the message once and then only overwrites its stamp and the few doubles that
change per sample (the conversion of a Python message into its C form cost 9-12 µs a publish, raw bytes 4 µs,
measured 2026-12-24). Where each field lies is found by serializing random sentinel values twice, not by a
hand-written layout, and a test checks that the bytes deserialize to the same message for many values.
"""
from __future__ import annotations

import random
import struct

from rclpy.serialization import deserialize_message, serialize_message
from geometry_msgs.msg import TwistStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState

__all__ = ["imu_yaw_rate", "twist_yaw_rate", "twist_speed", "named_vector_raw", "clock_stamp", "CdrWriter"]

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_F64 = struct.Struct("<d")


def _align(pos: int, n: int) -> int:
    # Alignment is relative to the first byte after the 4-byte encapsulation header.
    return 4 + ((pos - 4 + n - 1) // n) * n


def _header(raw: bytes) -> tuple[int, int]:
    """(stamp_ns, offset after header.frame_id)."""
    sec, nsec = _STAMP.unpack_from(raw, 4)
    (n,) = _U32.unpack_from(raw, 12)
    return sec * 1_000_000_000 + nsec, 16 + n


def imu_yaw_rate(raw: bytes) -> tuple[int, float]:
    """(header.stamp [ns], angular_velocity.z) of a serialized sensor_msgs/Imu."""
    if raw[1] == 1:                                   # CDR little-endian
        try:
            stamp, pos = _header(raw)
            pos = _align(pos, 8) + 8 * (4 + 9 + 2)   # orientation (4), its covariance (9), angular_velocity.x/y
            return stamp, _F64.unpack_from(raw, pos)[0]
        except struct.error:
            pass
    m = deserialize_message(raw, Imu)
    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, m.angular_velocity.z


_LINEAR_X, _ANGULAR_Z = 0, 5       # twist's doubles: linear x, y, z, then angular x, y, z


def _twist_value(raw: bytes, index: int) -> tuple[int, float]:
    """(header.stamp [ns], the twist's `index`-th double) of a serialized geometry_msgs/TwistStamped."""
    if raw[1] == 1:
        try:
            stamp, pos = _header(raw)
            return stamp, _F64.unpack_from(raw, _align(pos, 8) + 8 * index)[0]
        except struct.error:
            pass
    m = deserialize_message(raw, TwistStamped)
    t = m.twist
    value = (t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z)[index]
    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, value


def twist_yaw_rate(raw: bytes) -> tuple[int, float]:
    """(header.stamp [ns], twist.angular.z) of a serialized geometry_msgs/TwistStamped (the reference)."""
    return _twist_value(raw, _ANGULAR_Z)


def twist_speed(raw: bytes) -> tuple[int, float]:
    """(header.stamp [ns], twist.linear.x) of a serialized geometry_msgs/TwistStamped (the measured speed)."""
    return _twist_value(raw, _LINEAR_X)


def named_vector_raw(raw: bytes) -> tuple[int, dict[str, float]]:
    """(header.stamp [ns], {name: position}) of a serialized sensor_msgs/JointState used as a named vector."""
    if raw[1] == 1:
        try:
            stamp, pos = _header(raw)
            pos = _align(pos, 4)
            (count,) = _U32.unpack_from(raw, pos)
            pos += 4
            names = []
            for _ in range(count):
                pos = _align(pos, 4)
                (n,) = _U32.unpack_from(raw, pos)
                names.append(raw[pos + 4:pos + 3 + n].decode())
                pos += 4 + n
            pos = _align(pos, 4)
            (m,) = _U32.unpack_from(raw, pos)
            pos = _align(pos + 4, 8)
            values = struct.unpack_from(f"<{m}d", raw, pos)
            return stamp, dict(zip(names, values))
        except (struct.error, UnicodeDecodeError):
            pass
    msg = deserialize_message(raw, JointState)
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, dict(zip(msg.name, msg.position))


def clock_stamp(raw: bytes) -> int:
    """clock [ns] of a serialized rosgraph_msgs/Clock."""
    if raw[1] == 1:
        try:
            sec, nsec = _STAMP.unpack_from(raw, 4)
            return sec * 1_000_000_000 + nsec
        except struct.error:
            pass
    m = deserialize_message(raw, Clock)
    return m.clock.sec * 1_000_000_000 + m.clock.nanosec


def _resolve(msg, path: str):
    """(the object holding the field `path` names — "a.b", "a[3]" — and the last name or index)."""
    parts = path.replace("[", ".[").split(".")
    obj = msg
    for part in parts[:-1]:
        obj = obj[int(part[1:-1])] if part.startswith("[") else getattr(obj, part)
    last = parts[-1]
    return (obj, int(last[1:-1])) if last.startswith("[") else (obj, last)


def _assign(msg, path: str, value) -> None:
    obj, key = _resolve(msg, path)
    if isinstance(key, int):
        obj[key] = value
    else:
        setattr(obj, key, value)


def _read(msg, path: str):
    obj, key = _resolve(msg, path)
    return obj[key] if isinstance(key, int) else getattr(obj, key)


class CdrWriter:
    """The serialized bytes of `msg` with its stamp (the builtin_interfaces/Time at `stamp`, e.g.
    "header.stamp") and the float64 fields `fields` (e.g. "angular_velocity.z", "position[0]") filled per call:
    `writer(stamp_ns, *values)` gives the bytes of the message so filled (what `serialize_message` gives, but for
    padding bytes, which that serializer leaves as they were in memory); fields without a value, and every other
    field, keep the value they had in `msg`. A field that cannot be placed in the serialized bytes raises
    ValueError at construction."""

    def __init__(self, msg, stamp: str, fields: tuple[str, ...] = ()) -> None:
        try:
            time_msg = _read(msg, stamp)
            kept = (time_msg.sec, time_msg.nanosec, [_read(msg, f) for f in fields])
        except (AttributeError, IndexError, ValueError) as e:
            raise ValueError(f"{type(msg).__name__} has no field among {stamp!r}, {', '.join(fields)}: {e}") from e
        try:
            probes = [self._probe(msg, time_msg, fields, rng) for rng in (random.Random(), random.Random())]
        finally:
            time_msg.sec, time_msg.nanosec = kept[0], kept[1]
            for f, v in zip(fields, kept[2]):
                _assign(msg, f, v)
        (raw, stamp_pattern, patterns), (other, other_stamp, others) = probes
        order = "<" if raw[1] == 1 else ">"
        self._stamp = struct.Struct(order + "iI")
        self._value = struct.Struct(order + "d")
        self._stamp_at = self._find(raw, other, stamp_pattern, other_stamp, stamp)
        self._fields_at = tuple(self._find(raw, other, a, b, f) for f, a, b in zip(fields, patterns, others))
        self._buffer = bytearray(raw)
        for at, v in zip(self._fields_at, kept[2]):          # the message's own values where none are given
            self._value.pack_into(self._buffer, at, float(v))
        self.fields = tuple(fields)

    @staticmethod
    def _probe(msg, time_msg, fields, rng: random.Random) -> tuple[bytes, bytes, list[bytes]]:
        """The message serialized with random sentinels in its stamp and fields, and their bytes."""
        sec, nsec = rng.randrange(1, 2**31), rng.randrange(1, 10**9)
        values = [1.0 + rng.random() for _ in fields]
        time_msg.sec, time_msg.nanosec = sec, nsec
        for f, v in zip(fields, values):
            _assign(msg, f, v)
        raw = serialize_message(msg)
        order = "<" if raw[1] == 1 else ">"
        return raw, struct.pack(order + "iI", sec, nsec), [struct.pack(order + "d", v) for v in values]

    @staticmethod
    def _find(raw: bytes, other: bytes, pattern: bytes, other_pattern: bytes, name: str) -> int:
        """The one offset where both serializations hold their sentinel (the serializer leaves its padding bytes
        as the memory was: a sentinel seen once may be a stale copy; two random ones at one offset are not)."""
        found = [i for i in range(len(raw) - len(pattern) + 1)
                 if raw[i:i + len(pattern)] == pattern and other[i:i + len(pattern)] == other_pattern]
        if len(found) != 1:
            raise ValueError(f"cannot place the field {name!r} in the serialized message")
        return found[0]

    def __call__(self, stamp_ns: int, *values: float) -> bytes:
        buf = self._buffer
        self._stamp.pack_into(buf, self._stamp_at, *divmod(int(stamp_ns), 1_000_000_000))
        for at, v in zip(self._fields_at, values):
            self._value.pack_into(buf, at, v)
        return bytes(buf)
