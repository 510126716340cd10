"""The tuner's sample stream: steer and yaw-rate halves paired by stamp into the window buffer, the measured
speed beside them, and the swaps of the controller's gains.

When the controller's gains change (a swap applied at sample s), the samples before s are dropped once the
first sample from s on comes, and any older one that arrives after that is ignored (the topics are not ordered
among each other: the decisions do not depend on which came first). A window then never mixes two
controllers, and the next window is the first samples under the new gains.
"""
from __future__ import annotations

import numpy as np

from ..core.window import SampleBuffer, SamplePairer, SpeedTrack

__all__ = ["SampleStream"]


class SampleStream:
    def __init__(self, window: int) -> None:
        self.pairer, self.buffer = SamplePairer(), SampleBuffer(window)
        self.speeds = SpeedTrack(keep=2 * window)
        self._swap_ns: int | None = None                      # stamp of the last swap: older samples are not used
        self._pending: list[int] = []                         # swaps announced, no sample under them yet

    def add(self, stamp_ns: int, name: str, value: float, hop: int) -> tuple[bool, tuple | None]:
        """Half a sample ("u" steer or "y" yaw rate) or the measured speed ("v"). Returns (restarted: the plant's
        time started again, a new drive; the (stamps, u, y) window when one is due every `hop` samples)."""
        if name == "v":
            self.speeds.add(stamp_ns, value)
            return False, None
        restarts = self.pairer.restarts
        sample = self.pairer.add(stamp_ns, name, value)
        restarted = self.pairer.restarts != restarts
        if restarted:
            self.buffer.clear()
            self._swap_ns, self._pending = None, []
        if sample is None:
            return restarted, None
        t = sample[0]
        if self._swap_ns is not None and t < self._swap_ns:
            return restarted, None                       # under older gains, after their window was dropped
        while self._pending and t >= self._pending[0]:
            self._swap_ns = self._pending.pop(0)         # the first sample under the new gains: drop the older
            self.buffer.drop_before(self._swap_ns)
        self.buffer.push(*sample)
        if not self.buffer.due(hop):
            return restarted, None
        return restarted, self.buffer.take()

    def swap(self, stamp_ns: int) -> None:
        """The gains in force changed from sample `stamp_ns` on. Older samples are dropped when the first sample
        under the new gains comes: a swap's message may overtake the last samples under the old gains, and
        those may still complete a window that ends before the swap."""
        self._pending = sorted(self._pending + [int(stamp_ns)])
        last = self.buffer.last_stamp
        while self._pending and last is not None and last >= self._pending[0]:
            self._swap_ns = self._pending.pop(0)
            self.buffer.drop_before(self._swap_ns)

    def speeds_at(self, stamps: np.ndarray) -> np.ndarray:
        return self.speeds.at(stamps)
