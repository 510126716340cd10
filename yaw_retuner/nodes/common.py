"""What the nodes share: topic names, QoS, stamps, the named-vector message helpers and parameter helpers.

Messages are standard interfaces only (an ament_python package cannot generate its own). A "named vector"
is a `sensor_msgs/JointState` whose `name` labels each entry of `position`: self-describing in
`ros2 topic echo` and in a bag, and stamped.
"""
from __future__ import annotations

import math
from typing import Iterable

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import JointState

__all__ = ["TOPICS", "TYPES", "QOS", "deep", "QOS_SENSOR", "QOS_COMMAND", "QOS_LATCHED", "QOS_CLOCK", "MODES",
           "stamp_ns", "ns_to_time", "named_vector", "read_named", "float_param", "int_param", "string_param",
           "param_or", "accept", "reject"]

TOPICS = {
    "clock": "/clock",                       # rosgraph_msgs/Clock, lock-step only
    "yaw_rate": "/yaw_rate",                 # sensor_msgs/Imu, angular_velocity.z [rad/s]
    "theta": "/plant/theta",                 # JointState: the ground truth, core.plant_config.TRUTH_NAMES
    "speed": "/speed",                       # geometry_msgs/TwistStamped, twist.linear.x [m/s], measured
    "reference": "/yaw_rate_ref",            # geometry_msgs/TwistStamped, twist.angular.z [rad/s]
    "steer": "/steer",                       # JointState [steer rad]
    "gains_applied": "/controller/gains",    # JointState [kp, ti s]
    "gains": "/tuner/gains",                 # JointState [kp, ti, applied, window_start_s, apply_at_s]
    "plant_estimate": "/tuner/plant",        # JointState [mu, mass_delta kg, actuator_lag s, sensor_delay samples]
    "tuner_status": "/tuner/status",         # diagnostic_msgs/DiagnosticArray
    "timing": "/plant/timing",               # JointState [samples, late_steers, missing_steers, max_late_ms], real time
}
MODES = ("lockstep", "realtime")
TYPES = {
    "clock": "rosgraph_msgs/msg/Clock",
    "yaw_rate": "sensor_msgs/msg/Imu",
    "theta": "sensor_msgs/msg/JointState",
    "speed": "geometry_msgs/msg/TwistStamped",
    "reference": "geometry_msgs/msg/TwistStamped",
    "steer": "sensor_msgs/msg/JointState",
    "gains_applied": "sensor_msgs/msg/JointState",
    "gains": "sensor_msgs/msg/JointState",
    "plant_estimate": "sensor_msgs/msg/JointState",
    "tuner_status": "diagnostic_msgs/msg/DiagnosticArray",
    "timing": "sensor_msgs/msg/JointState",
}

QOS_SENSOR = qos_profile_sensor_data                       # best effort, keep last 5
QOS_COMMAND = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
QOS_LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
QOS_CLOCK = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
SUBSCRIBER_DEPTH = 5000       # a window-collecting subscriber holds 20 windows: a burst (a bag played fast) fits


def deep(qos: QoSProfile, depth: int = SUBSCRIBER_DEPTH) -> QoSProfile:
    """The same QoS with a deeper keep-last history, for a subscriber that must not drop samples under load."""
    return QoSProfile(depth=max(depth, qos.depth), reliability=qos.reliability, history=HistoryPolicy.KEEP_LAST,
                      durability=qos.durability)


QOS = {"clock": QOS_CLOCK, "yaw_rate": QOS_SENSOR, "speed": QOS_SENSOR, "theta": QOS_LATCHED, "reference": QOS_COMMAND,
       "steer": QOS_COMMAND, "gains_applied": QOS_LATCHED, "gains": QOS_COMMAND, "plant_estimate": QOS_COMMAND,
       "tuner_status": QOS_COMMAND, "timing": QOS_COMMAND}


def stamp_ns(t) -> int:
    """builtin_interfaces/Time → integer nanoseconds."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def ns_to_time(ns: int, msg_time) -> None:
    """Fill a builtin_interfaces/Time in place from integer nanoseconds."""
    msg_time.sec, msg_time.nanosec = divmod(int(ns), 1_000_000_000)


def named_vector(ns: int, names: Iterable[str], values: Iterable[float], frame_id: str = "") -> JointState:
    msg = JointState()
    ns_to_time(ns, msg.header.stamp)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in values]
    return msg


def read_named(msg: JointState, names: Iterable[str]) -> dict[str, float]:
    """The labelled entries of a named vector; raises ValueError if one is missing or names and values
    do not pair up."""
    if len(msg.name) != len(msg.position):
        raise ValueError(f"message has {len(msg.name)} names ({', '.join(msg.name) or 'none'}) but "
                         f"{len(msg.position)} values")
    table = dict(zip(msg.name, msg.position))
    missing = [n for n in names if n not in table]
    if missing:
        raise ValueError(f"message lacks {', '.join(missing)} (has {', '.join(msg.name) or 'nothing'})")
    return {n: float(table[n]) for n in names}


def _descriptor(text: str, read_only: bool, **ranges) -> ParameterDescriptor:
    # read_only: set at start-up (launch arguments, --ros-args -p, overrides), refused by rclpy afterwards.
    return ParameterDescriptor(description=text, read_only=read_only, **ranges)


def float_param(node: Node, name: str, default: float, lo: float, hi: float, text: str, step: float = 0.0,
                read_only: bool = False):
    d = _descriptor(text, read_only, floating_point_range=[FloatingPointRange(
        from_value=float(lo), to_value=float(hi), step=float(step))])
    return node.declare_parameter(name, float(default), d).value


def int_param(node: Node, name: str, default: int, lo: int, hi: int, text: str, read_only: bool = False):
    d = _descriptor(text, read_only, integer_range=[IntegerRange(from_value=lo, to_value=hi, step=1)])
    return node.declare_parameter(name, int(default), d).value


def string_param(node: Node, name: str, default: str, text: str, choices: tuple[str, ...] | None = None,
                 read_only: bool = False):
    value = node.declare_parameter(name, default, _descriptor(
        text + (f" (one of {', '.join(choices)})" if choices else ""), read_only)).value
    if choices and value not in choices:
        raise ValueError(f"parameter {name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def bool_param(node: Node, name: str, default: bool, text: str, read_only: bool = False) -> bool:
    return bool(node.declare_parameter(name, bool(default), _descriptor(text, read_only)).value)


def param_or(node: Node, name: str, default):
    """Value of a parameter declared without a default (e.g. a string array), or `default`."""
    try:
        return node.get_parameter(name).value
    except ParameterUninitializedException:
        return default


def accept() -> SetParametersResult:
    return SetParametersResult(successful=True)


def reject(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)
