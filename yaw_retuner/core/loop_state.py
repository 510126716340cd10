"""What the controller decides about time and keeps across restarts, without ROS.

`Timeline` classifies each sample stamp against the last one answered: new, a repeat (a watchdog re-send),
stale, or a restart of the time base (a restarted plant counts from sample 0 again). `stamp_problem` refuses
a stamp far from the node's clock: one sample stamped a day ahead must not make every later sample look
old. `GainStore` keeps the gains in force in a ROS parameter file (`controller: ros__parameters: {kp, ti}`),
so a restarted controller resumes at the last gains applied and the file can also be given to a node with
`--ros-args --params-file`.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import yaml

from ..files import read_side_file
from .datasets import atomic_write_text, not_regular

__all__ = ["Timeline", "stamp_problem", "GainStore", "default_state_dir", "RESTART_NS"]

RESTART_NS = 1_000_000_000      # a stamp this far behind the last answered one: the time base restarted


class Timeline:
    """The last sample stamp answered, and how a new stamp relates to it."""

    def __init__(self, restart_ns: int = RESTART_NS) -> None:
        self.restart_ns = int(restart_ns)
        self.last: int | None = None
        self.restarts = 0

    def classify(self, stamp_ns: int) -> str:
        """"new", "repeat" (the last one again), "stale" (older, within restart_ns) or "restart"."""
        if self.last is None or stamp_ns > self.last:
            return "new"
        if stamp_ns == self.last:
            return "repeat"
        if stamp_ns < self.last - self.restart_ns:
            return "restart"
        return "stale"

    def answered(self, stamp_ns: int) -> None:
        self.last = int(stamp_ns)

    def restart(self) -> None:
        self.last = None
        self.restarts += 1


def stamp_problem(stamp_ns: int, now_ns: int | None, max_skew_ns: int) -> str | None:
    """None if a sample stamp lies within `max_skew_ns` of the node's clock (or the clock is unknown)."""
    if now_ns is None:
        return None
    skew = stamp_ns - now_ns
    if abs(skew) > max_skew_ns:
        return (f"stamped {stamp_ns * 1e-9:.9g} s, {skew * 1e-9:+.4g} s from the node's clock "
                f"(at most ±{max_skew_ns * 1e-9:g} s)")
    return None


def default_state_dir() -> str:
    """$ROS_HOME/yaw_retuner, ROS_HOME defaulting to ~/.ros as in ROS 2."""
    home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return os.path.join(home, "yaw_retuner")


class GainStore:
    """The gains in force, kept in `<directory>/<stem>.yaml` as ROS parameters of `node` (written atomically).
    The stem is the node's fully qualified name (`controller`, `car1__controller` for /car1/controller), so that
    two controllers sharing a directory keep two files."""

    def __init__(self, directory: str | os.PathLike, node: str = "controller", stem: str | None = None) -> None:
        self.node = node
        self.path = Path(directory) / f"{stem or node}.yaml"

    def problem(self) -> str | None:
        """Why the file cannot be kept or read, if something other than a regular file stands in its place."""
        kind = not_regular(self.path)
        return None if kind is None else f"{self.path} is a {kind}, not a regular file"

    def load(self) -> tuple[float, float] | None:
        """(kp, ti) from the file; None if there is none; ValueError if it is unusable."""
        problem = self.problem()
        if problem:
            raise ValueError(problem)
        if not self.path.exists():
            return None
        try:
            doc = yaml.safe_load(read_side_file(self.path))
            params = doc[self.node]["ros__parameters"]
            for name in ("kp", "ti"):
                if isinstance(params[name], bool) or not isinstance(params[name], (int, float)):
                    raise ValueError(f"{name} is {params[name]!r}, not a number")
            kp, ti = float(params["kp"]), float(params["ti"])
        except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{self.path}: not a gains file ({type(e).__name__}: {str(e)[:120]})") from e
        if not (math.isfinite(kp) and math.isfinite(ti)):
            raise ValueError(f"{self.path}: gains not finite")
        return kp, ti

    def save(self, kp: float, ti: float) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = yaml.safe_dump({self.node: {"ros__parameters": {"kp": float(kp), "ti": float(ti)}}},
                              default_flow_style=False)
        return atomic_write_text(self.path, "# the gains in force, kept by the yaw_retuner controller\n" + text)
