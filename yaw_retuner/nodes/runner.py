"""Start-up and shut-down of one node as a process (`ros2 run yaw_retuner <node>`).

A bad parameter or model is reported on stderr with exit code 2 before the node spins; SIGINT and
SIGTERM stop it cleanly with exit code 0.
"""
from __future__ import annotations

import signal
import sys
from typing import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

__all__ = ["run_node", "StartupError"]


class StartupError(ValueError):
    """A node cannot start with the configuration it was given."""


def _stop_quietly(signum, frame) -> None:
    """Python's part of SIGINT/SIGTERM: nothing. rclpy's own handler shuts the context down, and spin
    returns through ExternalShutdownException; a KeyboardInterrupt raised at a random point (inside a
    finaliser, say) would print a traceback instead."""


def run_node(factory: Callable[..., Node], args=None) -> int:
    signal.signal(signal.SIGINT, _stop_quietly)          # before rclpy.init, which chains to these
    signal.signal(signal.SIGTERM, _stop_quietly)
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
    except _rclpy.RCLError:
        # SIGINT shuts the context down from the signal handler; an executor wait that starts in that
        # moment fails with "context is not valid" instead of raising the shutdown exception.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
