"""Start-up and shut-down of one node as a process (`ros2 run yaw_retuner <node>`).

A bad parameter or model is reported on stderr with exit code 2 before the node spins; SIGINT and
SIGTERM stop it cleanly with exit code 0.
"""
from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

__all__ = ["run_node", "StartupError"]


class StartupError(ValueError):
    """A node cannot start with the configuration it was given."""


def run_node(factory: Callable[..., Node], args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = factory()
        except (StartupError, ValueError, ParameterException, OSError) as e:
            name = getattr(factory, "__name__", "node").lower()
            print(f"yaw_retuner {name}: error: {e}", file=sys.stderr)
            return 2
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
