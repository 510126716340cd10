"""`tuner`: the learned re-tuner — 250 (steer, yaw rate) samples in, PI gains out.

Steer and yaw rate are paired by stamp into a ring buffer; every `hop` samples the window is checked
(core.window: finite, no stamp gaps, excitation, saturation), the network estimates (kp, Ti), the estimate
is checked against the training labels' bounds and by the trust checks (tuning.WindowTuner.judge: for the
default model of the real-car family the network's plant estimate refined on the window, the refined car's
consistency and intervals; for models of the twin consistency, intervals, margins), and the gains are
published on /tuner/gains with the window's stamps; gains newly in force are on probation and may be
reverted (docs/trust.md). In `live` mode, gains that differ from those in force by more than the hysteresis
are marked applied, for the sample `apply_delay` steps after the window; in `log_only` nothing is applied.
"""
from __future__ import annotations

import math
import os
import sys
import time
from collections import deque
from dataclasses import replace

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from ..core.plant_config import PlantConfig
from ..identification.intervals import IntervalError, calibration_for
from ..core.window import WindowChecks
from ..learning.predictor import Predictor
from ..resources import DEFAULT_TUNER_EXPERIMENT, DEFAULT_TUNER_MODEL, shipped_model
from ..tuning import APPLY_MODES, MIN_HOP, TUNER_SETTINGS, TunerSettings, WindowTuner, actuator_setting
from .common import QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, bool_param, deep, float_param, int_param, \
    named_vector, read_named, reject, string_param
from .fastcdr import imu_yaw_rate, named_vector_raw
from .runner import StartupError, run_node

GAIN_NAMES = ("kp", "ti", "applied", "window_start_s", "apply_at_s")     # what the controller reads
PUBLISHED_GAIN_NAMES = GAIN_NAMES + ("reverted",)                        # 1: the last good gains again
_CHECK_PARAMS = ("min_steer_rms_deg", "min_steer_frequency_hz", "steer_limit_deg", "max_saturated_fraction",
                 "max_speed_change")


class Tuner(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("tuner", **kwargs)
        path = string_param(self, "model", "", f"model file (empty: the shipped {DEFAULT_TUNER_MODEL}, the "
                            "WaveNet of the real-car family)", read_only=True)
        experiment = string_param(self, "experiment", DEFAULT_TUNER_EXPERIMENT, "experiment the model must have "
                                  "been trained on (e3: the real-car family; e2: the paper's twin)", read_only=True)
        window = int_param(self, "window", WindowChecks.window, 2, 100_000, "samples per window", read_only=True)
        ts_s = float_param(self, "ts_s", PlantConfig.ts_s, 1e-4, 0.1, "sample time [s]; the model's must match",
                           read_only=True)
        d, c = TunerSettings(), WindowChecks()                # the defaults, in one place
        hop = int_param(self, "hop", d.hop, MIN_HOP, 100_000, "samples between two windows")
        apply_mode = string_param(self, "apply_mode", d.apply_mode, "apply the gains or only publish them",
                                  APPLY_MODES)
        hysteresis = float_param(self, "hysteresis", d.hysteresis, 0.0, 1.0, "relative change needed to apply")
        bound_tolerance = float_param(self, "bound_tolerance", d.bound_tolerance, 0.0, 1.0,
                                      "relative margin around the training labels' range (and a one-speed "
                                      "model's speed)")
        apply_delay = int_param(self, "apply_delay", d.apply_delay, 1, 10_000, "samples from window end to swap")
        merge_tolerance = float_param(self, "merge_tolerance", d.merge_tolerance, 0.0, 1.0,
                                      "publish the geometric mean with the previous window's estimate when both "
                                      "gains agree within this (relative); 0: each window alone")
        consistency_limit = float_param(self, "consistency_limit", d.consistency_limit, 0.0, 100.0,
                                        "models of the paper's twin: refuse a window the twin at the refined "
                                        "estimate leaves more than this many sigma of rms residual (0: off)")
        refine_steps = int_param(self, "refine_steps", d.refine_steps, 0, 10,
                                 "Gauss-Newton steps of the output error from the estimate's plant")
        noise_std = float_param(self, "noise_std", d.noise_std, 0.0, 1.0,
                                "yaw-rate sensor noise sigma for the consistency check [rad/s] (0: the model's)")
        refined_gains = bool_param(self, "refined_gains", d.refined_gains,
                                   "models of the twin: publish the rule's gains of the refined estimate, not the "
                                   "network's")
        max_interval = float_param(self, "max_interval", d.max_interval, 0.0, 1.0,
                                   "refuse a window whose 95 % interval on kp or Ti is wider than this (relative "
                                   "half-width; 0: off)")
        friction_limit = float_param(self, "friction_limit", d.friction_limit, 0.0, 10.0,
                                     "refuse a window whose vx|r| exceeds this share of the estimated mu g (0: off)")
        margin_tolerance_deg = float_param(self, "margin_tolerance_deg", d.margin_tolerance_deg, 0.0, 90.0,
                                           "before apply: phase margin on the identified plant within the spec "
                                           "+- this [deg] (0: no check)")
        crossover_tolerance = float_param(self, "crossover_tolerance", d.crossover_tolerance, 0.0, 1.0,
                                          "before apply: crossover within this relative tolerance of the rule's")
        oscillation_limit = float_param(self, "oscillation_limit", d.oscillation_limit, 0.0, 1.0,
                                        "refuse (on probation: revert) a window with more than this share of steer "
                                        "power above half the crossover (0: off)")
        probation = bool_param(self, "probation", d.probation,
                               "the first window under new gains may revert them to the last good ones")
        car_refine_steps = int_param(self, "car_refine_steps", d.car_refine_steps, 0, 10,
                                     "models of the real-car family: Levenberg-Marquardt steps of the car's output "
                                     "error from the network's plant estimate, gains of the refined car (0: the "
                                     "network's gains)")
        actuator_lag = float_param(self, "actuator_lag", d.actuator_lag, -1.0, 0.1,
                                   "the car's steering actuator lag, measured on the bench [s] (-1: unknown, "
                                   "estimated)")
        sensor_delay = int_param(self, "sensor_delay", d.sensor_delay, -1, 10,
                                 "the car's yaw-rate latency [samples] (-1: unknown, the model's estimate)")
        intervals = string_param(self, "intervals", "", "interval calibration file ('': the model's own "
                                 "MODEL.intervals.json if it exists; 'none': no intervals)", read_only=True)
        float_param(self, "min_steer_rms_deg", math.degrees(c.min_steer_rms_rad), 0.0, 30.0,
                    "least steer rms of a window [deg]")
        float_param(self, "min_steer_frequency_hz", c.min_steer_frequency_hz, 0.0, 25.0,
                    "least rms frequency of a window's steer, rms(du)/(2 pi Ts rms(u)) [Hz]")
        float_param(self, "steer_limit_deg", math.degrees(c.steer_limit_rad), 0.1, 45.0,
                    "the controller's steer limit [deg]")
        float_param(self, "max_saturated_fraction", c.max_saturated_fraction, 0.0, 1.0,
                    "share of samples at the limit")
        float_param(self, "max_speed_change", c.max_speed_change, 0.0, 1.0,
                    "models over speeds: most the measured speed may change within a window, relative to its mean")
        threads = int_param(self, "threads", 1, 1, 64, "threads of the network's arithmetic", read_only=True)
        try:
            self.predictor = Predictor(path or shipped_model(), experiment=experiment, ts_s=ts_s,
                                       window=window, threads=min(threads, os.cpu_count() or 1))
        except (ValueError, OSError) as e:
            raise StartupError(f"cannot use the model: {e}") from e
        try:
            calibration, self.intervals_path = calibration_for(self.predictor.path, intervals,
                                                               actuator_setting(self.predictor.experiment,
                                                                                actuator_lag, sensor_delay))
        except IntervalError as e:
            raise StartupError(str(e)) from e
        checks = WindowChecks(window=window, ts_s=ts_s, **self._check_values({}))
        self.core = WindowTuner(self.predictor, checks, hop, apply_mode, hysteresis, bound_tolerance, apply_delay,
                                merge_tolerance, consistency_limit, refine_steps, noise_std, refined_gains,
                                intervals=calibration, max_interval=max_interval, friction_limit=friction_limit,
                                margin_tolerance_deg=margin_tolerance_deg, crossover_tolerance=crossover_tolerance,
                                oscillation_limit=oscillation_limit, probation=probation,
                                car_refine_steps=car_refine_steps, actuator_lag=actuator_lag,
                                sensor_delay=sensor_delay)
        self.counts = self.core.counts
        self._settings_kv = self._settings()
        self.decisions: deque = deque(maxlen=10_000)   # every window's WindowResult, newest last (demo summary)
        self.inference_s: list[float] = []      # network only, per window
        self.window_s: list[float] = []         # checks + network + publishing, per window
        self.pub_gains = self.create_publisher(JointState, TOPICS["gains"], QOS_COMMAND)
        self.pub_status = self.create_publisher(DiagnosticArray, TOPICS["tuner_status"], QOS_COMMAND)
        self.pub_plant = self.create_publisher(JointState, TOPICS["plant_estimate"], QOS_COMMAND)
        # Deep queues: a window is 250 samples, and none may be dropped when they come in a burst.
        self.create_subscription(Imu, TOPICS["yaw_rate"], self._on_yaw_rate, deep(QOS_SENSOR), raw=True)
        self.create_subscription(JointState, TOPICS["steer"], self._on_steer, deep(QOS_COMMAND), raw=True)
        self.create_subscription(JointState, TOPICS["gains_applied"], self._on_applied, QOS_LATCHED)
        # The measured speed, never the ground truth: a model of the family takes it as an input, a model of one
        # speed refuses windows driven at another.
        self.create_subscription(TwistStamped, TOPICS["speed"], self._on_speed, deep(QOS_SENSOR))
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._param_set)
        self.get_logger().info(f"model {self.predictor.path} ({self.predictor.experiment}, "
                               f"{self.predictor.config.__class__.__name__}), {apply_mode}, hop {hop}")

    def _validate(self, params: list[Parameter]):
        for p in params:
            if p.name == "apply_mode" and p.value not in APPLY_MODES:
                return reject(f"apply_mode must be one of {', '.join(APPLY_MODES)}")
            if p.name == "actuator_lag" and not (p.value == -1.0 or p.value >= 0.0):
                return reject("actuator_lag must be -1 (unknown) or >= 0 s")
        return accept()

    def _check_values(self, new: dict) -> dict:
        """WindowChecks fields from the parameters (`new` overrides the current values)."""
        v = {n: new.get(n, self.get_parameter(n).value) for n in _CHECK_PARAMS}
        return {"min_steer_rms_rad": math.radians(v["min_steer_rms_deg"]),
                "min_steer_frequency_hz": v["min_steer_frequency_hz"],
                "steer_limit_rad": math.radians(v["steer_limit_deg"]),
                "max_saturated_fraction": v["max_saturated_fraction"], "max_speed_change": v["max_speed_change"]}

    def _param_set(self, params: list[Parameter]) -> None:
        checks = {}
        for p in params:
            if p.name in ("hop", "apply_mode") + TUNER_SETTINGS:
                setattr(self.core, p.name, p.value)
            elif p.name in _CHECK_PARAMS:
                checks[p.name] = p.value
        if checks:
            self.core.checks = replace(self.core.checks, **self._check_values(checks))
        self._settings_kv = self._settings()

    def _settings(self) -> list[KeyValue]:
        # The settings a replay needs to make the same decisions (replay.py reads them back).
        return [KeyValue(key=k, value=repr(v)) for k, v in self.core.settings().items()]

    def _on_applied(self, msg: JointState) -> None:
        try:
            g = read_named(msg, ("kp", "ti"))
        except ValueError:
            return
        res = self.core.controller_changed(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
                                           (g["kp"], g["ti"]))
        if res is not None:                   # a window under these gains, judged before this message came
            self._emit(res)

    def _on_speed(self, msg: TwistStamped) -> None:
        self.core.add(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, "v", msg.twist.linear.x)

    def _on_yaw_rate(self, raw: bytes) -> None:
        self._add(*imu_yaw_rate(raw), name="y")

    def _on_steer(self, raw: bytes) -> None:
        stamp, values = named_vector_raw(raw)
        if "steer" in values:
            self._add(stamp, values["steer"], name="u")

    def _add(self, stamp: int, value: float, name: str) -> None:
        t0 = time.perf_counter()
        res = self.core.add(stamp, name, value)
        if res is None:
            return
        self._emit(res)
        self.window_s.append(time.perf_counter() - t0)

    def _emit(self, res) -> None:
        """Log, publish and keep one decision."""
        self.decisions.append(res)
        if res.reason is not None:
            self.get_logger().warning(f"window ending {res.end_ns * 1e-9:.3f} s rejected: {res.reason}")
            self._status(DiagnosticStatus.WARN, res.why, res.kp, res.ti)
        else:
            self.inference_s.append(res.network_s)
            if res.reverted:
                self.get_logger().warning(f"window ending {res.end_ns * 1e-9:.3f} s: {res.why}")
            self.pub_gains.publish(named_vector(res.end_ns, PUBLISHED_GAIN_NAMES, (
                res.kp, res.ti, 1.0 if res.applied else 0.0, res.start_ns * 1e-9, res.apply_at_ns * 1e-9,
                1.0 if res.reverted else 0.0), "tuner"))
            if res.plant and res.kind is None:     # an accepted window's estimate; μ̂ is the road-friction estimate
                self.pub_plant.publish(named_vector(res.end_ns, tuple(res.plant), tuple(res.plant.values()), "tuner"))
            self._status(DiagnosticStatus.WARN if res.reverted else DiagnosticStatus.OK, res.why, res.kp, res.ti)

    def _status(self, level: bytes, message: str, kp: float, ti: float) -> None:
        st = DiagnosticStatus(level=level, name="yaw_retuner/tuner", message=message[:200],
                              hardware_id=self.predictor.path)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.counts.items()]
        st.values += [KeyValue(key="kp", value=repr(kp)), KeyValue(key="ti", value=repr(ti)),
                      KeyValue(key="hop", value=str(self.core.hop)),
                      KeyValue(key="apply_mode", value=self.core.apply_mode),
                      KeyValue(key="intervals", value=self.intervals_path)]
        st.values += self._settings_kv
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_status.publish(arr)


def main(args=None) -> int:
    return run_node(Tuner, args)


if __name__ == "__main__":
    sys.exit(main())
