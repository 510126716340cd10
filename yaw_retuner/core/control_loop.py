"""The controller's bookkeeping without ROS: which gains may reach the PI and when, which reference request
answers which yaw-rate sample, and the PRBS dither.

`GainSchedule` holds the swaps waiting for their apply time (stamp of the first sample under the new gains;
−1: the next sample) and hands out those due at a sample. `LockstepPairs` pairs the reference's requests
with the plant's samples by stamp in lock-step, where either may come first. `Dither` is E2's ± PRBS added
after the PI and its saturation. The controller node only moves messages in and out of these.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .signals import PRBS_PERIOD, prbs_sequence

__all__ = ["KP_RANGE", "TI_RANGE", "MAX_SCHEDULED", "MAX_REQUESTS", "gains_problem", "apply_time_problem", "Swap",
           "GainSchedule", "LockstepPairs", "Dither"]

KP_RANGE = (1e-3, 10.0)
TI_RANGE = (1e-3, 10.0)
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


def apply_time_problem(at_s: float, loop_ns: int, max_ahead_ns: int, max_late_ns: int | None = None) -> str | None:
    """None if a swap may be scheduled at `at_s` [s] while the loop is at `loop_ns`, else the reason: not finite,
    negative, further ahead than `max_ahead_ns`, or further behind than `max_late_ns` (None: any age; a stale
    or replayed message is not a decision about the loop as it is now)."""
    if not math.isfinite(at_s):
        return f"apply_at_s = {at_s!r} is not finite"
    if at_s < 0:
        return f"apply_at_s = {at_s:.6g} is negative"
    ahead = at_s - loop_ns * 1e-9
    if ahead > max_ahead_ns * 1e-9:
        return (f"apply_at_s = {at_s:.6g} lies {ahead:.4g} s after the loop's time {loop_ns * 1e-9:.6g} s "
                f"(max_apply_ahead_s {max_ahead_ns * 1e-9:g})")
    if max_late_ns is not None and -ahead > max_late_ns * 1e-9:
        return (f"apply_at_s = {at_s:.6g} lies {-ahead:.4g} s before the loop's time {loop_ns * 1e-9:.6g} s: "
                f"stale or replayed (max_apply_late_s {max_late_ns * 1e-9:g})")
    return None


@dataclass(frozen=True)
class Swap:
    """New gains for the sample stamped `apply_at_ns` (−1: the next one); `arrived_ns`: the loop's time when
    the message came (None: no sample yet)."""

    apply_at_ns: int
    kp: float
    ti: float
    source: str
    arrived_ns: int | None = None

    def late_ns(self, ts_ns: int) -> int | None:
        """How late the swap came, if the loop had passed its apply time by a sample or more when it arrived
        (a swap that came early, and whose next sample lies a little after the apply time, is not late)."""
        if self.apply_at_ns < 0 or self.arrived_ns is None:
            return None
        late = self.arrived_ns - self.apply_at_ns
        return late if late >= ts_ns else None


class GainSchedule:
    """Swaps waiting for their apply time, in the order they become due."""

    def __init__(self, limit: int = MAX_SCHEDULED) -> None:
        self.limit = int(limit)
        self.swaps: list[Swap] = []

    def __len__(self) -> int:
        return len(self.swaps)

    def full(self) -> bool:
        return len(self.swaps) >= self.limit

    def add(self, swap: Swap) -> None:
        self.swaps.append(swap)
        self.swaps.sort(key=lambda s: s.apply_at_ns)

    def due(self, stamp_ns: int) -> list[Swap]:
        """The swaps whose apply time has come at the sample `stamp_ns`, removed from the schedule."""
        n = 0
        while n < len(self.swaps) and self.swaps[n].apply_at_ns <= stamp_ns:
            n += 1
        due, self.swaps = self.swaps[:n], self.swaps[n:]
        return due

    def forget_timed(self) -> None:
        """After a restart of the time base: apply times belonged to the old time; "next sample" swaps stay."""
        self.swaps = [s for s in self.swaps if s.apply_at_ns < 0]


class LockstepPairs:
    """Reference requests and yaw-rate samples by stamp, until both halves of a sample are there."""

    def __init__(self, limit: int = MAX_REQUESTS) -> None:
        self.limit = int(limit)
        self.requests: dict[int, float] = {}
        self.waiting: dict[int, float] = {}       # samples whose request has not come

    def request(self, stamp_ns: int, r: float) -> tuple[bool, float | None]:
        """Store a request: (False, None) if refused because `limit` wait already, else (True, y) with the
        sample that waited for it (None: none)."""
        if len(self.requests) >= self.limit and stamp_ns not in self.requests:
            return False, None
        self.requests[stamp_ns] = r
        return True, self.waiting.pop(stamp_ns, None)

    def sample(self, stamp_ns: int, y: float) -> float | None:
        """The request for this sample, or None (the sample then waits for it)."""
        r = self.requests.get(stamp_ns)
        if r is None:
            self.waiting[stamp_ns] = y
        return r

    def answered(self, stamp_ns: int) -> None:
        """Forget everything up to the sample just answered."""
        for table in (self.requests, self.waiting):
            for s in [s for s in table if s <= stamp_ns]:
                del table[s]

    def restart(self, new_time_ns: int) -> None:
        """The time base restarted: requests stamped before `new_time_ns` are the new time's, the rest old."""
        self.requests = {s: r for s, r in self.requests.items() if s < new_time_ns}
        self.waiting.clear()


class Dither:
    """± amplitude from the 9-bit PRBS, at phase `offset` for sample 0 (0 amplitude: none)."""

    def __init__(self, amplitude_rad: float, offset: int = 0) -> None:
        if not (math.isfinite(amplitude_rad) and amplitude_rad >= 0):
            raise ValueError(f"dither amplitude must be finite and >= 0, got {amplitude_rad!r}")
        self.amplitude_rad, self.offset = float(amplitude_rad), int(offset)
        self._prbs: np.ndarray | None = prbs_sequence() if amplitude_rad > 0 else None

    def __call__(self, k: int) -> float:
        if self._prbs is None:
            return 0.0
        return self.amplitude_rad if self._prbs[(self.offset + k) % PRBS_PERIOD] == 1 else -self.amplitude_rad
