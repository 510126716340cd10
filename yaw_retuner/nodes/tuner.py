"""`tuner`: the learned re-tuner — 250 (steer, yaw rate) samples in, PI gains out.

Steer and yaw rate are paired by stamp into a ring buffer; every `hop` samples the window is checked
(core.window: finite, no stamp gaps, excitation, saturation), the network estimates (kp, Ti), the estimate
is checked against the training labels' bounds and by the trust checks (retuner.WindowTuner.judge: for the
default model of the real-car family the network's plant estimate refined on the window, the refined car's
consistency and intervals; for models of the twin consistency, intervals, margins), and the gains are
published on /tuner/gains with the window's stamps; gains newly in force are on probation and may be
reverted (docs/trust.md). In `live` mode, gains that differ from those in force by more than the hysteresis
are marked applied, for the sample `apply_delay` steps after the window; in `log_only` nothing is applied.
"""
from __future__ import annotations

import json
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

from ..core.loop_state import default_state_dir
from ..core.plant_config import PlantConfig
from ..identification.intervals import IntervalError, calibrations_for
from ..core.window import WindowChecks
from ..learning.predictor import Predictor
from ..core.scenario import NODE_DEFAULTS
from ..resources import shipped_model
from ..retuner import SETTINGS_TABLE, TunerSettings, WindowTuner
from ..retuner.actuator import ActuatorStore
from .common import QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, bool_param, deep, float_param, int_param, \
    named_vector, read_named, reject, string_param
from .fastcdr import imu_yaw_rate, named_vector_raw, twist_speed
from .runner import StartupError, run_node

GAIN_NAMES = ("kp", "ti", "applied", "window_start_s", "apply_at_s")     # what the controller reads
PUBLISHED_GAIN_NAMES = GAIN_NAMES + ("reverted",)                        # 1: the last good gains again


def declare_settings(node: Node) -> TunerSettings:
    """Every tuner setting as a parameter, from the table (retuner.settings): its type, range, unit and text."""
    values = {}
    for name, (typ, default, s) in SETTINGS_TABLE.items():
        text = s.text + (f" [{s.unit}]" if s.unit else "")
        if typ is bool:
            values[name] = bool_param(node, name, default, text, read_only=s.read_only)
        elif typ is str:
            values[name] = string_param(node, name, default, text, s.choices, read_only=s.read_only)
        else:
            lo = s.lo if s.unknown is None else min(s.lo, s.unknown)
            declare = int_param if typ is int else float_param
            values[name] = declare(node, name, default, lo, s.hi, text, read_only=s.read_only)
    try:
        return TunerSettings(**values)
    except ValueError as e:
        raise StartupError(str(e)) from e


def model_path(value: str) -> str:
    """The tuner's `model` parameter as a file: empty, the node's default; a bare file name that is not a file
    here but a shipped model's (as a params file names it), that one; else the path as given."""
    if not value:
        return str(shipped_model(NODE_DEFAULTS.tuner_model))
    if os.sep not in value and not os.path.exists(value):
        try:
            return str(shipped_model(value))
        except FileNotFoundError:
            pass
    return value


class Tuner(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("tuner", **kwargs)
        path = string_param(self, "model", "", f"model file, or the name of a shipped one (empty: the shipped "
                            f"{NODE_DEFAULTS.tuner_model}, the WaveNet of the real-car family)", read_only=True)
        experiment = string_param(self, "experiment", NODE_DEFAULTS.experiment, "experiment the model must have "
                                  "been trained on (e3: the real-car family; e2: the paper's twin)", read_only=True)
        window = int_param(self, "window", WindowChecks.window, 2, 100_000, "samples per window", read_only=True)
        ts_s = float_param(self, "ts_s", PlantConfig.ts_s, 1e-4, 0.1, "sample time [s]; the model's must match",
                           read_only=True)
        settings = declare_settings(self)
        intervals = string_param(self, "intervals", "", "interval calibration file ('': the model's own "
                                 "MODEL.intervals.json if it exists; 'none': no intervals)", read_only=True)
        threads = int_param(self, "threads", 1, 1, 64, "threads of the network's arithmetic", read_only=True)
        state_dir = string_param(self, "state_dir", default_state_dir(), "directory of tuner_actuator.json, what the "
                                 "tuner learned of the car's actuator, kept across restarts (empty: none)",
                                 read_only=True)
        try:
            self.predictor = Predictor(model_path(path), experiment=experiment, ts_s=ts_s,
                                       window=window, threads=min(threads, os.cpu_count() or 1))
        except (ValueError, OSError) as e:
            raise StartupError(f"cannot use the model: {e}") from e
        self._intervals_choice = intervals
        try:
            self.core = WindowTuner(self.predictor, settings, intervals=self._calibrations())
        except ValueError as e:
            raise StartupError(str(e)) from e
        self.counts = self.core.counts
        self.actuator_start = ""                # the learned state restored at start (the replay starts from it)
        self.store = ActuatorStore(state_dir) if state_dir and self.core.learner is not None else None
        if self.core.learner is not None:
            self.core.learner.warn = self.get_logger().warning
            self._restore_actuator()
        self._kept = self.core.learner.changes if self.core.learner is not None else 0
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
        self.create_subscription(TwistStamped, TOPICS["speed"], self._on_speed, deep(QOS_SENSOR), raw=True)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._param_set)
        self.get_logger().info(f"model {self.predictor.path} ({self.predictor.experiment}, "
                               f"{self.predictor.config.__class__.__name__}), {settings.apply_mode}, "
                               f"hop {settings.hop}")

    def _calibrations(self) -> dict:
        """The interval calibrations the tuner may use (for a model of the family, one per actuator setting: it
        moves from 'estimated' to 'known' as it learns its car), by the `intervals` parameter's choice."""
        settings = ("known", "estimated") if self.predictor.experiment == "e3" else (None,)
        try:
            cals, paths = calibrations_for(self.predictor.path, self._intervals_choice, settings)
        except IntervalError as e:
            raise StartupError(str(e)) from e
        self.intervals_path = os.pathsep.join(paths)
        if cals:
            self.get_logger().info(f"interval calibrations: {', '.join(paths)}")
        for cal in cals.values():
            self.get_logger().info(cal.describe())
        if not cals:
            self.get_logger().info("no interval calibration: windows are not refused for their intervals' width")
        return cals

    def _restore_actuator(self) -> None:
        if self.store is None:
            return
        try:
            kept = self.store.load()
            if kept is not None:
                self.core.learner.restore(kept, self.core.settings)
        except ValueError as e:
            aside = self.store.set_aside()
            self.get_logger().warning(f"cannot restore the learned actuator: {e}; learning again"
                                      + (f" (the file is kept as {aside})" if aside else ""))
            return
        if kept is not None:
            self.actuator_start = json.dumps(kept, separators=(",", ":"))
            st = self.core.learner.status(self.core.settings)
            self.get_logger().info(
                f"actuator restored from {self.store.path}: {self.core.learner.state(self.core.settings)}, "
                f"{int(st['actuator_windows'])} windows, lag {1e3 * st['actuator_lag_pooled']:.1f} +- "
                f"{1e3 * st['actuator_lag_halfwidth']:.1f} ms, latency {int(st['sensor_delay_pooled'])}")

    def _keep_actuator(self) -> None:
        learner = self.core.learner
        if self.store is None or learner.changes == self._kept:
            return
        self._kept = learner.changes
        try:
            self.store.save(learner.to_dict())
        except OSError as e:
            self.get_logger().error(f"cannot keep the learned actuator in {self.store.path}: {e}",
                                    throttle_duration_sec=10.0)

    def _changed(self, params: list[Parameter]) -> dict:
        return {p.name: p.value for p in params if p.name in SETTINGS_TABLE}

    def _validate(self, params: list[Parameter]):
        try:
            replace(self.core.settings, **self._changed(params))
        except ValueError as e:
            return reject(str(e))
        return accept()

    def _param_set(self, params: list[Parameter]) -> None:
        changed = self._changed(params)
        if not changed:
            return
        before = self.core.settings
        self.core.update(**changed)
        self._settings_kv = self._settings()
        for line in before.loosened(self.core.settings):           # who may do this is SROS2's to decide
            self.get_logger().warning(f"a safety check was loosened at run time: {line}")

    def _settings(self) -> list[KeyValue]:
        # The settings a replay needs to make the same decisions (replay.py reads them back).
        return [KeyValue(key=k, value=v) for k, v in self.core.settings.status_values().items()]

    def _on_applied(self, msg: JointState) -> None:
        try:
            g = read_named(msg, ("kp", "ti"))
        except ValueError:
            return
        res = self.core.controller_changed(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
                                           (g["kp"], g["ti"]))
        if res is not None:                   # a window under these gains, judged before this message came
            self._emit(res)

    def _on_speed(self, raw: bytes) -> None:
        stamp, v = twist_speed(raw)
        self.core.add(stamp, "v", v)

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
        if self.core.learner is not None:
            self._keep_actuator()
        if res.reason is not None:
            self.get_logger().warning(f"window ending {res.end_ns * 1e-9:.3f} s rejected: {res.reason}")
            steers = self.count_publishers(TOPICS["steer"])
            if steers > 1:                      # the likely cause, said beside the window's own reason
                self.get_logger().warning(f"{steers} publishers on {TOPICS['steer']}: the windows pair the yaw rate "
                                          "with the steer of more than one source", throttle_duration_sec=10.0)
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
                      KeyValue(key="intervals", value=self.intervals_path),
                      KeyValue(key="actuator_start", value=self.actuator_start)]
        if self.core.learner is not None:
            learned = {**self.core.learner.status(self.core.settings),
                       "actuator_state": self.core.learner.state(self.core.settings)}
            st.values += [KeyValue(key=k, value=str(v)) for k, v in learned.items()]
        st.values += self._settings_kv
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_status.publish(arr)


def main(args=None) -> int:
    return run_node(Tuner, args)


if __name__ == "__main__":
    sys.exit(main())
