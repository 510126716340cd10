"""Real time: the plant counts the steers that come after the tick that should apply them (it then holds the
older steer over that sample) and publishes them per 250 samples on /plant/timing."""
import threading
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from yaw_retuner.nodes.common import QOS_COMMAND, QOS_SENSOR, TOPICS, named_vector, read_named
from yaw_retuner.nodes.plant import TIMING_SAMPLES, Plant

pytestmark = pytest.mark.slow       # real time: 6 s of wall clock


@pytest.mark.parametrize("late_every", [0, 2])
def test_the_plant_counts_the_steers_that_come_after_their_tick(late_every):
    """A controller stand-in answers every sample at once, but every `late_every`-th sample's steer only after
    the next tick (a 30 ms sleep): /plant/timing counts those, and their lateness."""
    ctx = Context()
    rclpy.init(context=ctx, domain_id=77 + late_every, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        plant = Plant(parameter_overrides=[Parameter("mode", value="realtime")], context=ctx)
        ctrl = Node("ctrl", context=ctx)
        pub = ctrl.create_publisher(JointState, TOPICS["steer"], QOS_COMMAND)
        got, n = [], [0]

        def answer(msg: Imu) -> None:
            n[0] += 1
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if late_every and n[0] % late_every == 0:
                time.sleep(0.03)                                  # past the plant's next tick (20 ms)
            pub.publish(named_vector(stamp, ("steer",), (0.0,), "ctrl"))

        ctrl.create_subscription(Imu, TOPICS["yaw_rate"], answer, QOS_SENSOR)
        ctrl.create_subscription(JointState, TOPICS["timing"], lambda m: got.append(read_named(
            m, ("samples", "late_steers", "missing_steers", "max_late_ms"))), QOS_COMMAND)
        ex, other = SingleThreadedExecutor(context=ctx), SingleThreadedExecutor(context=ctx)
        ex.add_node(plant)
        other.add_node(ctrl)                                      # its own thread: its sleep does not stop the plant
        stop = threading.Event()
        worker = threading.Thread(target=lambda: [other.spin_once(timeout_sec=0.005) for _ in iter(stop.is_set, True)])
        worker.start()
        t0 = time.monotonic()
        try:
            while not got and time.monotonic() - t0 < 20:
                ex.spin_once(timeout_sec=0.005)
        finally:
            stop.set()
            worker.join(timeout=5)
        assert got, "no /plant/timing message"
        t = got[0]
        assert t["samples"] == TIMING_SAMPLES
        if late_every:
            assert 0.3 * TIMING_SAMPLES / late_every <= t["late_steers"] <= 1.5 * TIMING_SAMPLES / late_every, t
            assert t["max_late_ms"] > 5.0
        else:
            assert t["late_steers"] <= 5 and t["missing_steers"] <= 5, t         # the first sample's, a hiccup
        ex.shutdown()
        other.shutdown()
        plant.destroy_node()
        ctrl.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
