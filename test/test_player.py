"""A recorded session played into a running tuner: at the recorded pace and faster, the
tuner in another process sees every sample and reproduces every window of the online run, bit for bit."""
import os
import subprocess
import sys
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from yaw_retuner.bags import read_bag
from yaw_retuner.nodes.common import QOS_COMMAND, TOPICS, deep
from yaw_retuner.core.scenario import PAPER_TWIN
from yaw_retuner.nodes.graph import Graph, GraphConfig
from yaw_retuner.nodes.player import load_messages
from yaw_retuner.nodes.tuner import Tuner

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

TUNER_INPUTS = ("/yaw_rate", "/steer", "/controller/gains")


@pytest.fixture(scope="module")
def online_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("online") / "bag"
    cfg = GraphConfig(duration_s=40.0, record=str(bag), log_level="error",
                      **PAPER_TWIN.graph(plant={"events": ["13 mu 0.4", "26 mass_delta 200"]}, tuner={"hop": 250}))
    with Graph(cfg) as g:
        g.run(wall_timeout_s=120)
    return bag


def _online_windows(bag) -> dict[int, tuple[float, float]]:
    g = read_bag(bag).topics["/tuner/gains"].arrays()
    return {int(s): (kp, ti) for s, kp, ti in zip(g["stamp_ns"], g["position.kp"], g["position.ti"])}


def test_the_player_publishes_the_recorded_bytes_in_receive_order(online_bag):
    msgs, types, problems = load_messages(online_bag, TUNER_INPUTS)
    assert {t for _, t, _ in msgs} == set(TUNER_INPUTS) and problems == []
    assert all(a[0] <= b[0] for a, b in zip(msgs, msgs[1:]))
    assert types["/yaw_rate"] == "sensor_msgs/msg/Imu"
    assert sum(t == "/yaw_rate" for _, t, _ in msgs) >= 2000


# Played at 600 and 1,200 messages/s (6x and 12x a real car's rate), whatever pace the lock-step recording ran
# at on the day: `--rate` is relative to it. A recording that ran 23x real time made "1x" ~2,200/s and "2x"
# ~4,600/s, where best-effort yaw-rate samples were lost in transport by the thousand (twice in a day's full
# runs), which no tuner can recover; benchmarks/replay_at_rate.py measures the higher rates.
def _rate_for(bag, messages_per_s: float) -> float:
    msgs, _, _ = load_messages(bag, TUNER_INPUTS)
    recorded = len(msgs) / max((msgs[-1][0] - msgs[0][0]) * 1e-9, 1e-9)      # messages/s as recorded
    return messages_per_s / recorded


@pytest.mark.parametrize("messages_per_s", [600.0, 1200.0])
def test_a_bag_played_into_a_running_tuner_reproduces_every_online_window(online_bag, messages_per_s):
    rate = _rate_for(online_bag, messages_per_s)
    online = _online_windows(online_bag)
    # Of the 7 windows: the one across the friction drop is inconsistent (once: probation waits), one steers
    # too slowly, two after the load are refused as too uncertain; three publish gains.
    assert len(online) >= 3
    domain = 30 + (os.getpid() + int(messages_per_s) // 600) % 60
    context = Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    params = PAPER_TWIN.graph(tuner={"hop": 250})["tuner"]
    tuner = Tuner(parameter_overrides=[rclpy.parameter.Parameter(k, value=v) for k, v in params.items()],
                  context=context)
    listen = Node("listen", context=context)
    got: dict[int, tuple[float, float]] = {}
    listen.create_subscription(JointState, TOPICS["gains"],
                               lambda m: got.__setitem__(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                                         (m.position[0], m.position[1])), deep(QOS_COMMAND))
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(tuner)
    ex.add_node(listen)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    player = subprocess.Popen([sys.executable, "-m", "yaw_retuner.cli", "play", str(online_bag),
                               "--rate", f"{rate:.6g}",
                               "--topics", *TUNER_INPUTS, "--wait-subscribers", "1"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        t0 = time.monotonic()
        while player.poll() is None and time.monotonic() - t0 < 120:
            ex.spin_once(timeout_sec=0.01)
        # Until the tuner has taken nothing for a second: played fast, it still works through its queue.
        seen, quiet = -1, time.monotonic()
        while time.monotonic() - quiet < 1.0:
            ex.spin_once(timeout_sec=0.01)
            stream = tuner.core.stream
            taken = stream.buffer.count + stream.pairer.dropped + len(stream.pairer._pending)
            if taken != seen:
                seen, quiet = taken, time.monotonic()
        out = player.communicate(timeout=10)[0]
        assert player.returncode == 0, out
        assert tuner.core.stream.pairer.dropped == 0, f"the tuner lost samples: {out}"
        assert got == online, (f"{len(got)} windows against {len(online)} online ({out.strip()}); missing "
                               f"{sorted(set(online) - set(got))}, extra {sorted(set(got) - set(online))}, counts "
                               f"{tuner.counts}")
    finally:
        if player.poll() is None:
            player.kill()
            player.communicate()
        ex.shutdown()
        tuner.destroy_node()
        listen.destroy_node()
        rclpy.try_shutdown(context=context)
