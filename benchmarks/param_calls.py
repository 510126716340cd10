"""Benchmark: what a parameter call costs the real-time plant's 50 Hz timer. Not a test: a measurement.

    .venv/bin/python benchmarks/param_calls.py [--calls 4] [--domain 92] [--json FILE]

The plant node runs as its own process in real time (`-p mode:=realtime`), as the README starts it. Each call
is a fresh process that sets `mu` through the plant's parameter service, as `ros2 param set plant mu 0.6`
does (a new participant, its discovery, the service call). This process records the /yaw_rate samples: their
arrival gaps around each call and the stamps' steps (a step other than Ts is a stamp gap the tuner refuses a
window for). Target: no stamp gap, and no arrival gap above two sample periods (40 ms) at any call.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np

SETTER = textwrap.dedent("""
    import sys, rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    rclpy.init()
    node = Node("param_setter")
    client = AsyncParameterClient(node, "plant")
    if not client.wait_for_services(timeout_sec=20.0):
        sys.exit("the plant's parameter services did not appear")
    future = client.set_parameters([Parameter("mu", value=float(sys.argv[1]))])
    rclpy.spin_until_future_complete(node, future, timeout_sec=10.0)
    result = future.result()
    sys.exit(0 if result is not None and all(r.successful for r in result.results) else 1)
""")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=4)
    ap.add_argument("--domain", type=int, default=92, help="ROS_DOMAIN_ID of the run (default 92)")
    ap.add_argument("--json", help="also write the result to this file")
    a = ap.parse_args()
    os.environ["ROS_DOMAIN_ID"] = str(a.domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Imu
    from yaw_retuner.nodes.common import QOS_SENSOR
    work = Path(tempfile.mkdtemp(prefix="param_calls_"))
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_HOME=str(work / "ros_home"))
    log = work / "plant.log"
    plant = subprocess.Popen([sys.executable, "-m", "yaw_retuner.nodes.plant", "--ros-args", "-p", "mode:=realtime"],
                             stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env)
    rclpy.init()
    rec = Node("param_calls_recorder")
    samples = []
    rec.create_subscription(Imu, "/yaw_rate", lambda m: samples.append(
        (time.monotonic(), m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec)), QOS_SENSOR)
    ex = SingleThreadedExecutor()
    ex.add_node(rec)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    setter = work / "setter.py"
    setter.write_text(SETTER)
    try:
        t_wait = time.monotonic()
        while len(samples) < 100:
            if time.monotonic() - t_wait > 60 or plant.poll() is not None:
                raise SystemExit(f"the plant sent no samples; its log: {log}")
            time.sleep(0.1)
        calls = []
        for i in range(a.calls):
            t0 = time.monotonic()
            rc = subprocess.run([sys.executable, str(setter), str(0.6 + 0.05 * i)], env=env,
                                capture_output=True).returncode
            calls.append((t0, time.monotonic(), rc))
            time.sleep(2.0)
    finally:
        plant.send_signal(signal.SIGINT)
        plant.wait(timeout=20)
        ex.shutdown()
        rclpy.try_shutdown()
    t, stamps = (np.array(c) for c in zip(*samples))
    gaps, steps = np.diff(t), np.diff(stamps) * 1e-9
    out = {"date": time.strftime("%Y-%m-%d"), "samples": int(len(t)), "calls": []}
    for t0, t1, rc in calls:
        sel = (t[1:] > t0) & (t[1:] < t1 + 0.5)
        out["calls"].append({"seconds": round(t1 - t0, 3), "ok": rc == 0,
                             "max_arrival_gap_ms": round(float(gaps[sel].max()) * 1e3, 1) if sel.any() else None,
                             "stamp_gaps": int(np.sum(np.abs(steps[sel] - 0.02) > 0.005))})
    out["stamp_gaps_total"] = int(np.sum(np.abs(steps - 0.02) > 0.005))
    out["re_anchored"] = log.read_text().count("re-anchored")
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
