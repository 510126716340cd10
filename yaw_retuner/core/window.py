"""The run-time tuner's bookkeeping without ROS: pairing of steer and yaw rate by stamp, the ring buffer of
the last N samples, the checks a window and an estimate must pass, and the hysteresis of applying gains.

Stamps are integer nanoseconds (a ROS `builtin_interfaces/Time` as sec·1e9 + nanosec): pairing and gap
checks are exact in lock-step. The tuner node is a thin ROS layer over these classes, and the bag replay
runs the same ones, so online and offline windows are identical.
"""
from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, fields

import numpy as np

from .loop_state import RESTART_NS
from .pi import DEFAULT_STEER_LIMIT_RAD

__all__ = ["WindowChecks", "SamplePairer", "SampleBuffer", "SpeedTrack", "check_window", "check_speed",
           "check_estimate", "relative_change", "should_apply", "steer_frequency_hz", "CHECK_SETTINGS",
           "MIN_SPEED_COVERAGE"]

MIN_SPEED_COVERAGE = 0.9       # share of a window's samples whose measured speed must be known


@dataclass(frozen=True)
class WindowChecks:
    """What a window must satisfy before the network sees it (SI units)."""

    window: int = 250
    ts_s: float = 0.02
    gap_tolerance: float = 0.25                    # a stamp step may deviate from Ts by this fraction
    min_steer_rms_rad: float = math.radians(0.1)   # excitation: rms of the steer about its mean
    # Excitation where the loop is shaped: the steer's rms frequency rms(Δu) / (2π Ts rms(u)) — for a sine
    # of f Hz it is ≈ f. The E2 WaveNet's error doubles on windows below ~0.5 Hz (slow steering carries
    # little information about the plant near the 3.5 Hz crossover): README, "Closed-loop models".
    min_steer_frequency_hz: float = 0.5
    steer_limit_rad: float = DEFAULT_STEER_LIMIT_RAD
    max_saturated_fraction: float = 0.0            # share of samples at the steer limit
    # Models of the real-car family: the window's speed may vary by at most this share of its mean (else
    # the plant is time-varying within the window), and must lie in the model's trained range.
    max_speed_change: float = 0.05

    def __post_init__(self) -> None:
        if not (isinstance(self.window, int) and self.window >= 2):
            raise ValueError(f"window must be an integer >= 2, got {self.window!r}")
        for name in ("ts_s", "gap_tolerance", "steer_limit_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("min_steer_rms_rad", "min_steer_frequency_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not (0.0 <= self.max_saturated_fraction <= 1.0):
            raise ValueError(f"max_saturated_fraction must lie in [0, 1], got {self.max_saturated_fraction!r}")
        if not (math.isfinite(self.max_speed_change) and 0.0 <= self.max_speed_change <= 1.0):
            raise ValueError(f"max_speed_change must lie in [0, 1], got {self.max_speed_change!r}")


# The checks' settable fields (window and Ts come from the model).
CHECK_SETTINGS = tuple(f.name for f in fields(WindowChecks) if f.name not in ("window", "ts_s"))


class SamplePairer:
    """Joins steer u_k and yaw rate y_k that carry the same stamp; emits pairs in stamp order.

    The controller stamps its steer with the stamp of the yaw rate it answered, so both halves of a sample
    share one stamp. A half whose partner never comes (a dropped message) is discarded once a newer sample
    completes, or `horizon` newer stamps are pending; the buffer then sees a stamp gap. The horizon is four
    windows: the steer is reliable, so a steer message lost in transport holds back every later steer until
    it is resent, while the best-effort yaw rate runs on. Played at 4x a recording that was itself 12x real
    time, a pause of 0.1 s in the resend put the yaw rate 1,250 samples ahead (measured): a horizon of one
    window dropped those halves; in real time the horizon is 4 s of a stalled topic.
    """

    def __init__(self, horizon: int = 1024, restart_ns: int = RESTART_NS) -> None:
        self.horizon = int(horizon)
        self.restart_ns = int(restart_ns)
        self._pending: OrderedDict[int, dict[str, float]] = OrderedDict()
        self.last_emitted: int | None = None
        self.dropped = 0
        self.restarts = 0              # times the stamps went back by more than restart_ns
        # stamps whose half came twice with different values: two sources on one topic (a watchdog's re-send
        # repeats the value); the newest few, for the window that holds them
        self.conflicts: deque[int] = deque(maxlen=64)
        self._last_sample: tuple[int, float, float] | None = None

    def add(self, stamp_ns: int, name: str, value: float) -> tuple[int, float, float] | None:
        """Add half a sample ("u" or "y"); return (stamp_ns, u, y) when it completes one, else None.

        A stamp more than `restart_ns` older than the last sample emitted means the time base started
        again (a restarted plant counts from sample 0): the pairer forgets its past and `restarts` grows."""
        if self.last_emitted is not None and stamp_ns < self.last_emitted - self.restart_ns:
            self._pending.clear()
            self.last_emitted = None
            self.restarts += 1
        if self.last_emitted is not None and stamp_ns <= self.last_emitted:
            last = self._last_sample
            if last is not None and stamp_ns == last[0] and float(value) != last[1 if name == "u" else 2]:
                self.conflicts.append(stamp_ns)          # the sample just paired, again with another value
            return None                                  # a repeat (watchdog re-send) or a stale message
        entry = self._pending.setdefault(stamp_ns, {})
        if name in entry and entry[name] != float(value):
            self.conflicts.append(stamp_ns)
        entry[name] = float(value)
        if "u" in entry and "y" in entry:
            # Everything older than a completed sample can no longer complete in order: drop it.
            for old in [s for s in self._pending if s < stamp_ns]:
                del self._pending[old]
                self.dropped += 1
            del self._pending[stamp_ns]
            self.last_emitted = stamp_ns
            self._last_sample = (stamp_ns, entry["u"], entry["y"])
            return stamp_ns, entry["u"], entry["y"]
        while len(self._pending) > self.horizon:
            self._pending.popitem(last=False)
            self.dropped += 1
        return None


class SampleBuffer:
    """Ring buffer of the last `size` (stamp, u, y) samples; `due(hop)` says when a new window is ready."""

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self._stamps = np.zeros(self.size, dtype=np.int64)
        self._u = np.zeros(self.size)
        self._y = np.zeros(self.size)
        self._next = 0
        self.count = 0                 # samples pushed in total
        self.since_window = 0          # samples pushed since the last window was taken

    def push(self, stamp_ns: int, u: float, y: float) -> None:
        i = self._next
        self._stamps[i], self._u[i], self._y[i] = stamp_ns, u, y
        self._next = (i + 1) % self.size
        self.count += 1
        self.since_window += 1

    @property
    def last_stamp(self) -> int | None:
        """Stamp of the newest sample held (None: empty)."""
        return int(self._stamps[(self._next - 1) % self.size]) if self.count else None

    @property
    def full(self) -> bool:
        return self.count >= self.size

    def due(self, hop: int) -> bool:
        return self.full and (self.count == self.size or self.since_window >= hop)

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps_ns, u, y) of the last `size` samples in time order (copies); restarts the hop count."""
        k = self._next
        self.since_window = 0
        return tuple(np.concatenate([a[k:], a[:k]]) for a in (self._stamps, self._u, self._y))

    def clear(self) -> None:
        self.count = self.since_window = self._next = 0

    def drop_before(self, stamp_ns: int) -> None:
        """Forget the samples older than `stamp_ns`; the next window is due once the buffer is full again."""
        n = min(self.count, self.size)
        if n == 0 or self.last_stamp is None:
            return
        order = np.roll(np.arange(self.size), -self._next)[self.size - n:]
        if self._stamps[order].min() >= stamp_ns:
            return                       # nothing older: the hop count stands (a swap does not make a window due)
        stamps, u, y = self.take()
        keep = stamps[self.size - n:] >= stamp_ns
        kept = [(s, a, b) for s, a, b, k in zip(stamps[self.size - n:], u[self.size - n:], y[self.size - n:], keep)
                if k]
        self.clear()
        for sample in kept:
            self.push(int(sample[0]), float(sample[1]), float(sample[2]))


class SpeedTrack:
    """The measured speed by sample stamp (it arrives on its own topic, in any order with the rest)."""

    def __init__(self, keep: int) -> None:
        self.keep = int(keep)
        self._v: OrderedDict[int, float] = OrderedDict()

    def add(self, stamp_ns: int, speed_mps: float) -> None:
        if self._v and stamp_ns < next(reversed(self._v)) - RESTART_NS:
            self._v.clear()                              # the time base started again
        self._v[int(stamp_ns)] = float(speed_mps)
        while len(self._v) > self.keep:
            self._v.popitem(last=False)

    def at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Speed at each stamp, NaN where none was received."""
        if not self._v:
            return np.full(len(stamps_ns), math.nan)
        get = self._v.get
        return np.array([get(s, math.nan) for s in np.asarray(stamps_ns, np.int64).tolist()], dtype=float)


def check_speed(speed: np.ndarray, checks: WindowChecks, trained: tuple[float, float] | None,
                tolerance: float = 0.0) -> tuple[float, str | None]:
    """(mean speed, None) if a window's measured speeds (NaN: not received) may be used, else (NaN, reason)."""
    known = speed[~np.isnan(speed)]
    if known.size < MIN_SPEED_COVERAGE * speed.size:
        return math.nan, f"no measured speed for {speed.size - known.size} of {speed.size} samples"
    if not np.all(np.isfinite(known)) or np.any(known <= 0):
        return math.nan, "measured speed not finite or not > 0"
    mean = float(np.mean(known))
    change = float((known.max() - known.min()) / mean)
    if change > checks.max_speed_change:
        return math.nan, (f"speed changes by {change * 100:.1f} % within the window (limit "
                          f"{checks.max_speed_change * 100:.3g} %): the plant is time-varying")
    if trained is not None and not (trained[0] * (1 - tolerance) <= mean <= trained[1] * (1 + tolerance)):
        if trained[0] == trained[1]:
            return math.nan, f"speed {mean:.3g} m/s: the model knows the plant at {trained[0]:.3g} m/s only"
        return math.nan, (f"speed {mean:.3g} m/s outside the model's trained range [{trained[0]:.3g}, "
                          f"{trained[1]:.3g}] m/s")
    return mean, None


def steer_frequency_hz(u: np.ndarray, ts_s: float) -> float:
    """rms frequency of a steer window: rms(Δu) / (2π Ts rms(u)), ≈ f for a sine of f Hz (0 for u ≡ 0)."""
    u = np.asarray(u, dtype=float)
    if len(u) < 2:
        return 0.0
    r = math.sqrt(float(u @ u) / len(u))
    du = u[1:] - u[:-1]
    return 0.0 if r == 0.0 else math.sqrt(float(du @ du) / len(du)) / (2 * math.pi * ts_s * r)


def check_window(stamps_ns: np.ndarray, u: np.ndarray, y: np.ndarray, checks: WindowChecks) -> str | None:
    """None if the window may be used, else the reason it is rejected (one line)."""
    if u.shape != (checks.window,) or y.shape != (checks.window,) or stamps_ns.shape != (checks.window,):
        return f"window has {u.shape} samples, expected {checks.window}"
    bad_y, bad_u = int(np.count_nonzero(~np.isfinite(y))), int(np.count_nonzero(~np.isfinite(u)))
    if bad_y or bad_u:
        return f"non-finite samples: {bad_y} yaw rate, {bad_u} steer"
    steps = (stamps_ns[1:] - stamps_ns[:-1]) * 1e-9
    off = np.abs(steps - checks.ts_s) > checks.gap_tolerance * checks.ts_s
    if off.any():
        k = int(np.argmax(off))
        return (f"stamp gap: {np.count_nonzero(off)} step(s) off Ts = {checks.ts_s:g} s, first {steps[k]:.4g} s "
                f"after sample {k}")
    n = len(u)
    centred = u - u.sum() / n
    rms = math.sqrt(float(centred @ centred) / n)      # the steer's standard deviation
    if rms < checks.min_steer_rms_rad:
        return (f"too little excitation: steer rms {math.degrees(rms):.3g} deg < "
                f"{math.degrees(checks.min_steer_rms_rad):.3g} deg")
    f = steer_frequency_hz(u, checks.ts_s)
    if f < checks.min_steer_frequency_hz:
        return (f"too little excitation near the crossover: steer rms frequency {f:.3g} Hz < "
                f"{checks.min_steer_frequency_hz:.3g} Hz")
    sat = np.count_nonzero(np.abs(u) >= checks.steer_limit_rad * (1 - 1e-9)) / n
    if sat > checks.max_saturated_fraction:
        return (f"steer saturated in {sat * 100:.1f} % of the window "
                f"(limit {math.degrees(checks.steer_limit_rad):.3g} deg)")
    return None


def check_estimate(kp: float, ti: float, bounds: dict, tolerance: float = 0.0) -> str | None:
    """None if (kp, Ti) are finite and within the training labels' bounds (widened by `tolerance`, relative)."""
    if not (math.isfinite(kp) and math.isfinite(ti)):
        return f"non-finite estimate kp = {kp!r}, Ti = {ti!r}"
    for name, v in (("kp", kp), ("ti", ti)):
        lo, hi = bounds[name]
        if not (lo * (1 - tolerance) <= v <= hi * (1 + tolerance)):
            return f"estimate {name} = {v:.4g} outside the training labels [{lo:.4g}, {hi:.4g}]"
    return None


def relative_change(current: tuple[float, float], proposed: tuple[float, float]) -> float:
    """max(|kp'/kp − 1|, |Ti'/Ti − 1|)."""
    return max(abs(proposed[0] / current[0] - 1.0), abs(proposed[1] / current[1] - 1.0))


def should_apply(current: tuple[float, float], proposed: tuple[float, float], hysteresis: float) -> bool:
    """Apply only changes larger than the hysteresis (relative), so noise does not keep swapping gains."""
    return relative_change(current, proposed) > hysteresis
