"""Fault injection across processes: each node of a running lock-step loop is killed
with SIGKILL and started again; the loop resumes within seconds, and the gains in force survive the
controller's restart. And an idle node stops on SIGINT with exit code 0, whenever the signal comes."""
import os
import random
import signal
import subprocess
import sys
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from yaw_retuner.core.loop_state import GainStore
from yaw_retuner.nodes.common import QOS_COMMAND, QOS_LATCHED, TOPICS

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

NODE_ARGS = {
    # The plant drives the loop (its own clock); it starts once the controller and the tuner listen.
    "plant": ["-p", "mu:=0.4", "-p", "wait_subscribers:=2", "-p", "wait_steer_subscribers:=2"],
    "reference": ["-p", "use_sim_time:=true"],
    "controller": ["-p", "use_sim_time:=true"],
    # the README's tuner: told the (default) car's actuator, as measured on the bench
    "tuner": ["-p", "use_sim_time:=true", "-p", "hop:=250", "-p", "actuator_lag:=0.0", "-p", "sensor_delay:=0"],
}
RESUME_S = 20.0          # from the restart command to the loop running again (includes the start-up, ~3-8 s here)


class Watch:
    """The test's own node: counts /steer messages and keeps the /controller/gains messages."""

    def __init__(self, domain: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = Node("watch", context=self.context)
        self.steers = 0
        self.gains: list[tuple[str, float, float]] = []
        self.node.create_subscription(JointState, TOPICS["steer"], self._steer, QOS_COMMAND)
        self.node.create_subscription(JointState, TOPICS["gains_applied"], self._gains, QOS_LATCHED)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _steer(self, msg) -> None:
        self.steers += 1

    def _gains(self, msg) -> None:
        self.gains.append((msg.header.frame_id, msg.position[0], msg.position[1]))

    def spin_until(self, cond, timeout_s: float, what: str, procs) -> float:
        t0 = time.monotonic()
        while not cond():
            self.executor.spin_once(timeout_sec=0.02)
            for name, p in procs.items():
                assert p.poll() is None, f"{name} exited with {p.returncode}:\n{p.stdout.read()[-3000:]}"
            if time.monotonic() - t0 > timeout_s:
                raise AssertionError(f"{what}: not within {timeout_s} s (steer messages {self.steers})")
        return time.monotonic() - t0

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _start(name: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", f"yaw_retuner.nodes.{name}", "--ros-args", *NODE_ARGS[name]],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_every_node_killed_and_restarted_in_turn_the_loop_resumes_and_the_gains_persist(tmp_path):
    domain = 60 + os.getpid() % 40
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp_path / "ros_home"))
    watch = Watch(domain)
    procs = {n: _start(n, env) for n in NODE_ARGS}
    logs: dict[str, str] = {}
    kept = None
    try:
        watch.spin_until(lambda: any(src == "tuner" for src, *_ in watch.gains), 120, "first gains applied", procs)
        for name in NODE_ARGS:
            procs[name].kill()
            procs[name].wait(timeout=10)
            procs[name].stdout.read()
            if name == "controller":                                  # what it had kept when it died
                kept = GainStore(tmp_path / "ros_home" / "yaw_retuner").load()
            t_kill = time.monotonic()
            while time.monotonic() - t_kill < 3.0:                    # 3 s down
                watch.executor.spin_once(timeout_sec=0.02)
            if name != "tuner":
                down = watch.steers
                watch.executor.spin_once(timeout_sec=0.2)
                assert watch.steers - down < 5, f"the loop ran on without the {name}"
            procs[name] = _start(name, env)
            before = watch.steers
            took = watch.spin_until(lambda: watch.steers >= before + 250, RESUME_S, f"loop after the {name}'s restart",
                                    procs)
            print(f"{name}: 250 samples within {took:.1f} s of its restart")
        assert (tmp_path / "ros_home" / "yaw_retuner" / "controller.yaml").is_file()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
            logs[name] = p.stdout.read()
            p.stdout.close()
        watch.close()
    # The restarted controller resumed at the gains it had kept, which were gains the loop had applied.
    # (Its latched first message may be overtaken by a tuner swap before this test's node matches it, so
    # the log says it.)
    assert kept is not None and any(src == "tuner" and (kp, ti) == kept for src, kp, ti in watch.gains), \
        (kept, watch.gains)
    assert f"controller.yaml: kp = {kept[0]:.5g}, Ti = {kept[1]:.5g} s" in logs["controller"], \
        logs["controller"][-2000:]


@pytest.mark.parametrize("attempt", range(3))
def test_an_idle_node_stops_on_one_sigint_with_exit_code_0(tmp_path, attempt):
    """All five nodes start with no traffic at all; each gets one SIGINT at a random moment after it appeared
    on the graph (the moment the signal came used to decide whether it stopped)."""
    domain = 100 + (os.getpid() + attempt) % 50
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp_path))
    names = ("plant", "reference", "controller", "tuner", "recorder")
    args = {"recorder": ["-p", f"path:={tmp_path / 'bag'}"]}
    watch = Watch(domain)
    procs = {n: subprocess.Popen([sys.executable, "-m", f"yaw_retuner.nodes.{n}", "--ros-args", *args.get(n, [])],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) for n in names}
    rng = random.Random(attempt)
    try:
        watch.spin_until(lambda: set(names) <= set(watch.node.get_node_names()), 90, "all nodes up", procs)
        for name in names:
            watch.executor.spin_once(timeout_sec=rng.uniform(0.0, 0.6))
            procs[name].send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                rc = p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} did not stop within 10 s of one SIGINT")
            assert rc == 0, f"{name} exited with {rc}:\n{p.stdout.read()[-2000:]}"
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()
            p.stdout.close()
        watch.close()


# The two ways a stop got lost, made deterministic (the runner's docstring): a signal that comes while the
# context starts (before rclpy's handler is installed), and a context shut down by rclpy's signal thread
# without the executor being woken (the wake-up consumed by a wait that had already checked the context).
_SIGNAL_DURING_INIT = """
import os, signal, sys, rclpy
from yaw_retuner.nodes import runner
from yaw_retuner.nodes.reference import Reference
real_init = rclpy.init
def init(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    return real_init(*args, **kwargs)
rclpy.init = init
sys.exit(runner.run_node(Reference))
"""
_SHUTDOWN_WITHOUT_WAKE = """
import sys, threading, time, rclpy
from yaw_retuner.nodes import runner
from yaw_retuner.nodes.reference import Reference
def stop_behind_the_executors_back():
    time.sleep(2.0)
    rclpy.get_default_context()._Context__context.shutdown()     # what rclpy's signal thread does, no wake-up
threading.Thread(target=stop_behind_the_executors_back, daemon=True).start()
sys.exit(runner.run_node(Reference))
"""

# The third (CI, 2026-12-21): a SIGINT while the executor was being built. rclpy's handler shut the context
# down under it, its guard condition could not be made, and the half-made executor's finaliser printed a
# traceback ("no attribute '_sigint_gc'").
_SIGNAL_WHILE_THE_EXECUTOR_IS_BUILT = """
import os, signal, sys, time
from yaw_retuner.nodes import runner
from yaw_retuner.nodes.reference import Reference
real_executor = runner.SingleThreadedExecutor
def executor(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.5)                      # time for a signal thread to shut the context down, if one does
    return real_executor(*args, **kwargs)
runner.SingleThreadedExecutor = executor
sys.exit(runner.run_node(Reference))
"""


@pytest.mark.parametrize("script", [_SIGNAL_DURING_INIT, _SHUTDOWN_WITHOUT_WAKE, _SIGNAL_WHILE_THE_EXECUTOR_IS_BUILT],
                         ids=["signal-during-init", "shutdown-without-wake", "signal-while-the-executor-is-built"])
def test_a_stop_is_never_lost(tmp_path, script):
    env = dict(os.environ, ROS_DOMAIN_ID=str(150 + os.getpid() % 50), ROS_HOME=str(tmp_path))
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env=env, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        rc = p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail(f"the node did not stop:\n{p.communicate()[0][-2000:]}")
    out = p.communicate()[0]
    assert rc == 0, out
    assert "Traceback" not in out and "context is invalid" not in out, out
