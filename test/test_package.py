"""The ament_python package: package.xml, `colcon build`, and resolution the way `ros2 run` does it."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def test_package_xml_is_format_3_ament_python():
    from catkin_pkg.package import parse_package
    pkg = parse_package(str(ROOT / "package.xml"))
    assert pkg.package_format == 3 and pkg.name == "yaw_retuner"
    assert pkg.get_build_type() == "ament_python"
    assert "rclpy" in {d.name for d in pkg.exec_depends}
    pkg.validate()                     # rejects odd maintainer e-mails, which makes colcon fall back silently


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    colcon = shutil.which("colcon", path=str(VENV_BIN)) or shutil.which("colcon")
    if colcon is None:
        pytest.fail("colcon is not installed: run scripts/setup-venv.sh")
    ws = tmp_path_factory.mktemp("ws")
    listed = subprocess.run([colcon, "list", "--base-paths", str(ROOT)], capture_output=True, text=True,
                            check=True, timeout=120).stdout
    assert "yaw_retuner" in listed and "(ros.ament_python)" in listed, listed
    proc = subprocess.run([colcon, "--log-base", str(ws / "log"), "build", "--base-paths", str(ROOT),
                           "--build-base", str(ws / "build"), "--install-base", str(ws / "install")],
                          capture_output=True, text=True, timeout=600, cwd=ws)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws / "install"


def _sourced(install: Path, command: str) -> subprocess.CompletedProcess:
    # What a user does: source the install space, then run. The venv stays first on PATH.
    script = f'source "{install}/setup.bash" && {command}'
    env = dict(os.environ, PATH=f"{VENV_BIN}:{os.environ['PATH']}")
    return subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120, cwd="/", env=env)


def test_colcon_build_is_found_through_the_ament_index(colcon_install):
    proc = _sourced(colcon_install, "python -c 'from ament_index_python.packages import get_package_prefix as g; "
                                    "import yaw_retuner; print(g(\"yaw_retuner\")); print(yaw_retuner.__file__)'")
    assert proc.returncode == 0, proc.stderr
    prefix, module = proc.stdout.split()
    assert Path(prefix) == colcon_install / "yaw_retuner"
    assert module.startswith(str(colcon_install))          # the installed copy, not the source tree


def test_installed_executable_resolves_and_runs_like_ros2_run(colcon_install):
    # `ros2 run yaw_retuner <exe>` = get_package_prefix('yaw_retuner') / 'lib' / 'yaw_retuner' / <exe>
    proc = _sourced(colcon_install, "python -c 'from ament_index_python.packages import get_package_prefix as g; "
                                    "print(g(\"yaw_retuner\"))'")
    exe = Path(proc.stdout.strip()) / "lib" / "yaw_retuner" / "yaw-retuner"
    assert exe.is_file() and os.access(exe, os.X_OK)
    run = _sourced(colcon_install, f'"{exe}" rule --mu 0.7 --mass-delta 150 --compact')
    assert run.returncode == 0, run.stderr
    assert '"feasible": true' in run.stdout


def test_venv_entry_point():
    exe = VENV_BIN / "yaw-retuner"
    if not exe.exists():
        pytest.skip("not running from the project's .venv")
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("yaw-retuner ")


# -- `ros2 run yaw_retuner <node>`: each node executable, started as ros2 run would, publishes and stops on SIGINT --

NODES = ("plant", "reference", "controller", "tuner")


def _prefix(install: Path) -> Path:
    proc = _sourced(install, "python -c 'from ament_index_python.packages import get_package_prefix as g; "
                             "print(g(\"yaw_retuner\"))'")
    assert proc.returncode == 0, proc.stderr
    return Path(proc.stdout.strip())


def _start(install: Path, exe: Path, ros_args: str) -> subprocess.Popen:
    env = dict(os.environ, PATH=f"{VENV_BIN}:{os.environ['PATH']}", PYTHONUNBUFFERED="1")
    script = f'source "{install}/setup.bash" && exec "{exe}" --ros-args {ros_args}'
    return subprocess.Popen(["bash", "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd="/", env=env)


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    import signal
    proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"did not stop on SIGINT:\n{out}")
    return proc.returncode, out


class _Listener:
    """A node in this test process that waits for one message on a topic."""

    def __init__(self):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        self.ctx = Context()
        rclpy.init(context=self.ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("ros2_run_test", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)

    def wait(self, msg_type, topic, qos, proc, timeout=60.0, feed=None):
        import time
        got = []
        sub = self.node.create_subscription(msg_type, topic, got.append, qos)
        t0 = time.monotonic()
        fed = False
        while not got:
            self.ex.spin_once(timeout_sec=0.05)
            if (feed is not None and not fed and self.node.count_subscribers("/steer") >= 1
                    and time.monotonic() - t0 > 1):
                feed(self)
                fed = True
            if proc.poll() is not None:
                pytest.fail(f"exited early with {proc.returncode}:\n{proc.stdout.read()}")
            if time.monotonic() - t0 > timeout:
                return None
        self.node.destroy_subscription(sub)
        return got[0]

    def close(self):
        import rclpy
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _feed_tuner(listener):
    """250 closed-loop samples of a car of the family (steer, yaw rate and the measured speed, stamped) as the
    controller and plant would send them: the tuner's default model is the real-car family's."""
    import dataclasses
    import time
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Imu, JointState
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.nodes.common import QOS_COMMAND, QOS_SENSOR, named_vector, ns_to_time
    data = generate_e3(1, seed=4, spec=dataclasses.replace(E3Spec(), pacejka_fraction=0.0))
    pu = listener.node.create_publisher(JointState, "/steer", QOS_COMMAND)
    py = listener.node.create_publisher(Imu, "/yaw_rate", QOS_SENSOR)
    pv = listener.node.create_publisher(TwistStamped, "/speed", QOS_SENSOR)
    time.sleep(0.5)
    for k in range(250):
        v = TwistStamped()
        ns_to_time(k * 20_000_000, v.header.stamp)
        v.twist.linear.x = float(data["speed"][0])
        pv.publish(v)
        m = Imu()
        ns_to_time(k * 20_000_000, m.header.stamp)
        m.angular_velocity.z = float(data["y"][0, k])
        py.publish(m)
        pu.publish(named_vector(k * 20_000_000, ("steer",), (data["u"][0, k],)))
        time.sleep(0.002)


@pytest.mark.parametrize("name", NODES)
def test_every_node_starts_through_ros2_run_resolution_publishes_and_stops_on_sigint(colcon_install, name):
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Imu, JointState
    from yaw_retuner.nodes.common import QOS_COMMAND, QOS_LATCHED, QOS_SENSOR
    exe = _prefix(colcon_install) / "lib" / "yaw_retuner" / name
    assert exe.is_file() and os.access(exe, os.X_OK), exe
    case = {
        "plant": ("-p mode:=lockstep -p mu:=0.8", JointState, "/plant/theta", QOS_LATCHED, None),
        "reference": ("-p mode:=realtime -p profile:=sine", TwistStamped, "/yaw_rate_ref", QOS_COMMAND, None),
        "controller": ("-p kp:=0.3 -p ti:=0.11", JointState, "/controller/gains", QOS_LATCHED, None),
        "tuner": ("-p hop:=250 -p apply_mode:=log_only", JointState, "/tuner/gains", QOS_COMMAND, _feed_tuner),
    }[name]
    listener = _Listener()
    proc = _start(colcon_install, exe, case[0])
    try:
        msg = listener.wait(case[1], case[2], case[3], proc, feed=case[4])
        assert msg is not None, f"{name} published nothing on {case[2]}"
        if name == "plant":
            assert dict(zip(msg.name, msg.position))["mu"] == 0.8
            assert listener.wait(Imu, "/yaw_rate", QOS_SENSOR, proc) is not None
        elif name == "controller":
            assert dict(zip(msg.name, msg.position)) == {"kp": 0.3, "ti": 0.11}
        elif name == "tuner":
            g = dict(zip(msg.name, msg.position))
            assert g["applied"] == 0.0 and 0.1 < g["kp"] < 1.0
    finally:
        rc, out = _stop(proc)
        listener.close()
    assert rc == 0, out
    assert "Traceback" not in out, out


@pytest.mark.parametrize("name, ros_args, message", [
    ("tuner", "-p model:=/nonexistent.pt", "cannot use the model"),
    ("plant", "-p plant:=paper -p sensor_delay:=1", "plant:=car"),
    ("reference", "-p profile:=zigzag", "profile must be one of"),
    ("controller", "-p kp:=-1.0", "kp"),
])
def test_a_node_with_bad_parameters_exits_2_before_spinning(colcon_install, name, ros_args, message):
    exe = _prefix(colcon_install) / "lib" / "yaw_retuner" / name
    proc = _start(colcon_install, exe, ros_args)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()                    # it started instead: left running, it would feed every later graph
        out, _ = proc.communicate()
    assert proc.returncode == 2, out
    assert message in out and "Traceback" not in out, out


def test_recorder_starts_through_ros2_run_resolution_records_and_closes_the_bag_on_sigint(colcon_install, tmp_path):
    import time
    from sensor_msgs.msg import JointState
    from yaw_retuner.bags import read_bag
    from yaw_retuner.nodes.common import QOS_COMMAND, named_vector
    exe = _prefix(colcon_install) / "lib" / "yaw_retuner" / "recorder"
    assert exe.is_file() and os.access(exe, os.X_OK), exe
    bag = tmp_path / "bag"
    listener = _Listener()
    proc = _start(colcon_install, exe, f"-p path:={bag}")
    try:
        pub = listener.node.create_publisher(JointState, "/steer", QOS_COMMAND)
        t0 = time.monotonic()
        while pub.get_subscription_count() < 1:
            listener.ex.spin_once(timeout_sec=0.05)
            assert proc.poll() is None and time.monotonic() - t0 < 60
        time.sleep(1.0)
        for k in range(50):
            pub.publish(named_vector(k * 20_000_000, ("steer",), (0.01 * k,)))
            time.sleep(0.005)
        time.sleep(1.0)
    finally:
        rc, out = _stop(proc)
        listener.close()
    assert rc == 0, out
    b = read_bag(bag)
    assert b.problems == [] and b.topics["/steer"].count == 50
