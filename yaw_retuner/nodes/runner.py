"""Start-up and shut-down of one node as a process (`ros2 run yaw_retuner <node>`).

A bad parameter or model, or `--ros-args` rcl cannot parse, is reported on stderr in one line with exit code 2
before the node spins; SIGINT and
SIGTERM stop it cleanly with exit code 0, at any moment from start-up on.

Why rclpy's own signal handlers are not installed: its C handler shuts the context down from a thread of
its own, at any moment. A signal that came while the executor was being built (its guard conditions need a
valid context) left a half-made executor whose finaliser printed a traceback, and one that came between two
waits left the next wait without end. Here SIGINT and SIGTERM only record the request (`_request_stop`), the
executor never waits longer than `STOP_POLL_S`, and the context is shut down by this module, in the main
thread, after the loop has ended: a stop is seen within that time at whatever moment the signal came.
"""
from __future__ import annotations

import os
import re
import signal
import sys
import tempfile
import threading
from typing import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from ..core.blas import one_blas_thread

__all__ = ["run_node", "StartupError", "STOP_POLL_S"]

STOP_POLL_S = 0.2        # longest wait of the executor: a stop request is seen within this
_stop = threading.Event()


class StartupError(ValueError):
    """A node cannot start with the configuration it was given."""


def _request_stop(signum, frame) -> None:
    """Python's part of SIGINT/SIGTERM: record the request (the spin loop ends at its next check). No
    KeyboardInterrupt: raised at a random point (inside a finaliser, say) it would print a traceback."""
    _stop.set()


def ros_args_error(e: Exception) -> str:
    """rcl's message for arguments it cannot parse, without its source locations (the empty value a shell
    makes of `name:=''` is caught before, by `ros_args_problem`)."""
    text = str(e).removeprefix("failed to initialize rcl: ")
    return re.sub(r"(,? Error: error not set)?, at /\S+:\d+", "", text).strip().rstrip(",")


def ros_args_problem(argv: list[str]) -> str | None:
    """What rcl would refuse in `--ros-args` (and log a line of its own for): a parameter with an empty value, a
    parameters file that cannot be read. None if neither."""
    on, tokens = False, iter(argv)
    for tok in tokens:
        if tok == "--ros-args":
            on = True
        elif tok == "--":
            on = False
        elif on and tok in ("-p", "--param"):
            rule = next(tokens, "")
            if rule.endswith(":=") or ":=" not in rule:
                name = rule.split(":=")[0] or "NAME"
                return (f"{tok} {rule!r}: an empty value is not a value (for an empty string write "
                        f"-p \"{name}:=''\")" if rule.endswith(":=") else f"{tok} {rule!r}: not NAME:=VALUE")
        elif on and tok == "--params-file":
            path = next(tokens, "")
            if not os.path.isfile(path) or not os.access(path, os.R_OK):
                return f"--params-file {path!r}: not a readable file"
    return None


class _stderr_held:
    """File descriptor 2 sent to a temporary file for a block: what the C libraries write there comes out after
    the block (`drop()` discards it: a refusal is then said in one line of ours)."""

    def __enter__(self):
        sys.stderr.flush()
        self._saved, self._file, self._keep = os.dup(2), tempfile.TemporaryFile(), True
        os.dup2(self._file.fileno(), 2)
        return self

    def drop(self) -> None:
        self._keep = False

    def __exit__(self, *exc) -> None:
        sys.stderr.flush()
        os.dup2(self._saved, 2)
        os.close(self._saved)
        if self._keep:
            self._file.seek(0)
            text = self._file.read()
            if text:
                sys.stderr.buffer.write(text)
                sys.stderr.flush()
        self._file.close()


def run_node(factory: Callable[..., Node], args=None) -> int:
    _stop.clear()
    one_blas_thread()
    signal.signal(signal.SIGINT, _request_stop)
    signal.signal(signal.SIGTERM, _request_stop)
    name = getattr(factory, "__name__", "node").lower()
    problem = ros_args_problem(list(sys.argv if args is None else args))
    if problem:
        print(f"yaw_retuner {name}: error: {problem}", file=sys.stderr)
        return 2
    refused = None
    with _stderr_held() as held:                         # rcl logs its own lines when it refuses arguments
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.RCLError as e:                     # --ros-args rcl cannot parse: one line, exit 2
            held.drop()
            refused = ros_args_error(e)
    if refused is not None:
        print(f"yaw_retuner {name}: error: {refused}", file=sys.stderr)
        return 2
    node = executor = None
    try:
        try:
            node = factory()
        except (StartupError, ValueError, ParameterException, OSError) as e:
            print(f"yaw_retuner {name}: error: {e}", file=sys.stderr)
            return 2
        # The first log line of a process maps every loaded module to its file (rclpy's logger locates its
        # caller with `inspect`): 0.2 s on a busy machine, measured. Paid here, not in the first timer callback
        # that logs (it stalled the plant's 50 Hz tick and re-anchored its stamps at a parameter change).
        node.get_logger().info("ready")
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not _stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=STOP_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
