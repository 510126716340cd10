"""Reading the per-sample messages straight from their CDR bytes (raw subscriptions).

At 5,000 steps/s the conversion of each received message into a Python object (Imu: header, quaternion,
three vectors, three covariance arrays) costs more than everything the nodes do with it; the hot
subscriptions therefore take the serialized bytes and read only the fields they use. Layout (XCDR1, as
Fast DDS sends it): a 4-byte encapsulation header, then fields at their natural alignment counted from
the end of that header. Big-endian or unexpected data falls back to the full deserialisation; a test
checks both paths against rclpy's `deserialize_message` for many messages.
"""
from __future__ import annotations

import struct

from rclpy.serialization import deserialize_message
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Imu, JointState

__all__ = ["imu_yaw_rate", "twist_yaw_rate", "twist_speed", "named_vector_raw"]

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
