"""The run-time tuner without ROS: samples in, checked windows through the network, decisions out.

When the controller's gains change (a swap applied at sample s), the samples before s are dropped once the
first sample from s on comes, and any older one that arrives after that is ignored (the topics are not
ordered among each other: the decisions do not depend on which came first). A window then never mixes
two controllers (the E2 windows it was trained on have one), and the next window
is the first 250 samples under the new gains.

With `merge_tolerance` > 0, an accepted window whose kp and Ti both agree with the previous accepted
window's own estimate within that relative tolerance publishes the geometric mean of the two (README:
the measured trade-off; off by default).

The tuner node and the bag replay both run this class, fed with the same (stamp, steer | yaw rate)
halves in the same order, so a replay with the online model reproduces the online gains exactly.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .core.window import (CHECK_SETTINGS, SampleBuffer, SamplePairer, SpeedTrack, WindowChecks, check_estimate,
                          check_speed, check_window, relative_change, should_apply)

__all__ = ["WindowResult", "WindowTuner", "TunerSettings", "APPLY_MODES", "TUNER_SETTINGS", "MIN_HOP"]

APPLY_MODES = ("live", "log_only")
MIN_HOP = 10          # samples between windows: below it the network runs nearly every sample (0.2 s at 50 Hz)
# Besides hop, apply mode and the checks:
TUNER_SETTINGS = ("hysteresis", "bound_tolerance", "apply_delay", "merge_tolerance", "consistency_limit",
                  "refine_steps", "noise_std", "refined_gains")


@dataclass(frozen=True)
class TunerSettings:
    """How the tuner decides, besides the window checks: the defaults of the node's parameters, of the replay
    and of `WindowTuner`, kept here once."""

    hop: int = 250                  # samples between two windows
    apply_mode: str = "live"        # live: gains are applied; log_only: only published
    hysteresis: float = 0.01        # relative change needed to apply
    bound_tolerance: float = 0.02   # relative margin around the training labels' (and speeds') range
    apply_delay: int = 5            # samples from a window's end to the swap
    merge_tolerance: float = 0.0    # > 0: agreeing consecutive estimates publish their geometric mean
    # Models of the paper's twin (E2): the window is refused when the twin at the refined Θ̂ leaves more than
    # this many σ of rms residual (0: no check). 1.25 from benchmarks/consistency.py: ≤ 2 % false refusals.
    consistency_limit: float = 1.25
    refine_steps: int = 1           # Gauss-Newton steps of the output error from the Θ̂ of the gains
    noise_std: float = 0.0          # σ of the yaw-rate sensor [rad/s]; 0: the model's training σ
    # Publish R(Θ̂) of the refined estimate instead of the network's gains (models of the twin, with the check
    # on). Off by default: better on E2's windows (kp 0.20 % / Ti 0.25 % rms against 0.62 % / 0.79 %,
    # benchmarks/consistency.py) but worse on the demo's plausible drive (153 of 288 windows of constant plant
    # within 2 % over 32 seeds, against 218 for the network: benchmarks/demo_seeds.py).
    refined_gains: bool = False

    def __post_init__(self) -> None:
        if self.apply_mode not in APPLY_MODES:
            raise ValueError(f"apply_mode must be one of {', '.join(APPLY_MODES)}, got {self.apply_mode!r}")
        if not MIN_HOP <= int(self.hop):
            raise ValueError(f"hop must be at least {MIN_HOP} samples, got {self.hop}")
        if not (math.isfinite(self.consistency_limit) and self.consistency_limit >= 0):
            raise ValueError(f"consistency_limit must be finite and >= 0, got {self.consistency_limit!r}")
        if not 0 <= int(self.refine_steps) <= 10:
            raise ValueError(f"refine_steps must lie in [0, 10], got {self.refine_steps!r}")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0, got {self.noise_std!r}")


@dataclass(frozen=True)
class WindowResult:
    start_ns: int
    end_ns: int
    kp: float                 # NaN when the window was rejected before the network ran
    ti: float
    reason: str | None        # None: accepted; else why the window or its estimate was rejected
    applied: bool
    apply_at_ns: int
    why: str                  # "applied", "within hysteresis", "log only" or "rejected: …"
    network_s: float
    plant: dict | None = None  # the model's estimate of the plant (mu, mass_delta, …) where it makes one


class WindowTuner:
    def __init__(self, predictor, checks: WindowChecks, hop: int = TunerSettings.hop,
                 apply_mode: str = TunerSettings.apply_mode, hysteresis: float = TunerSettings.hysteresis,
                 bound_tolerance: float = TunerSettings.bound_tolerance, apply_delay: int = TunerSettings.apply_delay,
                 merge_tolerance: float = TunerSettings.merge_tolerance,
                 consistency_limit: float = TunerSettings.consistency_limit,
                 refine_steps: int = TunerSettings.refine_steps, noise_std: float = TunerSettings.noise_std,
                 refined_gains: bool = TunerSettings.refined_gains) -> None:
        TunerSettings(hop, apply_mode, hysteresis, bound_tolerance, apply_delay, merge_tolerance,   # checks them
                      consistency_limit, refine_steps, noise_std, bool(refined_gains))
        if checks.window != predictor.window:
            raise ValueError(f"window {checks.window} differs from the model's {predictor.window}")
        self.predictor, self.checks = predictor, checks
        self.hop, self.apply_mode, self.hysteresis = int(hop), apply_mode, float(hysteresis)
        self.bound_tolerance, self.apply_delay = float(bound_tolerance), int(apply_delay)
        self.merge_tolerance = float(merge_tolerance)
        self.consistency_limit, self.refine_steps = float(consistency_limit), int(refine_steps)
        self.noise_std, self.refined_gains = float(noise_std), bool(refined_gains)
        # The consistency check simulates the paper's twin: it applies to models of that family (E2).
        self.checks_consistency = getattr(predictor, "experiment", None) == "e2"
        self._inverse = None
        if self.checks_consistency:              # built here: its imports take ~2 s, not to be paid mid-run
            from .identification.consistency import twin_inverse
            vehicle = predictor.spec["vehicle"]
            self._inverse = twin_inverse(float(vehicle["speed_mps"]), float(vehicle["ts_s"]))
        self._last: tuple[float, float] | None = None         # the previous window's own estimate
        self.pairer, self.buffer = SamplePairer(), SampleBuffer(checks.window)
        self.speeds = SpeedTrack(keep=2 * checks.window)
        self.takes_speed = bool(getattr(predictor, "takes_speed", False))
        self.speed_range = predictor.label_bounds.get("speed") if self.takes_speed else None
        self.trained_speed = getattr(predictor, "trained_speed", None)
        self.current: tuple[float, float] | None = None       # gains in force in the controller
        self._swap_ns: int | None = None                      # stamp of the last swap: older samples are not used
        self._pending_swaps: list[int] = []                   # swaps announced, no sample under them yet
        self.counts = {"windows": 0, "rejected": 0, "published": 0, "applied": 0}

    def settings(self) -> dict[str, float]:
        """What a replay needs besides hop and apply mode to make the same decisions (TUNER_SETTINGS and
        the window checks' CHECK_SETTINGS)."""
        return {**{k: float(getattr(self, k)) for k in TUNER_SETTINGS},
                **{k: float(getattr(self.checks, k)) for k in CHECK_SETTINGS}}

    def add(self, stamp_ns: int, name: str, value: float) -> WindowResult | None:
        """Half a sample ("u" steer or "y" yaw rate), or the measured speed ("v"); a WindowResult when it
        completes a due window."""
        if name == "v":
            self.speeds.add(stamp_ns, value)
            return None
        restarts = self.pairer.restarts
        sample = self.pairer.add(stamp_ns, name, value)
        if self.pairer.restarts != restarts:             # the plant's time started again: a new drive
            self.buffer.clear()
            self._last = self._swap_ns = None
            self._pending_swaps = []
        if sample is None:
            return None
        t = sample[0]
        if self._swap_ns is not None and t < self._swap_ns:
            return None                                  # under older gains, after their window was dropped
        while self._pending_swaps and t >= self._pending_swaps[0]:
            self._swap_ns = self._pending_swaps.pop(0)   # the first sample under the new gains: drop the older
            self.buffer.drop_before(self._swap_ns)
        self.buffer.push(*sample)
        if not self.buffer.due(self.hop):
            return None
        return self.evaluate(*self.buffer.take())

    def controller_changed(self, stamp_ns: int, gains: tuple[float, float]) -> None:
        """The gains in force changed from sample `stamp_ns` on (a /controller/gains message)."""
        changed = self.current is not None and gains != self.current
        self.current = gains
        if changed:
            # Dropped when the first sample under the new gains comes: a swap's message may overtake the last
            # samples under the old gains (the topics are not ordered among each other), and those may still
            # complete a window that ends before the swap.
            self._pending_swaps = sorted(self._pending_swaps + [int(stamp_ns)])
            last = self.buffer.last_stamp
            while self._pending_swaps and last is not None and last >= self._pending_swaps[0]:
                self._swap_ns = self._pending_swaps.pop(0)
                self.buffer.drop_before(self._swap_ns)

    def _consistency(self, u: np.ndarray, y: np.ndarray, kp: float, ti: float) -> tuple[dict, str | None]:
        """The plant estimate (μ̂, ΔM̂, residual/σ) and the reason to refuse the window, if any."""
        from .core.rule import tune
        from .identification.consistency import check_consistency
        sigma = self.noise_std or float(self.predictor.spec["noise_std"])
        c = check_consistency(u, y, kp, ti, sigma, self._inverse, self.refine_steps)
        g = tune(c.mu, c.mass_delta, self._inverse.params)
        plant = {"mu": c.mu, "mass_delta": c.mass_delta, "residual_ratio": c.ratio, "kp_network": kp,
                 "ti_network": ti, "kp_refined": float(g.kp), "ti_refined": float(g.ti)}
        if c.ratio > self.consistency_limit:
            return plant, (f"the twin at mu {c.mu:.3g}, mass_delta {c.mass_delta:.0f} kg leaves {c.ratio:.2f} sigma "
                           f"of residual (limit {self.consistency_limit:g}): not a plant of the model's family")
        return plant, None

    def evaluate(self, stamps: np.ndarray, u: np.ndarray, y: np.ndarray) -> WindowResult:
        self.counts["windows"] += 1
        reason = check_window(stamps, u, y, self.checks)
        kp = ti = math.nan
        network_s = 0.0
        speed = None
        if reason is None and self.takes_speed:
            speed, reason = check_speed(self.speeds.at(stamps), self.checks,
                                        None if self.speed_range is None else tuple(self.speed_range),
                                        self.bound_tolerance)
        elif reason is None and self.trained_speed is not None:
            measured = self.speeds.at(stamps)
            if not np.all(np.isnan(measured)):          # a speed is measured: it must be the model's
                _, reason = check_speed(measured, self.checks, (self.trained_speed, self.trained_speed),
                                        self.bound_tolerance)
        plant = None
        if reason is None:
            t0 = time.perf_counter()
            if self.takes_speed:
                est = self.predictor.predict_plant(u, y, speed=speed)
                kp_a, ti_a = est.pop("kp"), est.pop("ti")
                plant = {k: float(v[0]) for k, v in est.items()} or None
            else:
                kp_a, ti_a = self.predictor.predict(u, y)
            network_s = time.perf_counter() - t0
            kp, ti = float(kp_a[0]), float(ti_a[0])
            reason = check_estimate(kp, ti, self.predictor.label_bounds, self.bound_tolerance)
            if reason is None and self.checks_consistency and self.consistency_limit > 0:
                plant, reason = self._consistency(u, y, kp, ti)
                if reason is None and self.refined_gains:
                    kp, ti = plant["kp_refined"], plant["ti_refined"]
        end = int(stamps[-1])
        apply_at = end + self.apply_delay * round(self.checks.ts_s * 1e9)
        if reason is not None:
            self._last = None
            self.counts["rejected"] += 1
            return WindowResult(int(stamps[0]), end, kp, ti, reason, False, apply_at, f"rejected: {reason}",
                                network_s, plant)
        own = (kp, ti)
        last, self._last = self._last, own
        if self.merge_tolerance > 0 and last is not None and relative_change(last, own) <= self.merge_tolerance:
            kp, ti = math.sqrt(kp * last[0]), math.sqrt(ti * last[1])
        apply = self.apply_mode == "live" and (self.current is None or
                                               should_apply(self.current, (kp, ti), self.hysteresis))
        self.counts["published"] += 1
        self.counts["applied"] += int(apply)
        why = "applied" if apply else ("log only" if self.apply_mode != "live" else "within hysteresis")
        return WindowResult(int(stamps[0]), end, kp, ti, None, apply, apply_at, why, network_s, plant)
