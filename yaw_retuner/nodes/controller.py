"""`controller`: the yaw-rate PI with hot-swappable gains.

Each yaw-rate sample y_k is answered with the steer u_k = PI(r_k − y_k), stamped with y_k's stamp. In
lock-step the request r_k with the same stamp is awaited (a re-sent y_k gets the same u_k again, the PI is
not stepped twice); in real time the latest request is used. New gains come from the tuner's topic (only
those marked applied, at the sample their `apply_at_s` names) or from `ros2 param set` (next sample); both
are validated, a bad one is logged and the last good gains stay. The swap is bumpless in kp and Ti
(core.pi.PIController); the schedule, the lock-step pairing and the dither are core.control_loop's. The
controller never waits for the tuner: if the tuner dies, the loop goes on.

Every field of a gains message is range-checked (an apply time beyond `max_apply_ahead_s` of the loop's
time is refused; at most MAX_SCHEDULED swaps wait at once), a yaw-rate sample stamped more than
`max_stamp_skew_s` from the node's clock is refused with a log line, and a stamp far behind the last one
answered (a restarted plant counts from 0 again) restarts the PI's state at the gains in force. Those gains
are kept in `<state_dir>/controller.yaml` (a ROS parameter file), and a restarted controller resumes at them.
"""
from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from ..core.control_loop import (KP_RANGE, MAX_REQUESTS, MAX_SCHEDULED, TI_RANGE, Dither, GainSchedule,
                                 LockstepPairs, Swap, apply_time_problem, gains_problem)
from ..core.envelope import ENVELOPE_FILE, PAIR_MIN_MARGIN_DEG, GainEnvelope, PairCheck, StepBudget, \
    compute_envelope
from ..core.loop_state import GainStore, Timeline, default_state_dir, stamp_problem
from ..core.pi import DEFAULT_STEER_LIMIT_RAD, PIController
from ..core.plant_config import PlantConfig
from ..core.scenario import NODE_DEFAULTS
from ..core.signals import PRBS_PERIOD
from ..core.vehicle import NOMINAL
from ..core.vehicle_file import vehicle_of
from ..resources import shipped_model
from .common import MODES, QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, bool_param, deep, float_param, \
    int_param, named_vector, read_named, reject, string_param
from .fastcdr import CdrWriter, imu_yaw_rate, twist_speed, twist_yaw_rate
from .runner import StartupError, run_node

DESCRIBED_ENVELOPE_POINTS = 5      # another car's envelope: R over 5 μ × 3 ΔM × 4 τ × 3 d per speed

__all__ = ["Controller", "KP_RANGE", "TI_RANGE", "MAX_SCHEDULED", "MAX_REQUESTS", "gains_problem", "main"]


class Controller(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("controller", **kwargs)
        self.mode = string_param(self, "mode", "lockstep", "timing mode", MODES, read_only=True)
        ts_s = float_param(self, "ts_s", PlantConfig.ts_s, 1e-4, 0.1, "sample time [s]", read_only=True)
        kp0, ti0 = NODE_DEFAULTS.with_plant(ts_s=ts_s).plant.dry_road_gains()        # the plant node's default
        kp = float_param(self, "kp", kp0, *KP_RANGE, "proportional gain [rad/(rad/s)] (default: the rule's on the "
                         "plant node's default car)")
        ti = float_param(self, "ti", ti0, *TI_RANGE, "integral time [s]")
        limit = float_param(self, "steer_limit_deg", math.degrees(DEFAULT_STEER_LIMIT_RAD), 0.1, 45.0,
                            "steer saturation [deg]", read_only=True)
        dither_rad = math.radians(float_param(self, "dither_deg", 0.0, 0.0, 5.0,
                                              "PRBS dither added to the steer [deg] (0: none)", read_only=True))
        self.dither = Dither(dither_rad, int_param(self, "dither_offset", 0, 0, PRBS_PERIOD - 1,
                                                   "PRBS phase at sample 0", read_only=True))
        self.max_skew_ns = round(1e9 * float_param(
            self, "max_stamp_skew_s", 1.0, 0.001, 86_400.0,
            "refuse a yaw-rate sample stamped further than this from the node's clock [s]", read_only=True))
        self.max_ahead_ns = round(1e9 * float_param(
            self, "max_apply_ahead_s", 60.0, 0.0, 86_400.0,
            "refuse gains whose apply time lies further than this after the loop's time [s]", read_only=True))
        self.max_late_ns = round(1e9 * float_param(
            self, "max_apply_late_s", 5.0, 0.0, 86_400.0,
            "refuse gains that arrive more than this after their apply time [s] (default: one window)",
            read_only=True))
        state_dir = string_param(self, "state_dir", default_state_dir(),
                                 "directory of controller.yaml, the gains in force kept across restarts (empty: none)",
                                 read_only=True)
        restore = bool_param(self, "restore_gains", True,
                             "start from the gains kept in state_dir, over the kp and ti parameters", read_only=True)
        self._declare_guards()
        self._speed: float | None = None                    # measured, for the envelope
        stem = self.get_fully_qualified_name().strip("/").replace("/", "__")
        self.store = GainStore(Path(state_dir), self.get_name(), stem) if state_dir else None
        if self.store is not None and self.store.problem():    # a link, FIFO or directory: neither read nor written
            self.get_logger().error(f"{self.store.problem()}: the gains are not restored from it and not kept "
                                    "(remove it, or give another state_dir)")
            self.store = None
        source = "initial"
        if self.store is not None and restore:
            kp, ti, source = self._restore(kp, ti)
        self.pi = PIController(kp, ti, ts_s, math.radians(limit))
        self._samples = 0
        self.scheduled = GainSchedule()
        self.applied: list[tuple[int, float, float, str]] = [(0, kp, ti, source)]
        self.rejected = 0
        self.limited = 0                                    # tuner swaps cut to max_gain_ratio
        self.timeline = Timeline()
        # Stamp checks against the node's clock: in real time, or in lock-step on sim time (decided here, not per
        # sample; _param_set follows a change of use_sim_time).
        self._clock_says_time = self.mode != "lockstep" or bool(self.get_parameter("use_sim_time").value)
        self.pairs = LockstepPairs()
        self._latest_r, self._answered = 0.0, None         # (stamp, u) of the last sample answered
        self._mirroring = False
        self.pub_steer = self.create_publisher(JointState, TOPICS["steer"], QOS_COMMAND)
        self._steer_bytes = CdrWriter(named_vector(0, ("steer",), (0.0,), "base_link"), "header.stamp",
                                      ("position[0]",))
        self.pub_gains = self.create_publisher(JointState, TOPICS["gains_applied"], QOS_LATCHED)
        # A second of samples queued: a callback held up (a parameter call, a swap) must not lose any.
        self.create_subscription(Imu, TOPICS["yaw_rate"], self._on_yaw_rate, deep(QOS_SENSOR, 50), raw=True)
        self.create_subscription(TwistStamped, TOPICS["reference"], self._on_reference, QOS_COMMAND, raw=True)
        self.create_subscription(JointState, TOPICS["gains"], self._on_gains, QOS_COMMAND)
        self.create_subscription(TwistStamped, TOPICS["speed"], self._on_speed, QOS_SENSOR, raw=True)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._param_set)
        if source != "initial":
            self._mirror(kp, ti)
        self.pub_gains.publish(named_vector(0, ("kp", "ti"), (kp, ti), source))

    def _declare_guards(self) -> None:
        """The parameters of what a tuner's gains must pass: the envelope, the step budget and the pair check."""
        envelope = string_param(self, "gain_envelope", "", "tuner gains outside what the rule gives the family at the "
                                "measured speed are refused: the envelope file ('': the shipped one; 'none': off)",
                                read_only=True)
        self.envelope_margin = float_param(self, "envelope_margin", 0.25, 0.0, 10.0,
                                           "relative widening of the envelope's bounds", read_only=True)
        self.max_gain_ratio = float_param(self, "max_gain_ratio", 4.0, 0.0, 1e6, "the tuner's swaps move each gain "
                                          "by at most this factor within max_gain_ratio_window_s (0: no limit)",
                                          read_only=True)
        window = float_param(self, "max_gain_ratio_window_s", 5.0, 0.0, 3600.0, "the window of time over which "
                             "max_gain_ratio holds, however many swaps come in it [s]", read_only=True)
        self.budget = StepBudget(self.max_gain_ratio, round(window * 1e9))
        margin = float_param(self, "pair_min_margin_deg", PAIR_MIN_MARGIN_DEG, 0.0, 89.0, "tuner gains are taken "
                             "only if, at the measured speed, some plant of the family has a stable loop with at "
                             "least this phase margin under them (0: off)", read_only=True)
        vehicle = string_param(self, "vehicle", "", "the car the gains are for: a vehicle file or a shipped car's "
                               "name; the envelope ('' gain_envelope) and the pair check are R over its family "
                               "('': the paper's car)", read_only=True)
        try:
            car = vehicle_of(vehicle)
        except ValueError as e:
            raise StartupError(f"vehicle: {e}") from e
        params = replace(car.params, speed_mps=NOMINAL.speed_mps, ts_s=NOMINAL.ts_s)
        self.pair_check = PairCheck(margin, params=params) if margin > 0 else None
        try:
            if envelope == "none":
                self.envelope = None
            elif envelope or car.is_default:
                self.envelope = GainEnvelope.load(envelope or shipped_model(ENVELOPE_FILE))
            else:                               # another car: its own envelope, computed once (about 2 s)
                self.envelope = compute_envelope(params=params, points=DESCRIBED_ENVELOPE_POINTS)
        except (ValueError, FileNotFoundError) as e:
            raise StartupError(f"gain_envelope: {e}") from e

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
        if problem is None and self.envelope is not None:      # restored gains pass the envelope as any others
            problem = self.envelope.problem(kept[0], kept[1], None, self.envelope_margin)
        if problem:
            self.get_logger().warning(f"kept gains in {self.store.path} not used (kp = {kept[0]:.5g}, Ti = "
                                      f"{kept[1]:.5g} s): {problem}; starting from kp = {kp:.5g}, Ti = {ti:.5g} s")
            return kp, ti, "initial"
        self.get_logger().info(f"gains restored from {self.store.path}: kp = {kept[0]:.5g}, Ti = {kept[1]:.5g} s "
                               "(restore_gains:=false starts from the kp and ti parameters)")
        return kept[0], kept[1], "restored"

    def _keep(self, kp: float, ti: float) -> None:
        if self.store is None:
            return
        try:
            self.store.save(kp, ti)
        except (OSError, ValueError) as e:               # a keep that fails is logged; the loop goes on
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
        kp, ti = self.pi.gains
        problem = gains_problem(new.get("kp", kp), new.get("ti", ti))
        return reject(problem) if problem else accept()

    def _param_set(self, params: list[Parameter]) -> None:
        if any(p.name == "use_sim_time" for p in params):
            self._clock_says_time = self.mode != "lockstep" or bool(self.get_parameter("use_sim_time").value)
        if self._mirroring or not any(p.name in ("kp", "ti") for p in params):
            return
        kp, ti = self.get_parameter("kp").value, self.get_parameter("ti").value
        self.scheduled.add(Swap(-1, kp, ti, "parameter"))            # next sample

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
            loop = self.timeline.last if self.timeline.last is not None else (self._now_ns() or 0)
            problem = gains_problem(g["kp"], g["ti"]) or \
                apply_time_problem(g["apply_at_s"], loop, self.max_ahead_ns, self.max_late_ns)
        if problem is None and self.envelope is not None:
            problem = self.envelope.problem(g["kp"], g["ti"], self._speed, self.envelope_margin)
        if problem is None and self.pair_check is not None:      # the pair, at the measured speed (none: held)
            problem = self.pair_check.problem(g["kp"], g["ti"], self._speed)
        if problem is None and self.scheduled.full():
            problem = f"{len(self.scheduled)} swaps already wait for their apply time"
        if problem:
            self.rejected += 1
            kp, ti = self.pi.gains
            self.get_logger().error(f"gains from the tuner rejected: {problem}; keeping kp = {kp:.5g}, Ti = {ti:.5g} s")
            return
        self.scheduled.add(Swap(round(g["apply_at_s"] * 1e9), g["kp"], g["ti"], "tuner", self.timeline.last))

    def _take_scheduled(self, stamp: int) -> None:
        for swap in self.scheduled.due(stamp):
            kp, ti, source = swap.kp, swap.ti, swap.source
            before = self.pi.gains
            if source == "tuner":
                kp, ti, limited = self.budget.limit(stamp, before, (kp, ti))
                if limited:
                    self.get_logger().warning(
                        f"tuner gains kp = {swap.kp:.5g}, Ti = {swap.ti:.5g} s limited to kp = {kp:.5g}, "
                        f"Ti = {ti:.5g} s (max_gain_ratio {self.max_gain_ratio:g} within "
                        f"{self.budget.window_ns * 1e-9:g} s)")
                    self.limited += 1
                self.budget.applied(stamp, before)
            late = swap.late_ns(round(self.pi.ts_s * 1e9))
            if late is not None:
                self.get_logger().warning(f"gains arrived {late * 1e-9:.3f} s after their apply time")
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

    def _on_speed(self, raw: bytes) -> None:
        v = twist_speed(raw)[1]
        self._speed = float(v) if math.isfinite(v) and v > 0 else None

    # -- control --------------------------------------------------------------------------------------------
    def _on_reference(self, raw: bytes) -> None:
        stamp, r = twist_yaw_rate(raw)
        if not math.isfinite(r):
            self.get_logger().error("reference rejected: not finite", throttle_duration_sec=1.0)
            return
        self._latest_r = r
        if self.mode == "lockstep":
            stored, y = self.pairs.request(stamp, r)
            if not stored:
                self.get_logger().error(f"reference at {stamp * 1e-9:.3f} s dropped: {self.pairs.limit} requests "
                                        "already wait for their samples", throttle_duration_sec=1.0)
            elif y is not None:
                self._answer(stamp, y, r)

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
        else:
            r = self.pairs.sample(stamp, y)
            if r is not None:
                self._answer(stamp, y, r)

    def _restart(self) -> None:
        new_time = self.timeline.last - self.timeline.restart_ns   # requests before this belong to the new time
        self.timeline.restart()
        self.pi.reset()
        self._answered = None
        self.pairs.restart(new_time)
        self._samples = 0
        self.scheduled.forget_timed()

    def _answer(self, stamp: int, y: float | None, r: float) -> None:
        self._take_scheduled(stamp)
        if y is None:                                           # no measurement: hold, do not integrate
            u = self._answered[1] if self._answered else 0.0
        else:
            u = self.pi.step(r - y)
        # As E2: after the PI and its saturation; lock-step counts samples by stamp, real time by arrival.
        u += self.dither(stamp // round(self.pi.ts_s * 1e9) if self.mode == "lockstep" else self._samples)
        self._samples += 1
        self._answered = (stamp, u)
        self.timeline.answered(stamp)
        self.pairs.answered(stamp)
        self._publish(stamp, u)

    def _publish(self, stamp: int, u: float) -> None:
        self.pub_steer.publish(self._steer_bytes(stamp, u))


def main(args=None) -> int:
    return run_node(Controller, args)


if __name__ == "__main__":
    sys.exit(main())
