"""A recorded demo played into a running tuner at the recorded pace and faster.

    .venv/bin/python benchmarks/replay_at_rate.py [--duration 60] [--rates 1 2 4 8 0] [--json FILE]

Records the demo's loop (lock-step, the paper's twin, the shipped tuner) as a bag, then for each rate starts
a fresh tuner node in this process and `yaw-retuner play BAG --rate R` in another (as `ros2 bag play` would),
and counts the online windows the tuner reproduces bit for bit, the samples it lost, and the player's pace
(rate 0: as fast as it publishes).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from yaw_retuner.bags import read_bag  # noqa: E402
from yaw_retuner.nodes.common import QOS_COMMAND, TOPICS, deep  # noqa: E402
from yaw_retuner.core.scenario import PAPER_TWIN  # noqa: E402
from yaw_retuner.nodes.graph import Graph, GraphConfig  # noqa: E402

INPUTS = ("/yaw_rate", "/steer", "/controller/gains")


def play_once(bag: Path, rate: float, domain: int) -> dict:
    from yaw_retuner.nodes.tuner import Tuner
    context = Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    params = PAPER_TWIN.graph(tuner={"hop": 250})["tuner"]               # the E2 tuner of the recorded twin
    tuner = Tuner(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()], context=context)
    listen = Node("listen", context=context)
    got = {}
    listen.create_subscription(JointState, TOPICS["gains"], lambda m: got.__setitem__(
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, (m.position[0], m.position[1])), deep(QOS_COMMAND))
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(tuner)
    ex.add_node(listen)
    player = subprocess.Popen([sys.executable, "-m", "yaw_retuner.cli", "play", str(bag), "--rate", str(rate),
                               "--topics", *INPUTS, "--wait-subscribers", "1"], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, env=dict(os.environ, ROS_DOMAIN_ID=str(domain)))
    try:
        while player.poll() is None:
            ex.spin_once(timeout_sec=0.01)
        # Until the tuner has taken nothing for a second: played fast, it still works through its queue.
        seen, quiet = -1, time.monotonic()
        while time.monotonic() - quiet < 1.0:
            ex.spin_once(timeout_sec=0.01)
            stream = tuner.core.stream
            taken = stream.buffer.count + stream.pairer.dropped + len(stream.pairer._pending)
            if taken != seen:
                seen, quiet = taken, time.monotonic()
        out = player.communicate()[0].strip()
        return {"got": got, "dropped": tuner.core.stream.pairer.dropped, "player": out}
    finally:
        ex.shutdown()
        tuner.destroy_node()
        listen.destroy_node()
        rclpy.try_shutdown(context=context)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="sim time of the recorded demo [s] (default 60)")
    ap.add_argument("--rates", type=float, nargs="+", default=[1.0, 2.0, 4.0, 8.0, 0.0])
    ap.add_argument("--domain", type=int, default=93)
    ap.add_argument("--json")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="replay_at_rate_"))
    bag = work / "bag"
    t = a.duration
    cfg = GraphConfig(duration_s=t, record=str(bag), log_level="error",
                      **PAPER_TWIN.graph(plant={"events": [f"{t / 3:g} mu 0.4", f"{2 * t / 3:g} mass_delta 200"]},
                                         tuner={"hop": 250}))
    with Graph(cfg) as g:
        wall = g.run(wall_timeout_s=600)
    gains = read_bag(bag).topics["/tuner/gains"].arrays()
    online = {int(s): (kp, ti) for s, kp, ti in zip(gains["stamp_ns"], gains["position.kp"], gains["position.ti"])}
    rows = []
    for rate in a.rates:
        r = play_once(bag, rate, a.domain)
        same = sum(r["got"].get(s) == v for s, v in online.items())
        rows.append({"rate": rate, "online_windows": len(online), "reproduced": same, "windows": len(r["got"]),
                     "samples_lost": r["dropped"], "player": r["player"]})
        print(json.dumps(rows[-1]))
    out = {"recorded_sim_s": t, "recorded_wall_s": wall, "runs": rows}
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
