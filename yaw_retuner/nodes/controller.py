"""`controller`: the yaw-rate PI with hot-swappable gains.

Each yaw-rate sample y_k is answered with the steer u_k = PI(r_k − y_k), stamped with y_k's stamp. In
lock-step the request r_k with the same stamp is awaited (a re-sent y_k gets the same u_k again, the PI is
not stepped twice); in real time the latest request is used. New gains come from the tuner's topic (only
those marked applied, at the sample their `apply_at_s` names) or from `ros2 param set` (next sample); both
are validated, a bad one is logged and the last good gains stay. The swap is bumpless in kp and Ti
(core.pi.PIController). The controller never waits for the tuner: if the tuner dies, the loop goes on.

Every field of a gains message is range-checked (an apply time beyond `max_apply_ahead_s` of the loop's
time is refused; at most MAX_SCHEDULED swaps wait at once), a yaw-rate sample stamped more than
`max_stamp_skew_s` from the node's clock is refused with a log line, and a stamp far behind the last one
answered (a restarted plant counts from 0 again) restarts the PI's state at the gains in force. Those gains
are kept in `<state_dir>/controller.yaml` (a ROS parameter file), and a restarted controller resumes at them.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

from geometry_msgs.msg import TwistStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from ..core.loop_state import GainStore, Timeline, default_state_dir, stamp_problem
from ..core.pi import DEFAULT_STEER_LIMIT_RAD, PIController
from ..core.rule import tune
from ..core.signals import PRBS_PERIOD, prbs_sequence
from ..core.vehicle import NOMINAL, NOMINAL_MASS_DELTA, NOMINAL_MU
from .common import MODES, QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, deep, float_param, int_param, \
    named_vector, ns_to_time, read_named, reject, string_param
from .fastcdr import imu_yaw_rate, twist_yaw_rate
from .runner import run_node

KP_RANGE = (1e-3, 10.0)
TI_RANGE = (1e-3, 10.0)     # s
MAX_SCHEDULED = 16          # swaps waiting for their apply time at once
MAX_REQUESTS = 5000         # lock-step requests held ahead of their samples (the reference sends ≤ 1,000 ahead)


def gains_problem(kp: float, ti: float) -> str | None:
    """None if (kp, Ti) may reach the PI, else the reason (finite, > 0, inside the declared ranges)."""
    for name, v, (lo, hi) in (("kp", kp, KP_RANGE), ("ti", ti, TI_RANGE)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            return f"{name} = {v!r} is not finite"
        if not lo <= v <= hi:
            return f"{name} = {v:.6g} outside [{lo:g}, {hi:g}]"
    return None


class Controller(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("controller", **kwargs)
        nominal = tune(NOMINAL_MU, NOMINAL_MASS_DELTA, NOMINAL)
        self.mode = string_param(self, "mode", "lockstep", "timing mode", MODES)
        kp = float_param(self, "kp", float(nominal.kp), *KP_RANGE, "proportional gain [rad/(rad/s)]")
        ti = float_param(self, "ti", float(nominal.ti), *TI_RANGE, "integral time [s]")
        limit = float_param(self, "steer_limit_deg", math.degrees(DEFAULT_STEER_LIMIT_RAD), 0.1, 45.0,
                            "steer saturation [deg]")
        self.dither_rad = math.radians(float_param(self, "dither_deg", 0.0, 0.0, 5.0,
                                                   "PRBS dither added to the steer [deg] (0: none)"))
        self.dither_offset = int_param(self, "dither_offset", 0, 0, PRBS_PERIOD - 1, "PRBS phase at sample 0")
        self.max_skew_ns = round(1e9 * float_param(
            self, "max_stamp_skew_s", 1.0, 0.001, 86_400.0,
            "refuse a yaw-rate sample stamped further than this from the node's clock [s]"))
        self.max_ahead_ns = round(1e9 * float_param(
            self, "max_apply_ahead_s", 60.0, 0.0, 86_400.0,
            "refuse gains whose apply time lies further than this after the loop's time [s]"))
        state_dir = string_param(self, "state_dir", default_state_dir(),
                                 "directory of controller.yaml, the gains in force kept across restarts (empty: none)")
        restore = bool(self.declare_parameter("restore_gains", True, ParameterDescriptor(
            description="start from the gains kept in state_dir, over the kp and ti parameters")).value)
        self.store = GainStore(Path(state_dir)) if state_dir else None
        source = "initial"
        if self.store is not None and restore:
            kp, ti, source = self._restore(kp, ti)
        self.pi = PIController(kp, ti, NOMINAL.ts_s, math.radians(limit))
        self._prbs = prbs_sequence()
        self._samples = 0
        # (apply_at_ns, kp, ti, source, stamp of the loop when it arrived)
        self.scheduled: list[tuple[int, float, float, str, int | None]] = []
        self.applied: list[tuple[int, float, float, str]] = [(0, kp, ti, source)]
        self.rejected = 0
        self.timeline = Timeline()
        # Stamp checks against the node's clock: in real time, or in lock-step on sim time (decided here, not per
        # sample; _param_set follows a change of use_sim_time).
        self._clock_says_time = self.mode != "lockstep" or bool(self.get_parameter("use_sim_time").value)
        self._requests: dict[int, float] = {}
        self._waiting: dict[int, float] = {}
        self._latest_r, self._answered = 0.0, None         # (stamp, u) of the last sample answered
        self._mirroring = False
        self.pub_steer = self.create_publisher(JointState, TOPICS["steer"], QOS_COMMAND)
        self._steer_msg = named_vector(0, ("steer",), (0.0,), "base_link")
        self.pub_gains = self.create_publisher(JointState, TOPICS["gains_applied"], QOS_LATCHED)
        # A second of samples queued: a callback held up (a parameter call, a swap) must not lose any.
        self.create_subscription(Imu, TOPICS["yaw_rate"], self._on_yaw_rate, deep(QOS_SENSOR, 50), raw=True)
        self.create_subscription(TwistStamped, TOPICS["reference"], self._on_reference, QOS_COMMAND, raw=True)
        self.create_subscription(JointState, TOPICS["gains"], self._on_gains, QOS_COMMAND)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._param_set)
        if source != "initial":
            self._mirror(kp, ti)
        self.pub_gains.publish(named_vector(0, ("kp", "ti"), (kp, ti), source))

    # -- kept gains -----------------------------------------------------------------------------------------
    def _restore(self, kp: float, ti: float) -> tuple[float, float, str]:
        try:
            kept = self.store.load()
        except ValueError as e:
            self.get_logger().error(f"kept gains not used: {e}; starting from kp = {kp:.5g}, Ti = {ti:.5g} s")
            return kp, ti, "initial"
        if kept is None:
            return kp, ti, "initial"
        problem = gains_problem(*kept)
        if problem:
            self.get_logger().error(f"kept gains in {self.store.path} not used: {problem}")
            return kp, ti, "initial"
        self.get_logger().info(f"gains restored from {self.store.path}: kp = {kept[0]:.5g}, Ti = {kept[1]:.5g} s "
                               "(restore_gains:=false starts from the kp and ti parameters)")
        return kept[0], kept[1], "restored"

    def _keep(self, kp: float, ti: float) -> None:
        if self.store is None:
            return
        try:
            self.store.save(kp, ti)
        except OSError as e:
            self.get_logger().error(f"cannot keep the gains in {self.store.path}: {e}", throttle_duration_sec=10.0)

    def _now_ns(self) -> int | None:
        """The node's clock for stamp checks; None where it says nothing (lock-step before the first /clock,
        or lock-step on the wall clock, whose stamps count from 0)."""
        if not self._clock_says_time:
            return None
        now = self.get_clock().now().nanoseconds
        return now if now > 0 else None

    # -- gains ----------------------------------------------------------------------------------------------
    def _validate(self, params: list[Parameter]):
        new = {p.name: p.value for p in params}
        if "mode" in new and new["mode"] != self.mode:
            return reject("mode is fixed at start-up")
        for name, now in (("steer_limit_deg", math.degrees(self.pi.steer_limit_rad)),
                          ("dither_deg", math.degrees(self.dither_rad)), ("dither_offset", self.dither_offset),
                          *((n, self.get_parameter(n).value) for n in
                            ("max_stamp_skew_s", "max_apply_ahead_s", "state_dir", "restore_gains"))):
            if name in new and new[name] != now:
                return reject(f"{name} is fixed at start-up")
        kp, ti = self.pi.gains
        problem = gains_problem(new.get("kp", kp), new.get("ti", ti))
        return reject(problem) if problem else accept()

    def _param_set(self, params: list[Parameter]) -> None:
        if any(p.name == "use_sim_time" for p in params):
            self._clock_says_time = self.mode != "lockstep" or bool(self.get_parameter("use_sim_time").value)
        if self._mirroring or not any(p.name in ("kp", "ti") for p in params):
            return
        kp, ti = self.get_parameter("kp").value, self.get_parameter("ti").value
        self.scheduled.append((-1, kp, ti, "parameter", None))      # next sample
        self.scheduled.sort(key=lambda s: s[0])

    def _on_gains(self, msg: JointState) -> None:
        try:
            g = read_named(msg, ("kp", "ti", "applied", "apply_at_s"))
        except ValueError as e:
            self.rejected += 1
            self.get_logger().error(f"gains message rejected: {e}")
            return
        if g["applied"] not in (0.0, 1.0):
            problem = f"applied = {g['applied']!r} is neither 0 nor 1"
        elif g["applied"] != 1.0:
            return                                              # a log-only proposal
        else:
            problem = gains_problem(g["kp"], g["ti"]) or self._apply_time_problem(g["apply_at_s"])
        if problem is None and len(self.scheduled) >= MAX_SCHEDULED:
            problem = f"{len(self.scheduled)} swaps already wait for their apply time"
        if problem:
            self.rejected += 1
            kp, ti = self.pi.gains
            self.get_logger().error(f"gains from the tuner rejected: {problem}; keeping kp = {kp:.5g}, Ti = {ti:.5g} s")
            return
        self.scheduled.append((round(g["apply_at_s"] * 1e9), g["kp"], g["ti"], "tuner", self.timeline.last))
        self.scheduled.sort(key=lambda s: s[0])

    def _apply_time_problem(self, at_s: float) -> str | None:
        if not math.isfinite(at_s):
            return f"apply_at_s = {at_s!r} is not finite"
        if at_s < 0:
            return f"apply_at_s = {at_s:.6g} is negative"
        loop = self.timeline.last if self.timeline.last is not None else (self._now_ns() or 0)
        ahead = at_s - loop * 1e-9
        if ahead > self.max_ahead_ns * 1e-9:
            return (f"apply_at_s = {at_s:.6g} lies {ahead:.4g} s after the loop's time {loop * 1e-9:.6g} s "
                    f"(max_apply_ahead_s {self.max_ahead_ns * 1e-9:g})")
        return None

    def _take_scheduled(self, stamp: int) -> None:
        while self.scheduled and self.scheduled[0][0] <= stamp:
            at, kp, ti, source, arrived = self.scheduled.pop(0)
            # Late only if the loop had passed the apply time when the message came (not when it came early
            # and the next sample's stamp lies a little after the apply time).
            if 0 <= at and arrived is not None and arrived - at >= round(self.pi.ts_s * 1e9):
                self.get_logger().warning(f"gains arrived {(arrived - at) * 1e-9:.3f} s after their apply time")
            self.pi.set_gains(kp, ti)
            self.applied.append((stamp, kp, ti, source))
            self.pub_gains.publish(named_vector(stamp, ("kp", "ti"), (kp, ti), source))
            if source != "parameter":
                self._mirror(kp, ti)
            self._keep(kp, ti)
            self.get_logger().info(f"gains from {source}: kp = {kp:.5g}, Ti = {ti:.5g} s")

    def _mirror(self, kp: float, ti: float) -> None:
        """The kp and ti parameters follow the gains in force (without scheduling them again)."""
        self._mirroring = True
        try:
            self.set_parameters([Parameter("kp", value=kp), Parameter("ti", value=ti)])
        finally:
            self._mirroring = False

    # -- control --------------------------------------------------------------------------------------------
    def _on_reference(self, raw: bytes) -> None:
        stamp, r = twist_yaw_rate(raw)
        if not math.isfinite(r):
            self.get_logger().error("reference rejected: not finite", throttle_duration_sec=1.0)
            return
        self._latest_r = r
        if self.mode == "lockstep":
            if len(self._requests) >= MAX_REQUESTS and stamp not in self._requests:
                self.get_logger().error(f"reference at {stamp * 1e-9:.3f} s dropped: {MAX_REQUESTS} requests already "
                                        "wait for their samples", throttle_duration_sec=1.0)
                return
            self._requests[stamp] = r
            if stamp in self._waiting:
                self._answer(stamp, self._waiting.pop(stamp), r)

    def _on_yaw_rate(self, raw: bytes) -> None:
        stamp, y = imu_yaw_rate(raw)
        problem = stamp_problem(stamp, self._now_ns(), self.max_skew_ns)
        if problem:
            self.get_logger().error(f"yaw-rate sample rejected: {problem}", throttle_duration_sec=1.0)
            return
        kind = self.timeline.classify(stamp)
        if kind == "restart":
            self.get_logger().warning(
                f"the loop's time went back from {self.timeline.last * 1e-9:.3f} s to {stamp * 1e-9:.3f} s "
                "(a restarted plant?): the PI starts again from rest at the gains in force")
            self._restart()
        elif kind == "repeat":
            self._publish(stamp, self._answered[1])             # a re-sent sample: same answer
            return
        elif kind == "stale":
            return
        if not math.isfinite(y):
            self.get_logger().error(f"yaw rate not finite at {stamp * 1e-9:.3f} s: holding the steer",
                                    throttle_duration_sec=1.0)
            self._answer(stamp, None, self._latest_r)
            return
        if self.mode != "lockstep":
            self._answer(stamp, y, self._latest_r)
        elif stamp in self._requests:
            self._answer(stamp, y, self._requests[stamp])
        else:
            self._waiting[stamp] = y

    def _restart(self) -> None:
        new_time = self.timeline.last - self.timeline.restart_ns   # requests before this belong to the new time
        self.timeline.restart()
        self.pi.reset()
        self._answered = None
        self._requests = {s: r for s, r in self._requests.items() if s < new_time}
        self._waiting.clear()
        self._samples = 0
        self.scheduled = [s for s in self.scheduled if s[0] < 0]   # parameter swaps only: apply times belong to the old time

    def _answer(self, stamp: int, y: float | None, r: float) -> None:
        self._take_scheduled(stamp)
        if y is None:                                           # no measurement: hold, do not integrate
            u = self._answered[1] if self._answered else 0.0
        else:
            u = self.pi.step(r - y)
        if self.dither_rad > 0:                                 # as E2: after the PI and its saturation
            k = stamp // round(self.pi.ts_s * 1e9) if self.mode == "lockstep" else self._samples
            u += self.dither_rad if self._prbs[(self.dither_offset + k) % PRBS_PERIOD] == 1 else -self.dither_rad
        self._samples += 1
        self._answered = (stamp, u)
        self.timeline.answered(stamp)
        for d in (self._requests, self._waiting):
            for s in [s for s in d if s <= stamp]:
                del d[s]
        self._publish(stamp, u)

    def _publish(self, stamp: int, u: float) -> None:
        msg = self._steer_msg                              # one message object, refilled (publish copies it)
        ns_to_time(stamp, msg.header.stamp)
        msg.position = [u]
        self.pub_steer.publish(msg)


def main(args=None) -> int:
    return run_node(Controller, args)


if __name__ == "__main__":
    sys.exit(main())
