"""`play`: a recorded bag published again on its topics, at the recorded pace (or `rate` times it), as
`ros2 bag play` does — rosbag2 is not on PyPI, and a tuner fed from a bag must be testable.

The messages go out as recorded (their CDR bytes, unchanged: stamps included), ordered by receive time,
with each topic's own QoS (core table of the loop's topics). A topic of the bag that is not one of the
loop's is skipped and named.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterable

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from ..bags.errors import BagError
from ..bags.mcap_scan import scan_mcap
from ..bags.reader import locate_bag
from .common import QOS, TOPICS, deep
from .recorder import message_class

__all__ = ["BagPlayer", "load_messages", "play_bag"]

_KEYS = {topic: key for key, topic in TOPICS.items()}


def load_messages(path: str | Path, topics: Iterable[str] | None = None) -> tuple[list[tuple[int, str, bytes]],
                                                                                  dict[str, str], list[str]]:
    """(log_time_ns, topic, cdr bytes) in receive order, the type of each topic, and what was skipped."""
    problems: list[str] = []
    _, files, _ = locate_bag(Path(path), problems)
    wanted = None if topics is None else {t if t.startswith("/") else TOPICS.get(t, t) for t in topics}
    out, types = [], {}
    for file in files:
        contents = scan_mcap(file)
        problems.extend(contents.problems)
        for m in contents.messages:
            ch = contents.channels.get(m.channel_id)
            if ch is None:
                continue
            if ch.topic not in _KEYS:
                if ch.topic not in types:
                    problems.append(f"{ch.topic}: not a topic of the loop, skipped")
                    types[ch.topic] = ""
                continue
            if wanted is not None and ch.topic not in wanted:
                continue
            schema = contents.schemas.get(ch.schema_id)
            types[ch.topic] = schema.name if schema is not None else ""
            out.append((m.log_time, ch.topic, bytes(m.data)))
    out.sort(key=lambda r: r[0])
    if not out:
        raise BagError(f"{path}: no message of the loop's topics to play")
    return out, {t: ty for t, ty in types.items() if ty}, problems


class BagPlayer:
    """Publishes a bag's messages through `node` at `rate` × the recorded pace (0: as fast as it can)."""

    def __init__(self, node: Node, path: str | Path, rate: float = 1.0, topics: Iterable[str] | None = None) -> None:
        if not rate >= 0:
            raise ValueError(f"rate must be ≥ 0, got {rate!r}")
        self.rate = float(rate)
        self.messages, types, self.problems = load_messages(path, topics)
        self.publishers = {t: node.create_publisher(message_class(ty), t, deep(QOS[_KEYS[t]]))
                           for t, ty in types.items() if any(topic == t for _, topic, _ in self.messages)}
        self.published = 0

    def wait_for_subscribers(self, count: int, timeout_s: float, spin: Callable[[float], None]) -> None:
        """Until each topic has `count` subscribers (a player that starts before its listeners loses the start)."""
        t0 = time.monotonic()
        while any(p.get_subscription_count() < count for p in self.publishers.values()):
            if time.monotonic() - t0 > timeout_s:
                missing = [t for t, p in self.publishers.items() if p.get_subscription_count() < count]
                raise TimeoutError(f"no subscriber on {', '.join(missing)} within {timeout_s:g} s")
            spin(0.01)

    def play(self, spin: Callable[[float], None] | None = None) -> float:
        """Publish every message at its time; `spin(seconds)` is called while waiting. Returns the wall time."""
        t0 = time.monotonic()
        first = self.messages[0][0]
        for log_ns, topic, data in self.messages:
            if self.rate > 0:
                due = t0 + (log_ns - first) * 1e-9 / self.rate
                while (left := due - time.monotonic()) > 0:
                    if spin is not None:
                        spin(min(left, 0.005))
                    else:
                        time.sleep(left)
            self.publishers[topic].publish(data)
            self.published += 1
        return time.monotonic() - t0


def play_bag(path: str | Path, rate: float = 1.0, topics: Iterable[str] | None = None, wait_subscribers: int = 0,
             wait_timeout_s: float = 30.0, warn: Callable[[str], None] = lambda p: None) -> dict:
    """The `play` command: its own node in its own context; Ctrl-C raises KeyboardInterrupt (rclpy's signal
    handlers are not installed)."""
    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = Node("player", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        player = BagPlayer(node, path, rate=rate, topics=topics)
        for problem in player.problems:
            warn(problem)
        spin = lambda s: executor.spin_once(timeout_sec=s)      # noqa: E731
        if wait_subscribers:
            player.wait_for_subscribers(wait_subscribers, wait_timeout_s, spin)
        wall = player.play(spin)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.2:                     # let the last messages leave
            spin(0.02)
        return {"published": player.published, "topics": len(player.publishers), "wall_s": wall}
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
