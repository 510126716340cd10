"""Driver demand: steer profiles and the yaw-rate request the reference generator makes of them.

Profiles: "step" (a square wave of ±A steps every half period), "sine", "random" (white noise through two
cascaded first-order low-passes at the bandwidth, scaled to rms A) and "double_lane_change" (two
opposite one-period sine steers separated by a straight, repeated every period). The yaw-rate request
is the nominal car's steady-state gain times the steer (docs/design.md §7).

`Driver` is stepped one sample at a time and works on a batch of drivers at once (arrays of shape (M,)):
the reference node uses M = 1, the E2 dataset many — the same arithmetic either way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .specs import spec_to_dict
from .vehicle import NOMINAL, NOMINAL_MASS_DELTA, NOMINAL_MU, VehicleParams, steady_state_gain

__all__ = ["PROFILES", "DriverProfile", "Driver", "nominal_yaw_gain", "PEAK_TO_RMS", "MAX_LATERAL_FRACTION",
           "lateral_yaw_rate_limit", "plausible_steer_rms", "plausible_request"]

PEAK_TO_RMS = 2.5            # a random steer's peak over a window is about 2.5x its rms (clipped above)
MAX_LATERAL_FRACTION = 0.5   # plausible driving: peak vx·|r| at most this share of μ g

PROFILES = ("step", "sine", "random", "double_lane_change")


@dataclass(frozen=True)
class DriverProfile:
    kind: str = "random"
    amplitude_rad: float = math.radians(2.0)
    frequency_hz: float = 0.5            # sine frequency, random-steer bandwidth
    period_s: float = 10.0               # step and double-lane-change repetition
    lane_change_s: float = 2.5           # duration of one lane change (one sine period)

    def __post_init__(self) -> None:
        if self.kind not in PROFILES:
            raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {self.kind!r}")
        for name in ("frequency_hz", "period_s", "lane_change_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.amplitude_rad) and 0 <= self.amplitude_rad <= math.radians(30)):
            raise ValueError(f"amplitude must lie in [0, 30] deg, got {math.degrees(self.amplitude_rad):.3g} deg")
        if self.kind == "double_lane_change" and 2 * self.lane_change_s + 1.0 > self.period_s:
            raise ValueError("double lane change: period must exceed two lane changes plus 1 s of straight")

    def to_dict(self) -> dict:
        return spec_to_dict(self)


def nominal_yaw_gain(params: VehicleParams = NOMINAL, speed=None):
    """Steady-state yaw rate per steer of the nominal car [1/s]; at each of `speed` [m/s] if given."""
    if speed is None:
        return float(steady_state_gain(NOMINAL_MU, NOMINAL_MASS_DELTA, params))
    return steady_state_gain(NOMINAL_MU, NOMINAL_MASS_DELTA, params, speed)


def lateral_yaw_rate_limit(mu, speed_mps, fraction):
    """The yaw rate [rad/s] at which vx·r reaches `fraction` of the road's friction limit μ g."""
    from .car import GRAVITY
    if all(isinstance(v, float) for v in (mu, speed_mps, fraction)):       # one driver (the node): floats
        return fraction * mu * GRAVITY / speed_mps
    return np.asarray(fraction, float) * np.asarray(mu, float) * GRAVITY / np.asarray(speed_mps, float)


def plausible_steer_rms(mu, speed_mps, fraction, params: VehicleParams = NOMINAL):
    """Steer rms [rad] of a random-steering driver whose request peaks near `fraction` of μ g.

    The driver adapts to the road: it asks for yaw rates that keep vx·|r| within the friction it feels.
    """
    return lateral_yaw_rate_limit(mu, speed_mps, fraction) / (nominal_yaw_gain(params, speed_mps) * PEAK_TO_RMS)


def plausible_request(request, mu, speed_mps, fraction):
    """The yaw-rate request [rad/s] held within ± the lateral limit: the driver's hands stop at the grip."""
    limit = lateral_yaw_rate_limit(mu, speed_mps, fraction)
    if isinstance(request, float) and isinstance(limit, float):             # one driver (the node): floats
        return max(min(request, limit), -limit)
    return np.clip(request, -limit, limit)


def _lowpass_pole(bandwidth_hz, ts_s: float):
    return np.exp(-2.0 * np.pi * np.asarray(bandwidth_hz, float) * ts_s)


def _cascade_rms(a):
    # Two identical first-order sections (1 − a)/(1 − a q^-1) driven by unit white noise:
    # sum h_k^2 = (1 − a)^4 (1 + a^2)/(1 − a^2)^3.
    return np.sqrt((1 - a) ** 4 * (1 + a * a) / (1 - a * a) ** 3)


class Driver:
    """Steer demand δ_k [rad] of one or many drivers, sample by sample.

    For "random", `amplitude` and `bandwidth` may be arrays of shape (M,) (one per driver) and `rng`
    supplies the white noise; the filter starts from its stationary spread so there is no start-up ramp.
    """

    def __init__(self, profile: DriverProfile, ts_s: float, rng: np.random.Generator | None = None,
                 batch: int | None = None, amplitude=None, bandwidth=None) -> None:
        self.profile, self.ts_s = profile, float(ts_s)
        self.batch = batch
        shape = () if batch is None else (batch,)
        self.amplitude = np.broadcast_to(np.asarray(profile.amplitude_rad if amplitude is None else amplitude,
                                                    float), shape)
        self.k = 0
        if profile.kind == "random":
            if rng is None:
                raise ValueError("the random profile needs a random generator")
            self.rng = rng
            bw = np.broadcast_to(np.asarray(profile.frequency_hz if bandwidth is None else bandwidth, float), shape)
            self._a = _lowpass_pole(bw, self.ts_s)
            self._gain = self.amplitude / _cascade_rms(self._a)
            # Stationary start: draw (x1, x2) from the cascade's stationary covariance.
            a = self._a
            v1 = (1 - a) / (1 + a)
            v2 = _cascade_rms(a) ** 2
            c = ((1 - a) * a * a * v1 + (1 - a) ** 3) / (1 - a * a)
            z1, z2 = rng.standard_normal(shape), rng.standard_normal(shape)
            self._x1 = np.sqrt(v1) * z1
            self._x2 = c / np.sqrt(v1) * z1 + np.sqrt(np.maximum(v2 - c * c / v1, 0.0)) * z2

    def step(self):
        """δ at the current sample, then advance to the next one."""
        p, t = self.profile, self.k * self.ts_s
        self.k += 1
        if p.kind == "random":
            w = self.rng.standard_normal(self._a.shape)
            self._x1 = self._a * self._x1 + (1 - self._a) * w
            self._x2 = self._a * self._x2 + (1 - self._a) * self._x1
            return self._gain * self._x2
        if p.kind == "sine":
            return self.amplitude * math.sin(2 * math.pi * p.frequency_hz * t)
        phase = t % p.period_s
        if p.kind == "step":
            return self.amplitude * (1.0 if phase < p.period_s / 2 else -1.0)
        # double lane change: left, straight 1 s, back, straight
        lc = p.lane_change_s
        if phase < lc:
            return self.amplitude * math.sin(2 * math.pi * phase / lc)
        if lc + 1.0 <= phase < 2 * lc + 1.0:
            return -self.amplitude * math.sin(2 * math.pi * (phase - lc - 1.0) / lc)
        return self.amplitude * 0.0

    def run(self, n: int) -> np.ndarray:
        """The next n samples, shape (n,) or (M, n)."""
        out = np.stack([np.asarray(self.step(), float) for _ in range(n)], axis=-1)
        return out
