"""Probation: every change of the gains in force is recorded with the stamp it took effect, and the first
window judged under it may close it (the gains become the last good ones) or fail it (the tuner reverts to
the last good gains). A window is judged against the change in force at its start, whatever came since: the
controller's answer to a revert may arrive before the samples of the window that caused it.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["Change", "Probation", "REVERT_KINDS"]

# Refusals of a window under gains on probation that revert them (besides a contradiction of their interval).
REVERT_KINDS = ("consistency", "oscillation")


@dataclass
class Change:
    """One change of the gains in force."""

    since: int                         # stamp from which the gains are in force [ns]
    gains: tuple[float, float]         # (kp, Ti)
    widths: tuple[float, float]        # relative half-widths of their 95 % intervals where the tuner gave them
    speed: float | None                # the speed of the window that estimated them
    open: bool                         # on probation, undecided


class Probation:
    def __init__(self) -> None:
        self.good: tuple[float, float] | None = None       # the last gains that passed probation (or the first)
        self.current: tuple[float, float] | None = None    # gains in force in the controller
        self.changes: list[Change] = []
        self._widths: dict[tuple[float, float], tuple[float, float]] = {}   # published gains → their intervals
        self._speeds: dict[tuple[float, float], float | None] = {}         # published gains → their window's speed
        self.recent: deque = deque(maxlen=4)               # (start, end, Verdict) of the last windows judged

    def restart(self) -> None:
        """The plant's time started again: the stamps of the old time base mean nothing now."""
        self.changes, self.recent = [], deque(maxlen=4)

    def changed(self, stamp_ns: int, gains: tuple[float, float]) -> Change | None:
        """The gains in force are `gains` from `stamp_ns` on; the new Change if they differ from the last."""
        changed = self.current is not None and gains != self.current
        if self.good is None:
            self.good = gains                            # the gains the loop started with: the first good ones
        self.current = gains
        if not changed:
            return None
        # Any new gain set is on probation (the tuner's, an operator's, anyone's), unless it is the last good one
        # coming back (a revert landing).
        change = Change(int(stamp_ns), gains, self._widths.get(gains, (0.0, 0.0)), self._speeds.get(gains),
                        gains != self.good)
        self.changes = sorted(self.changes + [change], key=lambda c: c.since)[-8:]
        return change

    @property
    def trial(self) -> Change | None:
        """The latest change of the gains, if it is still on probation."""
        return self.changes[-1] if self.changes and self.changes[-1].open else None

    def change_at(self, stamp: int) -> Change | None:
        at = None
        for c in self.changes:
            if c.since <= stamp:
                at = c
        return at

    def published(self, gains: tuple[float, float], widths: tuple[float, float] | None, speed: float | None) -> None:
        """Gains the tuner asked for, with their intervals and the speed they were estimated at."""
        if widths is not None:
            self._widths = {gains: widths}
        self._speeds = {gains: speed}

    def cause(self, v, change: Change, max_speed_change: float) -> str | None:
        """For a window under gains on probation: why to revert them, or None (then they pass, or, where the
        window said nothing about them, stay on probation). Closes the probation unless the window said nothing."""
        if v.reason is not None and v.kind not in REVERT_KINDS:
            return None                                  # the window says nothing (excitation, gaps, …): wait
        change.open = False
        if v.kind in REVERT_KINDS:
            return v.reason
        widths = (v.plant or {}).get("kp_halfwidth"), (v.plant or {}).get("ti_halfwidth")
        at = change.speed
        if at and v.speed and abs(v.speed / at - 1.0) > max_speed_change:
            return None          # estimated at another speed: the window cannot contradict them (nor confirm)
        if widths[0] is not None:
            for name, new, old, w_new, w_old in (("kp", v.kp, change.gains[0], widths[0], change.widths[0]),
                                                 ("Ti", v.ti, change.gains[1], widths[1], change.widths[1])):
                if abs(math.log(new / old)) > w_new + w_old:
                    return (f"the window under them estimates {name} {new:.4g}, outside the interval of the "
                            f"applied {old:.4g} (+-{100 * (w_new + w_old):.1f} % together)")
        self.good = change.gains
        return None
