"""`Monitor`: subscribes to every topic of the loop and keeps the samples in memory (demo, tests, benchmark).

Rows are tuples with the stamp in integer nanoseconds first; `arrays()` turns them into numpy arrays.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from .common import QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, stamp_ns
from .plant import THETA_NAMES
from .tuner import PUBLISHED_GAIN_NAMES

COLUMNS = {
    "yaw_rate": ("stamp_ns", "yaw_rate"),
    "reference": ("stamp_ns", "reference"),
    "steer": ("stamp_ns", "steer"),
    "theta": ("stamp_ns",) + THETA_NAMES,
    "gains": ("stamp_ns",) + PUBLISHED_GAIN_NAMES,
    "gains_applied": ("stamp_ns", "kp", "ti"),
}
_PER_SAMPLE = ("yaw_rate", "reference", "steer")     # topics a lock-step re-send can repeat


class Monitor(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("monitor", **kwargs)
        self.rows: dict[str, list[tuple]] = {k: [] for k in COLUMNS}
        self._seen: dict[str, int] = {}
        sub = self.create_subscription
        sub(Imu, TOPICS["yaw_rate"], lambda m: self._row("yaw_rate", m, (m.angular_velocity.z,)), QOS_SENSOR)
        sub(TwistStamped, TOPICS["reference"], lambda m: self._row("reference", m, (m.twist.angular.z,)), QOS_COMMAND)
        for key, qos in (("steer", QOS_COMMAND), ("theta", QOS_LATCHED), ("gains", QOS_COMMAND),
                         ("gains_applied", QOS_LATCHED)):
            sub(JointState, TOPICS[key], lambda m, key=key: self._named(key, m), qos)

    def _named(self, key: str, msg: JointState) -> None:
        table = dict(zip(msg.name, msg.position))
        self._row(key, msg, tuple(table.get(c, np.nan) for c in COLUMNS[key][1:]))

    def _row(self, key: str, msg, values: tuple) -> None:
        s = stamp_ns(msg.header.stamp)
        if key in _PER_SAMPLE and self._seen.get(key, -1) >= s:
            return                                   # a lock-step re-send of a sample already kept
        self._seen[key] = s
        self.rows[key].append((s,) + tuple(float(v) for v in values))

    def arrays(self) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for key, cols in COLUMNS.items():
            data = np.array(self.rows[key], dtype=float).reshape(-1, len(cols))
            out[key] = {c: (data[:, i].astype(np.int64) if c == "stamp_ns" else data[:, i]) for i, c in enumerate(cols)}
        return out
