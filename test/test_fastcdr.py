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


def _imu(frame_id: str) -> Imu:
    m = Imu()
    m.header.frame_id = frame_id
    m.orientation_covariance[0] = -1.0
    m.linear_acceleration_covariance[0] = -1.0
    return m


def _twist(frame_id: str) -> TwistStamped:
    m = TwistStamped()
    m.header.frame_id = frame_id
    return m


def _steer(frame_id: str) -> JointState:
    m = JointState()
    m.header.frame_id = frame_id
    m.name, m.position = ["steer"], [0.0]
    return m


WRITERS = [  # (message, its stamp, the fields written per sample)
    (_imu, "header.stamp", ("angular_velocity.z", "angular_velocity_covariance[8]")),
    (_twist, "header.stamp", ("twist.linear.x",)),
    (_twist, "header.stamp", ("twist.angular.z",)),
    (_steer, "header.stamp", ("position[0]",)),
]


@pytest.mark.parametrize("make, stamp, fields", WRITERS)
@pytest.mark.parametrize("frame_id", ["", "a", "abc", "base_link", "x" * 17])
def test_cdr_writer_matches_serialisation(make, stamp, fields, frame_id):
    """The writer's bytes deserialize to the message filled the usual way, value for value, and the raw readers
    read them (the bytes themselves may differ from serialize_message's in padding, which that serializer leaves
    as the memory was); the message it was made from is left as it was."""
    from yaw_retuner.nodes.fastcdr import CdrWriter, _assign
    rng = np.random.default_rng(len(frame_id) + len(fields))
    template = make(frame_id)
    before = deserialize_message(serialize_message(template), type(template))
    write = CdrWriter(template, stamp, fields)
    assert template == before
    for _ in range(50):
        ns = int(rng.integers(0, 2**31 - 1)) * 10**9 + int(rng.integers(0, 10**9))
        values = [float(v) for v in rng.normal(size=len(fields)) * 10.0 ** rng.integers(-6, 6)]
        m = make(frame_id)
        _assign(m, stamp + ".sec", ns // 10**9)
        _assign(m, stamp + ".nanosec", ns % 10**9)
        for f, v in zip(fields, values):
            _assign(m, f, v)
        raw = write(ns, *values)
        assert deserialize_message(raw, type(m)) == m
        reader = {"angular_velocity.z": imu_yaw_rate, "twist.linear.x": twist_speed,
                  "twist.angular.z": twist_yaw_rate}.get(fields[0])
        if reader is not None:
            assert reader(raw) == (ns, values[0])
        else:
            assert named_vector_raw(raw) == (ns, {"steer": values[0]})
    raw = write(5_020_000_000, *([math.nan] * len(fields)))
    back = deserialize_message(raw, type(template))
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (5, 20_000_000)
    fresh = CdrWriter(make(frame_id), stamp, fields)            # no values given: the message's own
    own = make(frame_id)
    _assign(own, stamp + ".sec", 5)
    assert deserialize_message(fresh(5_000_000_000), type(own)) == own


def test_cdr_writer_clock_and_fields_it_cannot_place():
    from rosgraph_msgs.msg import Clock
    from yaw_retuner.nodes.fastcdr import CdrWriter
    write = CdrWriter(Clock(), "clock")
    m = Clock()
    m.clock.sec, m.clock.nanosec = 3, 999_999_999
    assert deserialize_message(write(3_999_999_999), Clock) == m
    for _ in range(20):                      # stale sentinels in the serializer's memory do not mislead the next
        assert deserialize_message(CdrWriter(_steer(""), "header.stamp", ("position[0]",))(7, 0.5),
                                   JointState).position[0] == 0.5
    with pytest.raises(ValueError, match="no field"):      # an empty position: no double to place
        CdrWriter(JointState(), "header.stamp", ("position[0]",))
    with pytest.raises(ValueError, match="no field"):
        CdrWriter(TwistStamped(), "header.stamp", ("twist.linear.q",))


def test_clock_stamp_matches_deserialisation():
    from rosgraph_msgs.msg import Clock
    from yaw_retuner.nodes.fastcdr import clock_stamp
    rng = np.random.default_rng(9)
    for _ in range(50):
        m = Clock()
        m.clock.sec, m.clock.nanosec = int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, 10**9))
        assert clock_stamp(serialize_message(m)) == m.clock.sec * 10**9 + m.clock.nanosec
