"""`reference`: the driver's demand — a steer profile turned into a yaw-rate request.

The request is the nominal car's steady-state yaw gain at the current speed times the steer profile, so a
friction or load change shows up as a tracking error the controller must remove. The driver drives
plausibly (`max_lateral_accel`, a share of μ g; 0: off): it feels the road and its speed (from
/plant/theta — the simulated world, not the tuner, which never reads it), scales its steering so that the
request peaks near that share of the grip and never asks past it (`core.driver.plausible_request`, as
the E3 data set does). Lock-step: each /clock at
t publishes the requests of all samples up to t + lookahead (the driver profile does not depend on the
plant, and the controller picks the request whose stamp matches its sample), so the plant may publish
/clock less often than every sample. A repeated /clock (the plant's watchdog: the loop is waiting) re-sends
the requests of the next samples (at most RESEND_MAX, so that the controller's queue still holds the one it
waits for), and doubles the lookahead only if the loop waits for a sample not sent yet (up to MAX_LOOKAHEAD).
A reference that starts while the loop runs begins at the loop's sample; a /clock that goes back (a
restarted plant counts from 0) starts the drive again. Real time: a 50 Hz timer.
"""
from __future__ import annotations

import math
import sys

import numpy as np
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from ..core.driver import (MAX_LATERAL_FRACTION, PROFILES, Driver, DriverProfile, nominal_yaw_gain,
                           plausible_request, plausible_steer_rms)
from ..core.loop_state import RESTART_NS
from ..core.plant_config import PlantConfig
from ..core.vehicle import NOMINAL, NOMINAL_MU
from .common import MODES, QOS_CLOCK, QOS_COMMAND, QOS_LATCHED, TOPICS, accept, float_param, int_param, \
    reject, string_param
from .fastcdr import CdrWriter, clock_stamp
from .runner import run_node

_PROFILE_PARAMS = ("profile", "amplitude_deg", "frequency_hz", "period_s")
RESEND_MAX = QOS_COMMAND.depth // 2
MAX_LOOKAHEAD = 1000


class Reference(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("reference", **kwargs)
        self.mode = string_param(self, "mode", "lockstep", "timing mode", MODES, read_only=True)
        self.ts_s = float_param(self, "ts_s", PlantConfig.ts_s, 1e-4, 0.1, "sample time [s]", read_only=True)
        string_param(self, "profile", "random", "steer profile", PROFILES)
        float_param(self, "amplitude_deg", 2.0, 0.0, 30.0, "steer amplitude (rms for random) [deg]")
        float_param(self, "frequency_hz", 0.5, 0.01, 10.0, "sine frequency / random-steer bandwidth [Hz]")
        float_param(self, "period_s", 10.0, 0.1, 1e4, "step and double-lane-change period [s]")
        self.seed = int_param(self, "seed", 0, 0, 2**31 - 1, "seed of the random steer", read_only=True)
        self.lookahead = int_param(self, "lookahead", 10, 1, 100_000, "lock-step: samples published ahead of /clock",
                                   read_only=True)
        float_param(self, "max_lateral_accel", 0.4, 0.0, MAX_LATERAL_FRACTION,
                    "plausible driving: the request peaks near this share of mu g and never passes it (0: off)")
        self.ts_ns = round(self.ts_s * 1e9)
        self.mu, self.speed = NOMINAL_MU, NOMINAL.speed_mps          # what the driver feels, until /plant/theta
        self.theta_messages = 0
        self.gain = nominal_yaw_gain(NOMINAL)
        self._plausible({})
        self.driver = Driver(self._profile({}), self.ts_s, np.random.default_rng(self.seed))
        self.next_k, self.last_clock = 0, None
        self.sent: dict[int, float] = {}                # recent requests by sample, for re-sending
        self.pub = self.create_publisher(TwistStamped, TOPICS["reference"], QOS_COMMAND)
        self.create_subscription(JointState, TOPICS["theta"], self._on_theta, QOS_LATCHED)
        request = TwistStamped()
        request.header.frame_id = "base_link"
        self._request_bytes = CdrWriter(request, "header.stamp", ("twist.angular.z",))
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._applied)
        if self.mode == "lockstep":
            self.create_subscription(ClockMsg, TOPICS["clock"], self._on_clock, QOS_CLOCK, raw=True)
        else:
            self.create_timer(self.ts_s, self._tick)

    def _profile(self, new: dict) -> DriverProfile:
        v = {n: new.get(n, self.get_parameter(n).value) for n in _PROFILE_PARAMS}
        return DriverProfile(kind=v["profile"], amplitude_rad=math.radians(v["amplitude_deg"]),
                             frequency_hz=v["frequency_hz"], period_s=v["period_s"])

    def _validate(self, params: list[Parameter]):
        new = {p.name: p.value for p in params}
        try:
            self._profile(new)
        except ValueError as e:
            return reject(str(e))
        return accept()

    def _applied(self, params: list[Parameter]) -> None:
        if any(p.name in ("max_lateral_accel", "amplitude_deg") for p in params):
            self._plausible({p.name: p.value for p in params})
        if any(p.name in _PROFILE_PARAMS for p in params):
            k = self.driver.k                  # keep time and the random stream: only the shape changes
            rng = self.driver.rng if hasattr(self.driver, "rng") else np.random.default_rng(self.seed)
            self.driver = Driver(self._profile({}), self.ts_s, rng)
            self.driver.k = k

    def _on_theta(self, msg: JointState) -> None:
        self.theta_messages += 1
        table = dict(zip(msg.name, msg.position))
        mu, speed = table.get("mu", self.mu), table.get("speed", self.speed)
        if math.isfinite(mu) and mu > 0 and math.isfinite(speed) and speed > 0:
            if speed != self.speed:
                self.gain = float(nominal_yaw_gain(NOMINAL, speed))
            self.mu, self.speed = float(mu), float(speed)
            self._plausible({})

    def _plausible(self, new: dict) -> None:
        """The steer scale and the request's limit for the road and speed felt (at changes, not per sample)."""
        fraction = new.get("max_lateral_accel", self.get_parameter("max_lateral_accel").value)
        amplitude = math.radians(new.get("amplitude_deg", self.get_parameter("amplitude_deg").value))
        self._fraction = fraction
        if fraction <= 0:
            self._scale = 1.0
            return
        rms = float(plausible_steer_rms(self.mu, self.speed, fraction))
        self._scale = min(1.0, rms / amplitude) if amplitude > 0 else 1.0

    def _demand(self, steer: float) -> float:
        """The yaw-rate request [rad/s] for the profile's steer, plausible for the road and speed felt."""
        if self._fraction <= 0:
            return self.gain * steer
        return float(plausible_request(float(self.gain * steer * self._scale), self.mu, self.speed,
                                       float(self._fraction)))

    def _request(self, stamp: int, value: float) -> None:
        self.pub.publish(self._request_bytes(stamp, value))

    def _on_clock(self, raw: bytes) -> None:
        t = clock_stamp(raw)
        k = t // self.ts_ns
        if self.last_clock is None:                     # started (or restarted) while the loop runs: from k on
            self.next_k = max(self.next_k, k)
        elif t < self.last_clock - RESTART_NS:          # the plant started again from 0: so does the drive
            self.get_logger().warning(f"/clock went back from {self.last_clock * 1e-9:.3f} s to {t * 1e-9:.3f} s "
                                      "(a restarted plant?): the drive starts again")
            self.driver = Driver(self._profile({}), self.ts_s, np.random.default_rng(self.seed))
            self.next_k, self.sent = k, {}
        elif t == self.last_clock:
            if k >= self.next_k:                        # it waits for a sample not sent yet: look further ahead
                self.lookahead = min(2 * self.lookahead, max(MAX_LOOKAHEAD, self.get_parameter("lookahead").value))
            # The loop is waiting (the plant's watchdog): re-send the requests of the next samples, few enough
            # that the controller's reliable queue (depth QOS_COMMAND.depth) still holds them all on arrival.
            for j in sorted(s for s in self.sent if k <= s <= k + self.lookahead)[:RESEND_MAX]:
                self._request(j * self.ts_ns, self.sent[j])
        self.last_clock = t
        for old in [j for j in self.sent if j < k]:
            del self.sent[old]
        while self.next_k <= k + self.lookahead:
            j = self.next_k
            while self.driver.k < j:                    # keep the profile in time
                self.driver.step()
            value = self._demand(float(self.driver.step()))
            self.sent[j] = value
            self.next_k = j + 1
            self._request(j * self.ts_ns, value)

    def _tick(self) -> None:
        self._request(self.get_clock().now().nanoseconds, self._demand(float(self.driver.step())))


def main(args=None) -> int:
    return run_node(Reference, args)


if __name__ == "__main__":
    sys.exit(main())
