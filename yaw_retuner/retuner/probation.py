"""Probation: every change of the gains in force is recorded with the stamp it took effect, and the windows
judged under it decide it. A window is judged against the change in force at its start, whatever came since: the
controller's answer to a revert may arrive before the samples of the window that caused it.

A consistent, accepted window is the tuner's best knowledge of the plant. So probation tells a new road from
bad gains this way (docs/trust.md, "Probation and revert"):
- a window that agrees with the gains on probation (within both intervals) passes them: they become the last
  good gains;
- a window that contradicts them supersedes them: the tuner applies the window's own gains (on probation in
  their turn), and never goes back to older ones for it (a road that changed is not a revert);
- a revert to the last good gains needs evidence that the loop is worse under the gains on probation: an
  oscillating steer, or a window refused as inconsistent twice in a row under them while the plant estimate
  stays steady (one inconsistent window is what a change of the plant within it looks like);
- gains the controller limited (its step limit or envelope: gains between those before and the ones the tuner
  asked for) are a step on the way to the request, which the next swap continues: never reverted for
  inconsistency.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["Change", "Probation", "ForeignChanges", "STEADY_MU"]

STEADY_MU = 0.1      # two windows' μ̂ within this relative change: the plant under them is the same


@dataclass
class Change:
    """One change of the gains in force."""

    since: int                         # stamp from which the gains are in force [ns]
    gains: tuple[float, float]         # (kp, Ti)
    widths: tuple[float, float]        # relative half-widths of their 95 % intervals where the tuner gave them
    speed: float | None                # the speed of the window that estimated them
    open: bool                         # on probation, undecided
    limited: bool = False              # a step the controller limited on the way to the tuner's request
    inconsistent_mu: float | None = None   # μ̂ of the last window under them refused as inconsistent
    superseded: str | None = None      # how the window that closed the probation contradicted them


def _between(before: float, now: float, asked: float) -> bool:
    """`now` lies on the way from `before` to `asked` (a step toward it, not past it)."""
    lo, hi = min(before, asked), max(before, asked)
    return lo - 1e-12 * abs(lo) <= now <= hi + 1e-12 * abs(hi)


class Probation:
    def __init__(self) -> None:
        self.good: tuple[float, float] | None = None       # the last gains that passed probation (or the first)
        self.current: tuple[float, float] | None = None    # gains in force in the controller
        self.changes: list[Change] = []
        self._widths: dict[tuple[float, float], tuple[float, float]] = {}   # published gains → their intervals
        self._speeds: dict[tuple[float, float], float | None] = {}         # published gains → their window's speed
        self.requested: tuple[float, float] | None = None  # the gains the tuner last asked for
        self.recent: deque = deque(maxlen=4)               # (start, end, Verdict) of the last windows judged

    def restart(self) -> None:
        """The plant's time started again: the stamps of the old time base mean nothing now."""
        self.changes, self.recent = [], deque(maxlen=4)

    def changed(self, stamp_ns: int, gains: tuple[float, float]) -> Change | None:
        """The gains in force are `gains` from `stamp_ns` on; the new Change if they differ from the last."""
        before = self.current
        changed = before is not None and gains != before
        if self.good is None:
            self.good = gains                            # the gains the loop started with: the first good ones
        self.current = gains
        if not changed:
            return None
        asked = self.requested
        limited = asked is not None and gains != asked and \
            all(_between(b, g, a) for b, g, a in zip(before, gains, asked))
        # Any new gain set is on probation (the tuner's, an operator's, anyone's), unless it is the last good one
        # coming back (a revert landing).
        change = Change(int(stamp_ns), gains, self._widths.get(asked if limited else gains, (0.0, 0.0)),
                        self._speeds.get(asked if limited else gains), gains != self.good, limited)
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
        self.requested = gains

    def cause(self, v, change: Change, max_speed_change: float) -> str | None:
        """For a window under gains on probation: why to revert them, or None (they pass, are superseded by the
        window's own gains, or, where the window said nothing about them, stay on probation)."""
        if v.kind == "oscillation":
            change.open = False
            return v.reason
        if v.kind == "consistency":
            mu = (v.plant or {}).get("mu")
            last, change.inconsistent_mu = change.inconsistent_mu, mu
            if change.limited or last is None or not mu or abs(mu / last - 1.0) > STEADY_MU:
                return None                              # once, or on a plant that moves: wait
            change.open = False
            return f"{v.reason}; twice in a row under them, on a steady plant (mu {last:.3g}, then {mu:.3g})"
        if v.reason is not None:
            return None                                  # the window says nothing (excitation, gaps, …): wait
        change.open = False
        at = change.speed
        if at and v.speed and abs(v.speed / at - 1.0) > max_speed_change:
            return None          # estimated at another speed: the window cannot contradict them (nor confirm)
        change.superseded = self.contradicts(v, change)
        if change.superseded is None and not change.limited:
            self.good = change.gains
        return None

    @staticmethod
    def contradicts(v, change: Change) -> str | None:
        """How an accepted window's own gains contradict the gains of `change` beyond both intervals, or None."""
        widths = (v.plant or {}).get("kp_halfwidth"), (v.plant or {}).get("ti_halfwidth")
        if widths[0] is None:
            return None
        for name, new, old, w_new, w_old in (("kp", v.kp, change.gains[0], widths[0], change.widths[0]),
                                             ("Ti", v.ti, change.gains[1], widths[1], change.widths[1])):
            if abs(math.log(new / old)) > w_new + w_old:
                return (f"the window under them estimates {name} {new:.4g}, outside the interval of the applied "
                        f"{old:.4g} (+-{100 * (w_new + w_old):.1f} % together)")
        return None


class ForeignChanges:
    """Changes of the gains this tuner did not cause (not its request, not a step the controller limited on the
    way to it, not a revert landing). One per window is an operator or another tuner, on probation like any
    change; more are one oscillating source (a forged /controller/gains at 200 Hz): those get no probation
    (each would revert, or cite a window it did not judge), and the windows they overlap are refused."""

    def __init__(self) -> None:
        self.last_ns: int | None = None
        self.span: tuple[int, int, int] | None = None     # (from, until, changes) of the oscillating source

    def storm(self, change: Change, requested: tuple[float, float] | None, window_ns: int) -> bool:
        """Whether `change` is part of such a storm (then closed: no probation)."""
        if not change.open or change.limited or change.gains == requested:
            return False
        t = change.since
        if self.last_ns is not None and t - self.last_ns < window_ns:
            change.open = False
            lo, _, n = self.span or (self.last_ns, t, 1)
            self.span = (min(lo, self.last_ns), t + window_ns, n + 1)
            self.last_ns = t
            return True
        self.last_ns = t
        return False

    def reason(self, start: int, end: int) -> str | None:
        """Why a window [start, end] is not judged, if the storm overlaps it."""
        if self.span is None or end < self.span[0] or start > self.span[1]:
            return None
        return (f"the gains in force changed {self.span[2]} times from another source than this tuner, faster "
                "than one window: one oscillating source, the window is not judged")
