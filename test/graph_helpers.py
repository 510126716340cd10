"""Helpers the graph tests share (not a test module): another node on the graph's domain, and spinning until a
condition holds."""
import time

from rclpy.node import Node
from rclpy.qos import QoSProfile

from yaw_retuner.nodes.graph import Graph


def hostile_publisher(g: Graph, topic: str, msg_type, qos: QoSProfile):
    """A node of some other process on the domain, publishing on `topic`, matched before the loop starts."""
    node = Node("hostile", context=g.context)
    pub = node.create_publisher(msg_type, topic, qos)
    g.executor.add_node(node)
    g.nodes["hostile"] = node
    g.spin_for(0.05)
    assert pub.get_subscription_count() >= 1
    return pub


def spin_until(g: Graph, cond, wall_s: float = 30.0) -> None:
    t0 = time.perf_counter()
    while not cond():
        g.executor.spin_once(timeout_sec=0.01)
        assert time.perf_counter() - t0 < wall_s, "condition not reached"
