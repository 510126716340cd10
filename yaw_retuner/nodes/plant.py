"""`plant`: the digital twin as a node — publishes the measured yaw rate and its true Θ, subscribes the steer.

Lock-step: sample k (stamp k·Ts) is published (and /clock every `clock_every` samples: the nodes' sim
time then moves in steps of clock_every·Ts, while every message carries its exact sample stamp); the twin advances when the steer stamped k
arrives, then sample k+1 follows — deterministic and as fast as the graph answers. A steady-clock watchdog
re-sends sample k if no steer came (a dropped best-effort message must not stall the loop). Real time: a
50 Hz timer advances with the latest steer (zero-order hold) and publishes with the wall-clock stamp.

Θ changes (parameters, or the `events` list "T_S NAME VALUE") take effect from the next published sample;
that sample's stamp is the stamp of the new Θ on /plant/theta.
"""
from __future__ import annotations

import math
import sys

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState

from ..core.plant_config import NOISE_RMS_REF, PlantEvent, parse_events, snr_to_std, std_to_snr, theta_problem
from ..core.e2 import DEFAULT_NOISE_STD
from ..core.vehicle import NOMINAL, NOMINAL_MASS_DELTA, NOMINAL_MU, Twin
from .common import (MODES, QOS_CLOCK, QOS_COMMAND, QOS_LATCHED, QOS_SENSOR, TOPICS, accept, float_param,
                     int_param, named_vector, ns_to_time, param_or, reject, string_param)
from .fastcdr import named_vector_raw
from .runner import run_node

THETA_NAMES = ("mu", "mass_delta", "speed", "noise_std")


class Plant(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("plant", **kwargs)
        self.mode = string_param(self, "mode", "lockstep", "timing mode", MODES)
        mu = float_param(self, "mu", NOMINAL_MU, 0.05, 3.0, "tyre-road friction coefficient")
        md = float_param(self, "mass_delta", NOMINAL_MASS_DELTA, 0.0, 2000.0, "extra mass [kg]")
        speed = float_param(self, "speed", NOMINAL.speed_mps, 1.0, 60.0, "longitudinal speed [m/s]")
        std = float_param(self, "noise_std", DEFAULT_NOISE_STD, 0.0, 1.0, "yaw-rate sensor noise σ [rad/s]")
        float_param(self, "noise_snr_db", min(std_to_snr(std), 200.0), -20.0, 200.0,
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
        problem = theta_problem(mu, md, speed)
        if problem:
            raise ValueError(problem)
        self.ts_ns = round(NOMINAL.ts_s * 1e9)
        self.twin = Twin(mu, md, NOMINAL.with_speed(speed))
        self.noise_std = std
        self.rng = np.random.default_rng(seed)
        self.k, self.finished, self.resends = 0, False, 0
        self._pending: dict[str, float] = {}
        self._last_u, self._y_meas = 0.0, None
        self._stamp: int | None = None                      # of the sample last published (None: none yet)
        self.pub_y = self.create_publisher(Imu, TOPICS["yaw_rate"], QOS_SENSOR)
        self._imu = Imu()
        self._imu.header.frame_id = "base_link"
        self._imu.orientation_covariance[0] = -1.0         # orientation and acceleration not provided
        self._imu.linear_acceleration_covariance[0] = -1.0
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
    def _validate(self, params: list[Parameter]):
        new = {p.name: p.value for p in params}
        if "mode" in new and new["mode"] != self.mode:
            return reject("mode is fixed at start-up")
        if "clock_every" in new:
            return reject("clock_every is fixed at start-up")
        if "events" in new:
            try:
                parse_events(new["events"] or [])
            except ValueError as e:
                return reject(str(e))
        t = self.twin
        problem = theta_problem(new.get("mu", t.mu), new.get("mass_delta", t.mass_delta),
                                new.get("speed", t.params.speed_mps))
        return reject(problem) if problem else accept()

    def _applied(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name in ("mu", "mass_delta", "speed", "noise_std"):
                self._pending[p.name] = float(p.value)
            elif p.name == "noise_snr_db":
                self._pending["noise_std"] = snr_to_std(float(p.value))
            elif p.name == "events":
                self.events = parse_events(p.value or [])

    def _apply_changes(self, t_s: float) -> None:
        while self.events and self.events[0].time_s <= t_s + 1e-12:
            ev = self.events.pop(0)
            result = self.set_parameters([Parameter(ev.name, value=float(ev.value))])[0]
            if not result.successful:
                self.get_logger().error(f"event at {ev.time_s:g} s rejected: {result.reason}")
        if not self._pending:
            return
        p, self._pending = self._pending, {}
        self.noise_std = p.pop("noise_std", self.noise_std)
        if "speed" in p:
            self.twin.params = self.twin.params.with_speed(p["speed"])
        self.twin.set_theta(p.get("mu", self.twin.mu), p.get("mass_delta", self.twin.mass_delta))
        self._publish_theta()
        self.get_logger().info(f"t = {t_s:.2f} s: mu = {self.twin.mu:g}, mass_delta = {self.twin.mass_delta:g} kg, "
                               f"speed = {self.twin.params.speed_mps:g} m/s, noise_std = {self.noise_std:g} rad/s")

    def _publish_theta(self) -> None:
        t = self.twin
        self.pub_theta.publish(named_vector(self.k * self.ts_ns if self.mode == "lockstep" else self._now_ns(),
                                            THETA_NAMES, (t.mu, t.mass_delta, t.params.speed_mps, self.noise_std)))

    # -- sampling -----------------------------------------------------------------------------------------
    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _publish_sample(self, stamp: int | None = None) -> None:
        repeat = stamp is not None
        if stamp is None:                                   # a new sample: changes first, then one noise draw
            stamp = self.k * self.ts_ns
            self._apply_changes(stamp * 1e-9)
            self._y_meas = self.twin.yaw_rate + self.noise_std * self.rng.standard_normal()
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
        self.twin.step(u)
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
            self.twin.step(self._last_u)
            self.k += 1
        self._publish_sample_realtime()
        if self.duration_s > 0 and self.k * self.ts_ns >= round(self.duration_s * 1e9):
            self.finished = True

    def _publish_sample_realtime(self) -> None:
        self._apply_changes(self.k * self.ts_ns * 1e-9)
        self._y_meas = self.twin.yaw_rate + self.noise_std * self.rng.standard_normal()
        self._stamp = self._now_ns()
        self._publish_sample(self._stamp)


def main(args=None) -> int:
    return run_node(Plant, args)


if __name__ == "__main__":
    sys.exit(main())
