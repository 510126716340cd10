import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# Nodes keep state under $ROS_HOME (the controller's gains): the suite keeps its own, never the user's ~/.ros.
if "YAW_RETUNER_TEST_ROS_HOME" not in os.environ:
    import tempfile

    os.environ["YAW_RETUNER_TEST_ROS_HOME"] = os.environ["ROS_HOME"] = tempfile.mkdtemp(prefix="yaw_retuner_ros_home_")


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _own_ros_home(tmp_path_factory, monkeypatch):
    """Each test its own $ROS_HOME: what one test's nodes keep (the controller's gains, the tuner's learned
    actuator) never reaches another's."""
    monkeypatch.setenv("ROS_HOME", str(tmp_path_factory.mktemp("ros_home")))


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a multi-process, training or long-graph test (scripts/test.sh --fast "
                                       "leaves these out; the full suite and CI run them)")
