"""yaw_retuner: learned run-time re-tuning of a car's yaw-rate PI controller (ROS 2 Jazzy)."""
__version__ = "0.1.0"
