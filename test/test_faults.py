"""Faults the loop must survive: the tuner process killed mid-run, bad gains, bad samples."""
import pytest
import os
import signal
import subprocess
import sys
import time


from yaw_retuner.nodes.graph import Graph, GraphConfig

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out


def test_the_loop_goes_on_with_the_last_applied_gains_when_the_tuner_process_is_killed():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    tuner = subprocess.Popen([sys.executable, "-m", "yaw_retuner.nodes.tuner", "--ros-args", "-p", "hop:=250",
                              "-p", "use_sim_time:=true", "-p", "actuator_lag:=0.0", "-p", "sensor_delay:=0"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    # Graph listeners: controller + monitor + the external tuner, so that the first window is whole.
    cfg = GraphConfig(duration_s=200.0, tuner=None, plant={"events": ["10 mu 0.4"], "wait_subscribers": 3,
                                                           "wait_steer_subscribers": 3}, log_level="warn")
    try:
        with Graph(cfg) as g:
            c, plant = g.nodes["controller"], g.nodes["plant"]
            t0 = time.monotonic()
            while not any(src == "tuner" for *_, src in c.applied):
                g.executor.spin_once(timeout_sec=0.01)
                time.sleep(0.0002)      # pace the loop so that the other process keeps up (best-effort yaw rate)
                assert tuner.poll() is None, tuner.stdout.read()
                assert time.monotonic() - t0 < 120, f"tuner applied nothing (plant at {plant.k})"
                assert not plant.finished
            tuner.send_signal(signal.SIGKILL)
            tuner.wait(timeout=10)
            killed_at, n_applied = plant.k, len(c.applied)
            g.run(wall_timeout_s=120)
            assert killed_at < 9000, "the tuner applied nothing in time"
            assert plant.finished and plant.k == 10000
            assert len(c.applied) <= n_applied + 1             # at most one message still in flight
            assert c.pi.gains == c.applied[-1][1:3] and c.applied[-1][3] == "tuner"
            a = g.nodes["monitor"].arrays()
            assert len(a["steer"]["stamp_ns"]) == 10000        # every sample answered, tuner or not
    finally:
        if tuner.poll() is None:
            tuner.kill()
        tuner.communicate(timeout=10)
