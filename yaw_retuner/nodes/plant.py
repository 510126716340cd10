"""`plant`: the plant as a node — publishes the measured yaw rate, the measured speed and the whole ground
truth, subscribes the steer. `plant:=paper` is the paper's Euler twin; `plant:=car` the continuous car of the
real-car family, sampled exactly, with its actuator lag, yaw-rate latency and tyres (`core.car.Cars`, the
simulator of the E3 data set).

Lock-step: sample k (stamp k·Ts) is published (and /clock every `clock_every` samples: the nodes' sim
time then moves in steps of clock_every·Ts, while every message carries its exact sample stamp); the twin advances when the steer stamped k
arrives, then sample k+1 follows — deterministic and as fast as the graph answers. A steady-clock watchdog
re-sends sample k if no steer came (a dropped best-effort message must not stall the loop). Real time: a
50 Hz timer advances with the latest steer (zero-order hold) and publishes sample k stamped t0 + k·Ts, t0 the
wall-clock time of sample 0 (re-anchored if the timer falls behind by more than RESYNC_SAMPLES).

Changes (parameters, or the `events` list "T_S NAME VALUE": mu, mass_delta, speed, actuator_lag,
sensor_delay, tyre, noise) take effect from the next published sample; that sample's stamp is the stamp
of the new truth on /plant/theta. The state is kept, as on a moving car.
"""
from __future__ import annotations

import math
import sys

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from geometry_msgs.msg import TwistStamped
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState

from ..core.car import ACTUATOR_LAG_RANGE, MODELS, TYRES, Cars, Plants
from ..core.e2 import DEFAULT_NOISE_STD
from ..core.plant_config import (NOISE_RMS_REF, PLANT_RANGES, TRUTH_NAMES, PlantEvent, parse_events, snr_to_std, std_to_snr,
                                 theta_problem, truth_vector)
from ..core.vehicle import NOMINAL, NOMINAL_MASS_DELTA, NOMINAL_MU
from .common import (MODES, QOS_CLOCK, QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, float_param,
                     int_param, named_vector, ns_to_time, param_or, reject, string_param)
from .fastcdr import named_vector_raw
from .runner import run_node

THETA_NAMES = TRUTH_NAMES
RESYNC_SAMPLES = 3          # real time: re-anchor the stamp grid when the timer is this many samples off it
_PLANT_PARAMS = ("mu", "mass_delta", "speed", "actuator_lag", "sensor_delay", "tyre")


class Plant(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("plant", **kwargs)
        self.mode = string_param(self, "mode", "lockstep", "timing mode", MODES)
        self.model = string_param(self, "plant", "paper", "paper: the paper's Euler twin; car: the sampled "
                                  "continuous car with actuator, latency and tyres (fixed at start-up)", MODELS)
        R = PLANT_RANGES
        float_param(self, "mu", NOMINAL_MU, *R["mu"], "tyre-road friction coefficient")
        float_param(self, "mass_delta", NOMINAL_MASS_DELTA, *R["mass_delta"], "extra mass [kg]")
        float_param(self, "speed", NOMINAL.speed_mps, *R["speed"], "longitudinal speed [m/s]")
        float_param(self, "actuator_lag", 0.0, *R["actuator_lag"], "car: steering-actuator time constant [s] (family "
                    f"{ACTUATOR_LAG_RANGE[0]:g}-{ACTUATOR_LAG_RANGE[1]:g})")
        int_param(self, "sensor_delay", 0, *R["sensor_delay"], "car: yaw-rate latency [samples] (family 0-2)")
        string_param(self, "tyre", "linear", "car: tyre model", TYRES)
        std = float_param(self, "noise_std", DEFAULT_NOISE_STD, *R["noise_std"], "yaw-rate sensor noise σ [rad/s]")
        float_param(self, "noise_snr_db", min(std_to_snr(std), 200.0), *R["noise_snr_db"],
                    f"sets noise_std = {NOISE_RMS_REF} rad/s · 10^(−SNR/20)")
        seed = int_param(self, "seed", 0, 0, 2**31 - 1, "seed of the sensor noise")
        self.duration_s = float_param(self, "duration_s", 0.0, 0.0, 1e7, "stop after this sim time (0: never)")
        self.clock_every = int_param(self, "clock_every", 5, 1, 1000, "lock-step: publish /clock every N samples")
        self.wait_subscribers = int_param(self, "wait_subscribers", 1, 0, 100,
                                          "lock-step: start once this many /yaw_rate subscriptions are matched")
        self.wait_steer = int_param(self, "wait_steer_subscribers", 1, 0, 100,
                                    "lock-step: ... and this many /steer subscriptions exist (this node's included)")
        watchdog = float_param(self, "watchdog_s", 0.25, 0.01, 60.0, "lock-step: re-send after this wall time")
        self.declare_parameter("events", Parameter.Type.STRING_ARRAY)
        self.events: list[PlantEvent] = parse_events(param_or(self, "events", []))
        self.ts_ns = round(NOMINAL.ts_s * 1e9)
        self.cars = Cars(self._plants({}))
        self.noise_std = std
        self.rng = np.random.default_rng(seed)
        self.k, self.finished, self.resends, self.resyncs = 0, False, 0, 0
        self._t0: int | None = None                         # real time: wall-clock stamp of sample 0
        self._pending: dict[str, float] = {}
        self._last_u, self._y_meas = 0.0, None
        self._stamp: int | None = None                      # of the sample last published (None: none yet)
        self.pub_y = self.create_publisher(Imu, TOPICS["yaw_rate"], QOS_SENSOR)
        self._imu = Imu()
        self._imu.header.frame_id = "base_link"
        self._imu.orientation_covariance[0] = -1.0         # orientation and acceleration not provided
        self._imu.linear_acceleration_covariance[0] = -1.0
        self.pub_speed = self.create_publisher(TwistStamped, TOPICS["speed"], QOS_SENSOR)
        self._speed_msg = TwistStamped()
        self._speed_msg.header.frame_id = "base_link"
        self.pub_theta = self.create_publisher(JointState, TOPICS["theta"], QOS_LATCHED)
        self.create_subscription(JointState, TOPICS["steer"], self._on_steer, QOS_COMMAND, raw=True)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._applied)
        self._publish_theta()
        if self.mode == "lockstep":
            self.pub_clock = self.create_publisher(ClockMsg, TOPICS["clock"], QOS_CLOCK)
            self._progress = -1
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.create_timer(watchdog, self._watchdog, clock=steady)
            self._gate = self.create_timer(0.005, self._try_start, clock=steady)
        else:
            self.create_timer(NOMINAL.ts_s, self._tick)

    # -- parameters ---------------------------------------------------------------------------------------
    @property
    def plant(self) -> Plants:
        """The plant in force (one of `Plants`)."""
        return self.cars.plants

    def _plants(self, new: dict) -> Plants:
        """The plant the parameters describe, with `new` values over the current ones; ValueError if unusable."""
        v = {n: new.get(n, self.get_parameter(n).value) for n in _PLANT_PARAMS}
        if self.model == "paper":
            if v["actuator_lag"] or v["sensor_delay"] or v["tyre"] != "linear":
                raise ValueError("actuator_lag, sensor_delay and tyre belong to the car: start with plant:=car")
            problem = theta_problem(v["mu"], v["mass_delta"], v["speed"])
            if problem:
                raise ValueError(problem)
        return Plants.make(v["mu"], v["mass_delta"], v["speed"], v["actuator_lag"], v["sensor_delay"], v["tyre"],
                           model=self.model)

    def _validate(self, params: list[Parameter]):
        new = {p.name: p.value for p in params}
        if "mode" in new and new["mode"] != self.mode:
            return reject("mode is fixed at start-up")
        if "plant" in new and new["plant"] != self.model:
            return reject("plant is fixed at start-up")
        if "clock_every" in new:
            return reject("clock_every is fixed at start-up")
        if "events" in new:
            try:
                parse_events(new["events"] or [])
            except ValueError as e:
                return reject(str(e))
        try:
            self._plants(new)
        except ValueError as e:
            return reject(str(e))
        return accept()

    def _applied(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name in _PLANT_PARAMS + ("noise_std",):
                self._pending[p.name] = p.value
            elif p.name == "noise_snr_db":
                self._pending["noise_std"] = snr_to_std(float(p.value))
            elif p.name == "events":
                self.events = parse_events(p.value or [])

    def _apply_changes(self, t_s: float) -> None:
        while self.events and self.events[0].time_s <= t_s + 1e-12:
            ev = self.events.pop(0)
            result = self.set_parameters([Parameter(ev.name, value=ev.value)])[0]
            if not result.successful:
                self.get_logger().error(f"event at {ev.time_s:g} s rejected: {result.reason}")
        if not self._pending:
            return
        p, self._pending = self._pending, {}
        self.noise_std = float(p.pop("noise_std", self.noise_std))
        if p:
            self.cars.set_plants(self._plants({}))
        self._publish_theta()
        q = self.plant
        self.get_logger().info(
            f"t = {t_s:.2f} s: mu = {q.mu[0]:g}, mass_delta = {q.mass_delta[0]:g} kg, speed = {q.speed[0]:g} m/s, "
            f"actuator_lag = {q.actuator_lag[0]:g} s, sensor_delay = {q.sensor_delay[0]}, tyre = "
            f"{'pacejka' if q.pacejka[0] else 'linear'}, noise_std = {self.noise_std:g} rad/s")

    def _publish_theta(self) -> None:
        names, values = truth_vector(self.plant, self.noise_std)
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
            c = ClockMsg()
            ns_to_time(self._stamp, c.clock)
            self.pub_clock.publish(c)
        msg = self._imu                                    # one message object, refilled (publish copies it)
        ns_to_time(self._stamp, msg.header.stamp)
        msg.angular_velocity.z = self._y_meas
        msg.angular_velocity_covariance[8] = self.noise_std ** 2
        self.pub_y.publish(msg)
        speed = self._speed_msg
        speed.header.stamp = msg.header.stamp
        speed.twist.linear.x = float(self.plant.speed[0])
        self.pub_speed.publish(speed)

    def _on_steer(self, raw: bytes) -> None:
        stamp, values = named_vector_raw(raw)
        if "steer" not in values:
            self.get_logger().error(f"steer rejected: message lacks 'steer' (has {', '.join(values) or 'nothing'})",
                                    throttle_duration_sec=1.0)
            return
        u = values["steer"]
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
            self.finished = True
            return
        self._publish_sample()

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
            self.cars.step(self._last_u)
            self.k += 1
        self._publish_sample_realtime()
        if self.duration_s > 0 and self.k * self.ts_ns >= round(self.duration_s * 1e9):
            self.finished = True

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


def main(args=None) -> int:
    return run_node(Plant, args)


if __name__ == "__main__":
    sys.exit(main())
