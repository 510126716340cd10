"""`plant`: the plant as a node — publishes the measured yaw rate, the measured speed and the whole ground
truth, subscribes the steer. `plant:=paper` is the paper's Euler twin; `plant:=car` the continuous car of the
real-car family, sampled exactly, with its actuator lag, yaw-rate latency and tyres (`core.car.Cars`, the
simulator of the E3 data set).

Lock-step: sample k (stamp k·Ts) is published (and /clock every `clock_every` samples: the nodes' sim
time then moves in steps of clock_every·Ts, while every message carries its exact sample stamp); the twin
advances when the steer stamped k arrives, then sample k+1 follows — deterministic and as fast as the graph answers. A
steady-clock watchdog re-sends sample k if no steer came (a dropped best-effort message must not stall the loop).
Real time: a 50 Hz timer advances with the latest steer (zero-order hold) and publishes sample k stamped t0 + k·Ts, t0
the wall-clock time of sample 0 (re-anchored if the timer falls behind by more than RESYNC_SAMPLES).

Changes (parameters, or the `events` list "T_S NAME VALUE": mu, mass_delta, speed, actuator_lag,
sensor_delay, tyre, noise_std or noise_snr_db) take effect from the next published sample; that sample's
stamp is the stamp of the new truth on /plant/theta. The state is kept, as on a moving car. The parameters'
defaults are core.scenario.NODE_DEFAULTS' plant, its checks core.plant_config.PlantConfig's, and the pending
changes core's PlantChanges.
"""
from __future__ import annotations

import math
import sys

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from geometry_msgs.msg import TwistStamped
from rcl_interfaces.msg import ParameterDescriptor
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState

from ..core.car import ACTUATOR_LAG_RANGE, MODELS, TYRES, Cars, Plants
from ..core.scenario import NODE_DEFAULTS
from ..core.plant_config import (EVENT_NAMES, NOISE_RMS_REF, PLANT_RANGES, TRUTH_NAMES,
                                 PlantChanges, PlantConfig, PlantEvent, parse_events,
                                 sensor_noise_rng)
from .common import (MODES, QOS_CLOCK, QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, float_param,
                     int_param, named_vector, param_or, reject, string_param)
from .fastcdr import CdrWriter, named_vector_raw
from .runner import StartupError, run_node

THETA_NAMES = TRUTH_NAMES
RESYNC_SAMPLES = 3          # real time: re-anchor the stamp grid when the timer is this many samples off it


class Plant(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("plant", **kwargs)
        d = NODE_DEFAULTS.plant                             # the defaults, in one place
        self.mode = string_param(self, "mode", "lockstep", "timing mode", MODES, read_only=True)
        model = string_param(self, "plant", d.model, "car: the sampled continuous car with actuator, "
                             "latency and tyres; paper: the paper's Euler twin", MODELS, read_only=True)
        ts_s = float_param(self, "ts_s", d.ts_s, 1e-4, 0.1, "sample time [s]", read_only=True)
        vehicle = string_param(self, "vehicle", d.vehicle, "car: a vehicle file or a shipped car's name ('': the "
                               "paper's car)", read_only=True)
        R = PLANT_RANGES
        float_param(self, "mu", d.mu, *R["mu"], "tyre-road friction coefficient")
        float_param(self, "mass_delta", d.mass_delta, *R["mass_delta"], "extra mass [kg]")
        float_param(self, "speed", d.speed, *R["speed"], "longitudinal speed [m/s]")
        float_param(self, "actuator_lag", d.actuator_lag, *R["actuator_lag"], "car: steering-actuator time "
                    f"constant [s] (family {ACTUATOR_LAG_RANGE[0]:g}-{ACTUATOR_LAG_RANGE[1]:g})")
        int_param(self, "sensor_delay", d.sensor_delay, *R["sensor_delay"], "car: yaw-rate latency [samples] "
                  "(family 0-2)")
        string_param(self, "tyre", d.tyre, "car: tyre model", TYRES)
        float_param(self, "noise_std", d.noise_std, *R["noise_std"], "yaw-rate sensor noise σ [rad/s] (events may "
                    f"give it as noise_snr_db: σ = {NOISE_RMS_REF} rad/s · 10^(−SNR/20))")
        seed = int_param(self, "seed", 0, 0, 2**31 - 1, "seed of the sensor noise", read_only=True)
        self.duration_s = float_param(self, "duration_s", 0.0, 0.0, 1e7, "stop after this sim time (0: never)",
                                      read_only=True)
        self.clock_every = int_param(self, "clock_every", 5, 1, 1000, "lock-step: publish /clock every N samples",
                                     read_only=True)
        self.wait_subscribers = int_param(self, "wait_subscribers", 1, 0, 100,
                                          "lock-step: start once this many /yaw_rate subscriptions are matched",
                                          read_only=True)
        self.wait_steer = int_param(self, "wait_steer_subscribers", 1, 0, 100,
                                    "lock-step: ... and this many /steer subscriptions exist (this node's included)",
                                    read_only=True)
        watchdog = float_param(self, "watchdog_s", 0.25, 0.01, 60.0, "lock-step: re-send after this wall time",
                               read_only=True)
        self.declare_parameter("events", Parameter.Type.STRING_ARRAY, ParameterDescriptor(
            description="plant changes 'TIME_S NAME VALUE' (NAME: " + ", ".join(EVENT_NAMES) + ")"))
        try:
            changeable = {n: self.get_parameter(n).value for n in PlantConfig.CHANGEABLE}
            self.config = PlantConfig(model=model, ts_s=ts_s, vehicle=vehicle, **changeable).checked()
            self.changes = PlantChanges(parse_events(param_or(self, "events", [])))
        except ValueError as e:
            raise StartupError(str(e)) from e
        self.ts_ns = round(ts_s * 1e9)
        self.cars = Cars(self.config.plants(), self.config.params())
        self.rng = sensor_noise_rng(seed)            # not the driver's stream of the same seed
        self.k, self.finished, self.resends, self.resyncs = 0, False, 0, 0
        self.done = Future()                                # completed with k when the plant has finished
        self._t0: int | None = None                         # real time: wall-clock stamp of sample 0
        self._events_given: list[PlantEvent] | None = None  # parsed by _validate, scheduled by _applied
        self._last_u, self._y_meas = 0.0, None
        self._stamp: int | None = None                      # of the sample last published (None: none yet)
        # Real time: the steers that came after the tick that should have applied them (the plant held the older
        # steer over that sample), counted over each TIMING_SAMPLES and published on /plant/timing.
        self._u_stamp: int | None = None                    # the sample the latest steer answers
        self._waiting: dict[int, int] = {}                  # sample stamp → wall time of its tick, steer not yet in
        self.timing = {"samples": 0, "late_steers": 0, "missing_steers": 0, "max_late_ms": 0.0}
        self.late_steers_total = 0
        self.pub_timing = self.create_publisher(JointState, TOPICS["timing"], QOS_COMMAND)
        self.pub_y = self.create_publisher(Imu, TOPICS["yaw_rate"], QOS_SENSOR)
        imu = Imu()
        imu.header.frame_id = "base_link"
        imu.orientation_covariance[0] = -1.0               # orientation and acceleration not provided
        imu.linear_acceleration_covariance[0] = -1.0
        self._imu_bytes = CdrWriter(imu, "header.stamp", ("angular_velocity.z", "angular_velocity_covariance[8]"))
        self.pub_speed = self.create_publisher(TwistStamped, TOPICS["speed"], QOS_SENSOR)
        speed = TwistStamped()
        speed.header.frame_id = "base_link"
        self._speed_bytes = CdrWriter(speed, "header.stamp", ("twist.linear.x",))
        self.pub_theta = self.create_publisher(JointState, TOPICS["theta"], QOS_LATCHED)
        self.create_subscription(JointState, TOPICS["steer"], self._on_steer, QOS_COMMAND, raw=True)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._applied)
        self._publish_theta()
        if self.mode == "lockstep":
            self.pub_clock = self.create_publisher(ClockMsg, TOPICS["clock"], QOS_CLOCK)
            self._clock_bytes = CdrWriter(ClockMsg(), "clock")
            self._progress = -1
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.create_timer(watchdog, self._watchdog, clock=steady)
            self._gate = self.create_timer(0.005, self._try_start, clock=steady)
        else:
            self.create_timer(ts_s, self._tick)

    # -- parameters ---------------------------------------------------------------------------------------
    @property
    def plant(self) -> Plants:
        """The plant in force (one of `Plants`)."""
        return self.cars.plants

    @property
    def noise_std(self) -> float:
        return self.config.noise_std

    def _validate(self, params: list[Parameter]):
        new = {p.name: p.value for p in params}
        try:
            if "events" in new:
                self._events_given = parse_events(new.pop("events") or [])
            # The plant these values would make, over the values in force and those already waiting.
            asked = {n: v for n, v in new.items() if n in PlantConfig.CHANGEABLE}
            self.config.changed(**{**self.changes.pending, **asked})
        except ValueError as e:
            return reject(str(e))
        return accept()

    def _applied(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name in PlantConfig.CHANGEABLE:
                self.changes.set(p.name, p.value)
            elif p.name == "events":
                self.changes.schedule(self._events_given or [])

    def _apply_changes(self, t_s: float) -> None:
        for ev in self.changes.due(t_s):
            result = self.set_parameters([Parameter(ev.name, value=ev.value)])[0]
            if not result.successful:
                self.get_logger().error(f"event at {ev.time_s:g} s rejected: {result.reason}")
        changes = self.changes.take()
        if not changes:
            return
        self.config = self.config.changed(**changes)
        if set(changes) - {"noise_std"}:                     # the sensor's noise alone leaves the dynamics
            self.cars.set_plants(self.config.plants())
        self._publish_theta()
        c = self.config
        self.get_logger().info(
            f"t = {t_s:.2f} s: mu = {c.mu:g}, mass_delta = {c.mass_delta:g} kg, speed = {c.speed:g} m/s, "
            f"actuator_lag = {c.actuator_lag:g} s, sensor_delay = {c.sensor_delay}, tyre = {c.tyre}, "
            f"noise_std = {c.noise_std:g} rad/s")

    def _publish_theta(self) -> None:
        names, values = self.config.truth()
        if self.mode == "lockstep":
            stamp = self.k * self.ts_ns
        else:                                               # the stamp the next sample will carry
            stamp = self._now_ns() if self._t0 is None else self._t0 + self.k * self.ts_ns
        self.pub_theta.publish(named_vector(stamp, names, values))

    # -- sampling -----------------------------------------------------------------------------------------
    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _publish_sample(self, stamp: int | None = None) -> None:
        repeat = stamp is not None
        if stamp is None:                                   # a new sample: changes first, then one noise draw
            stamp = self.k * self.ts_ns
            self._apply_changes(stamp * 1e-9)
            self._y_meas = float(self.cars.measured()[0]) + self.noise_std * self.rng.standard_normal()
            self._stamp = stamp
        if self.mode == "lockstep" and (repeat or self.k % self.clock_every == 0):
            self.pub_clock.publish(self._clock_bytes(self._stamp))
        self.pub_y.publish(self._imu_bytes(self._stamp, self._y_meas, self.noise_std ** 2))
        self.pub_speed.publish(self._speed_bytes(self._stamp, float(self.plant.speed[0])))

    def _on_steer(self, raw: bytes) -> None:
        stamp, values = named_vector_raw(raw)
        if "steer" not in values:
            self.get_logger().error(f"steer rejected: message lacks 'steer' (has {', '.join(values) or 'nothing'})",
                                    throttle_duration_sec=1.0)
            return
        u = values["steer"]
        if self.mode != "lockstep":
            self._u_stamp = stamp
            tick = self._waiting.pop(stamp, None)
            if tick is not None:                            # it came after its sample's tick: applied a sample late
                self.timing["max_late_ms"] = max(self.timing["max_late_ms"], (self._now_ns() - tick) * 1e-6)
        if not math.isfinite(u):
            self.get_logger().error(f"steer rejected: not finite ({u!r}); holding {self._last_u:.4g} rad",
                                    throttle_duration_sec=1.0)
            u = self._last_u
        self._last_u = u
        if self.mode != "lockstep" or self.finished or stamp != self._stamp:
            return                                          # real time: held until the tick; or a stale repeat
        self.cars.step(u)
        self.k += 1
        if self.duration_s > 0 and self.k * self.ts_ns >= round(self.duration_s * 1e9):
            self._finish()
            return
        self._publish_sample()

    def _finish(self) -> None:
        self.finished = True
        if not self.done.done():
            self.done.set_result(self.k)

    def _try_start(self) -> None:
        # Every node that must see sample 0 is matched first: windows then start at sample 0, deterministically.
        if (self.pub_y.get_subscription_count() >= self.wait_subscribers
                and self.count_subscribers(TOPICS["steer"]) >= self.wait_steer):
            self._gate.cancel()
            self.destroy_timer(self._gate)
            self._publish_sample()

    def _watchdog(self) -> None:
        if not self.finished and self._progress == self.k and self._y_meas is not None:
            self.resends += 1
            self._publish_sample(self._stamp)
        self._progress = self.k

    def _tick(self) -> None:
        if self.finished:
            return
        if self._y_meas is not None:
            self._count_late()
            self.cars.step(self._last_u)
            self.k += 1
        self._publish_sample_realtime()
        if self.duration_s > 0 and self.k * self.ts_ns >= round(self.duration_s * 1e9):
            self._finish()

    def _count_late(self) -> None:
        """At the tick that steps sample k: was the steer answering k in? If not, the older one is held over k."""
        t = self.timing
        t["samples"] += 1
        if self._u_stamp != self._stamp:
            t["late_steers"] += 1
            self.late_steers_total += 1
            self._waiting[self._stamp] = self._now_ns()
        for old in [s for s in self._waiting if s < self._stamp - 5 * self.ts_ns]:
            del self._waiting[old]                          # never came: a steer lost, or answered to a newer one
            t["missing_steers"] += 1
        if t["samples"] >= TIMING_SAMPLES:
            self.pub_timing.publish(named_vector(self._stamp, tuple(t), tuple(float(v) for v in t.values()), "plant"))
            self.timing = {"samples": 0, "late_steers": 0, "missing_steers": 0, "max_late_ms": 0.0}

    def _publish_sample_realtime(self) -> None:
        self._apply_changes(self.k * self.ts_ns * 1e-9)
        self._y_meas = float(self.cars.measured()[0]) + self.noise_std * self.rng.standard_normal()
        self._stamp = self._realtime_stamp()
        self._publish_sample(self._stamp)

    def _realtime_stamp(self) -> int:
        """Sample k is stamped t0 + k·Ts: the time the twin has simulated, on the wall clock. A timer that fires
        late (it does, by ~16 ms around a parameter service call) then no longer bends the grid the tuner
        checks; only when the grid falls more than RESYNC_SAMPLES behind the wall clock (ticks were skipped)
        is it re-anchored, and the gap it leaves is a real one."""
        now = self._now_ns()
        if self._t0 is None or abs(now - (self._t0 + self.k * self.ts_ns)) > RESYNC_SAMPLES * self.ts_ns:
            if self._t0 is not None:
                self.resyncs += 1
                self.get_logger().warning(
                    f"sample {self.k}: the timer is {(now - self._t0 - self.k * self.ts_ns) * 1e-9:+.3f} s off its "
                    "grid; stamps re-anchored to the wall clock (the windows across this gap are rejected)",
                    throttle_duration_sec=5.0)
            self._t0 = now - self.k * self.ts_ns
        return self._t0 + self.k * self.ts_ns


TIMING_SAMPLES = 250      # /plant/timing: one message per this many samples (a tuner window)


def main(args=None) -> int:
    return run_node(Plant, args)


if __name__ == "__main__":
    sys.exit(main())
