"""`recorder`: writes the loop's topics into a rosbag2-layout MCAP bag (the serialized CDR as received).

Subscriptions are raw (no deserialisation), with each topic's own QoS (latched topics are picked up on
start). The bag is flushed every `flush_s` of wall time; SIGINT/SIGTERM close it properly (summary,
footer, metadata.yaml), and a hard kill loses at most what came after the last flush.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

from ..bags import BagError, BagWriter, qos_yaml
from .common import QOS, TOPICS, TYPES, deep, float_param, param_or, string_param
from .runner import StartupError, run_node

DEFAULT_TOPICS = tuple(k for k in TOPICS if k != "clock")


def _qos_text(qos) -> str:
    return qos_yaml(reliability="reliable" if qos.reliability == ReliabilityPolicy.RELIABLE else "best_effort",
                    durability="transient_local" if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL else "volatile",
                    depth=qos.depth, history="keep_last" if qos.history == HistoryPolicy.KEEP_LAST else "keep_all")


def message_class(type_name: str):
    """sensor_msgs/msg/Imu → the generated class (rosidl_runtime_py is not on PyPI)."""
    import importlib
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def default_bag_name() -> str:
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


class Recorder(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("recorder", **kwargs)
        path = string_param(self, "path", "", "bag directory to create (empty: ./rosbag2_<date>-<time>)",
                            read_only=True)
        self.declare_parameter("topics", Parameter.Type.STRING_ARRAY, ParameterDescriptor(
            description=f"topics to record, by key or name (default: {', '.join(DEFAULT_TOPICS)})", read_only=True))
        keys = param_or(self, "topics", list(DEFAULT_TOPICS)) or list(DEFAULT_TOPICS)
        flush_s = float_param(self, "flush_s", 1.0, 0.01, 3600.0, "flush the bag to disk this often [s]",
                              read_only=True)
        unknown = [k for k in keys if k not in TOPICS and k not in TOPICS.values()]
        if unknown:
            raise StartupError(f"unknown topics {unknown}; known: {', '.join(TOPICS.values())}")
        keys = [k if k in TOPICS else next(n for n, t in TOPICS.items() if t == k) for k in keys]
        self.path = Path(path or default_bag_name())
        try:
            self.writer = BagWriter(self.path)
        except (BagError, OSError) as e:
            raise StartupError(f"cannot record to {self.path}: {e}") from e
        self.counts = {TOPICS[k]: 0 for k in keys}
        self.errors = 0
        for k in keys:
            self.writer.add_topic(TOPICS[k], TYPES[k], _qos_text(QOS[k]))
            self.create_subscription(message_class(TYPES[k]), TOPICS[k],
                                     lambda data, topic=TOPICS[k]: self._write(topic, data), deep(QOS[k]), raw=True)
        self.create_timer(flush_s, self._flush, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"recording {', '.join(self.counts)} to {self.path}")

    def _write(self, topic: str, data: bytes) -> None:
        try:
            self.writer.write(topic, data, time.time_ns())
            self.counts[topic] += 1
        except (BagError, OSError) as e:
            self.errors += 1
            self.get_logger().error(f"cannot write {topic} to {self.path}: {e}", throttle_duration_sec=5.0)

    def _flush(self) -> None:
        try:
            self.writer.flush()
        except (BagError, OSError) as e:
            self.get_logger().error(f"cannot flush {self.path}: {e}", throttle_duration_sec=5.0)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None) -> int:
    return run_node(Recorder, args)


if __name__ == "__main__":
    sys.exit(main())
