"""The raw readers of the hot subscriptions agree with rclpy's full deserialisation, field for field."""
import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, JointState

from geometry_msgs.msg import TwistStamped

from yaw_retuner.nodes.fastcdr import imu_yaw_rate, named_vector_raw, twist_speed, twist_yaw_rate


@pytest.mark.parametrize("frame_id", ["", "a", "ab", "abc", "base_link", "x" * 17])
def test_imu_yaw_rate_matches_deserialisation(frame_id):
    rng = np.random.default_rng(len(frame_id))
    for z in list(rng.normal(size=20)) + [math.nan, math.inf, -0.0, 1e-300]:
        m = Imu()
        m.header.stamp.sec, m.header.stamp.nanosec = int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, 10**9))
        m.header.frame_id = frame_id
        m.orientation.w = float(rng.normal())
        m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = 1.5, -2.5, float(z)
        m.angular_velocity_covariance[8] = 0.25
        raw = serialize_message(m)
        back = deserialize_message(raw, Imu)
        stamp, value = imu_yaw_rate(raw)
        assert stamp == back.header.stamp.sec * 10**9 + back.header.stamp.nanosec
        assert value == back.angular_velocity.z or (math.isnan(value) and math.isnan(z))


@pytest.mark.parametrize("names", [[], ["steer"], ["kp", "ti", "applied", "window_start_s", "apply_at_s"],
                                   ["a", "bb", "ccc", "dddd", "eeeee"]])
@pytest.mark.parametrize("frame_id", ["", "tuner", "base_link", "parameter"])
def test_named_vector_raw_matches_deserialisation(names, frame_id):
    rng = np.random.default_rng(7)
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = 12, 340_000_000
    m.header.frame_id = frame_id
    m.name = names
    m.position = [float(v) for v in rng.normal(size=len(names))]
    raw = serialize_message(m)
    stamp, values = named_vector_raw(raw)
    assert stamp == 12_340_000_000
    assert values == dict(zip(m.name, m.position))


def test_velocity_and_effort_do_not_confuse_the_reader():
    m = JointState(name=["steer"], position=[0.1], velocity=[9.0, 9.0], effort=[7.0])
    assert named_vector_raw(serialize_message(m))[1] == {"steer": 0.1}


@pytest.mark.parametrize("frame_id", ["", "a", "base_link", "x" * 13])
def test_twist_yaw_rate_matches_deserialisation(frame_id):
    for z in (0.25, -1e-3, math.inf, 0.0):
        m = TwistStamped()
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 4, 20_000_000, frame_id
        m.twist.linear.x, m.twist.angular.y, m.twist.angular.z = 20.0, 3.0, z
        assert twist_yaw_rate(serialize_message(m)) == (4_020_000_000, z)
        m.twist.linear.x = -z                                   # the speed: linear.x, the same reader
        assert twist_speed(serialize_message(m)) == (4_020_000_000, -z)
