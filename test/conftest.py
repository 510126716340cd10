import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# Nodes keep state under $ROS_HOME (the controller's gains): the suite keeps its own, never the user's ~/.ros.
if "YAW_RETUNER_TEST_ROS_HOME" not in os.environ:
    import tempfile

    os.environ["YAW_RETUNER_TEST_ROS_HOME"] = os.environ["ROS_HOME"] = tempfile.mkdtemp(prefix="yaw_retuner_ros_home_")
