"""The run-time tuner without ROS: samples in, checked windows through the network, decisions out.

When the controller's gains change (a swap applied at sample s), the samples before s are dropped once the
first sample from s on comes, and any older one that arrives after that is ignored (the topics are not
ordered among each other: the decisions do not depend on which came first). A window then never mixes
two controllers (the E2 windows it was trained on have one), and the next window
is the first 250 samples under the new gains.

With `merge_tolerance` > 0, an accepted window whose kp and Ti both agree with the previous accepted
window's own estimate within that relative tolerance publishes the geometric mean of the two (README:
the measured trade-off; off by default).

Trust (docs/trust.md): on models of the paper's twin each window's estimate is checked for consistency
(the twin at the plant the gains imply must explain the window), gets calibrated 95 % intervals, and its
gains are checked for phase margin and crossover on the identified plant before they may be applied. An
applied gain set is on probation: the first window under it must be consistent, without oscillation, and
must not contradict it beyond the intervals, or the last good gains are published again (a revert).
`judge` holds every check that needs no history (`yaw-retuner predict --checks` calls it); `evaluate` adds
the history (probation, merging, hysteresis).

The tuner node and the bag replay both run this class, fed with the same (stamp, steer | yaw rate)
halves in the same order, so a replay with the online model reproduces the online gains exactly.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from .core.rule import DEFAULT_SPEC
from .core.window import (CHECK_SETTINGS, SampleBuffer, SamplePairer, SpeedTrack, WindowChecks, check_estimate,
                          check_speed, check_window, relative_change, should_apply)

__all__ = ["WindowResult", "WindowTuner", "TunerSettings", "Verdict", "APPLY_MODES", "TUNER_SETTINGS", "MIN_HOP",
           "actuator_setting", "OFF_SETTINGS", "oscillation_share", "REVERT_KINDS", "judge_windows"]

APPLY_MODES = ("live", "log_only")
MIN_HOP = 10          # samples between windows: below it the network runs nearly every sample (0.2 s at 50 Hz)
# Besides hop, apply mode and the checks:
TUNER_SETTINGS = ("hysteresis", "bound_tolerance", "apply_delay", "merge_tolerance", "consistency_limit",
                  "refine_steps", "noise_std", "refined_gains", "max_interval", "friction_limit",
                  "margin_tolerance_deg", "crossover_tolerance", "oscillation_limit", "probation",
                  "car_refine_steps", "actuator_lag", "sensor_delay")
# The values that switch a trust check off: a session recorded before the check existed is replayed with them.
OFF_SETTINGS = {"consistency_limit": 0.0, "refined_gains": False, "max_interval": 0.0, "friction_limit": 0.0,
                "margin_tolerance_deg": 0.0, "oscillation_limit": 0.0, "probation": False, "car_refine_steps": 0}
# Refusals of a window under gains on probation that revert them (besides a contradiction of their interval).
REVERT_KINDS = ("consistency", "oscillation")
GRAVITY = 9.81


def actuator_setting(experiment: str | None, actuator_lag: float, sensor_delay: int) -> str | None:
    """A tuner's actuator setting, which names the interval calibration it uses: for a model of the real-car
    family "known" when the car's actuator lag and latency are both told (>= 0), else "estimated"; None for a
    model of the twin, which has no actuator."""
    if experiment != "e3":
        return None
    return "known" if actuator_lag >= 0 and sensor_delay >= 0 else "estimated"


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
    # The window is refused when the model's family at the refined Θ̂ (the twin for E2 models, the car for E3)
    # leaves more than this many σ of rms residual (0: no check). 1.25 from benchmarks/consistency.py: ≤ 2 %
    # false refusals (E2 windows; E3 windows 0.0-1.4 %, benchmarks/e3_accuracy.py).
    consistency_limit: float = 1.25
    refine_steps: int = 1           # Gauss-Newton steps of the output error from the Θ̂ of the gains
    noise_std: float = 0.0          # σ of the yaw-rate sensor [rad/s]; 0: the model's training σ
    # Publish R(Θ̂) of the refined estimate instead of the network's gains (models of the twin, with the check
    # on). Off by default: better on E2's windows (kp 0.20 % / Ti 0.25 % rms against 0.62 % / 0.79 %,
    # benchmarks/consistency.py) but worse on the demo's plausible drive (153 of 288 windows of constant plant
    # within 2 % over 32 seeds, against 218 for the network: benchmarks/demo_seeds.py).
    refined_gains: bool = False
    # Refuse a window whose 95 % interval on kp or Ti is wider than this (relative half-width; 0: no check).
    # 0.05 from benchmarks/trust.py: the widest of 2,000 fresh E2 windows is 3.1 %.
    max_interval: float = 0.05
    # Refuse a window whose fitted yaw rate needs vx·|r| above this share of μ̂ g (0: no check). Off for models
    # of the twin: its linear tyres let E2's family reach 4.8 μg, so no share tells it from a car past its grip
    # (there the consistency check refuses 99.7 %: docs/trust.md). Models trained on plausible driving: 0.9.
    friction_limit: float = 0.0
    # Before apply: the gains' phase margin on the identified plant within the spec's ± this [deg] (0: no
    # check), and their crossover within this relative tolerance of the rule's.
    margin_tolerance_deg: float = 3.0
    crossover_tolerance: float = 0.10
    # Refuse (and, on probation, revert) a window whose steer has more than this share of its power above
    # half the crossover (0: no check): an oscillating loop. Fresh E2 windows reach 0.67 at most.
    oscillation_limit: float = 0.8
    probation: bool = True          # the first window under applied gains may revert them
    # Models of the real-car family (E3): Levenberg-Marquardt steps of the extended gray-box's output error
    # from the network's plant estimate, and the gains R(Θ̃) of the refined estimate (0: the network's gains).
    # benchmarks/e3_accuracy.py (linear / Pacejka tyres): the network kp 3.6 / 3.7 %, ki 9.9 / 9.7 % rms;
    # refined 2.4 / 2.6 %, 6.0 / 6.0 %; with the car's actuator lag and latency known 0.52 / 0.91 %, 0.50 / 1.07 %.
    car_refine_steps: int = 2
    actuator_lag: float = -1.0      # the car's actuator lag [s], measured on the bench (-1: unknown, estimated)
    sensor_delay: int = -1          # its yaw-rate latency [samples] (-1: unknown, the network's estimate)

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
        if not 0 <= int(self.car_refine_steps) <= 10:
            raise ValueError(f"car_refine_steps must lie in [0, 10], got {self.car_refine_steps!r}")
        if not (math.isfinite(self.actuator_lag) and (self.actuator_lag == -1.0 or 0 <= self.actuator_lag <= 0.1)):
            raise ValueError(f"actuator_lag must be -1 (unknown) or lie in [0, 0.1] s, got {self.actuator_lag!r}")
        if int(self.sensor_delay) != self.sensor_delay or not -1 <= int(self.sensor_delay) <= 10:
            raise ValueError(f"sensor_delay must be -1 (unknown) or an integer in [0, 10], got {self.sensor_delay!r}")
        for name, hi in (("max_interval", 1.0), ("friction_limit", 10.0), ("margin_tolerance_deg", 90.0),
                         ("crossover_tolerance", 1.0), ("oscillation_limit", 1.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"{name} must lie in [0, {hi:g}], got {v!r}")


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
    plant: dict | None = None  # the model's estimate of the plant (mu, mass_delta, …, intervals) where it makes one
    kind: str | None = None    # which check refused it: window, speed, bounds, consistency, interval, friction,
    #                            margin, oscillation
    reverted: bool = False     # kp, Ti are the last good gains, published again: the gains on probation failed


@dataclass(frozen=True)
class Verdict:
    """What `judge` says of one window, without history."""

    kp: float                  # the network's gains (NaN if it did not run), or R(Θ̂) with refined_gains
    ti: float
    reason: str | None
    kind: str | None
    plant: dict | None
    network_s: float
    speed: float | None = None   # the window's mean measured speed (models over speeds, once checked)


def oscillation_share(u: np.ndarray, crossover_hz: float, ts_s: float) -> float:
    """Share of the steer's power (mean removed) at or above half the crossover frequency."""
    u = np.asarray(u, float)
    power = np.abs(np.fft.rfft(u - u.mean())) ** 2
    total = power.sum()
    if not total > 0:
        return 0.0
    f = np.fft.rfftfreq(len(u), ts_s)
    return float(power[f >= 0.5 * crossover_hz].sum() / total)


class WindowTuner:
    def __init__(self, predictor, checks: WindowChecks, hop: int = TunerSettings.hop,
                 apply_mode: str = TunerSettings.apply_mode, hysteresis: float = TunerSettings.hysteresis,
                 bound_tolerance: float = TunerSettings.bound_tolerance, apply_delay: int = TunerSettings.apply_delay,
                 merge_tolerance: float = TunerSettings.merge_tolerance,
                 consistency_limit: float = TunerSettings.consistency_limit,
                 refine_steps: int = TunerSettings.refine_steps, noise_std: float = TunerSettings.noise_std,
                 refined_gains: bool = TunerSettings.refined_gains, *, intervals=None,
                 max_interval: float = TunerSettings.max_interval,
                 friction_limit: float = TunerSettings.friction_limit,
                 margin_tolerance_deg: float = TunerSettings.margin_tolerance_deg,
                 crossover_tolerance: float = TunerSettings.crossover_tolerance,
                 oscillation_limit: float = TunerSettings.oscillation_limit,
                 probation: bool = TunerSettings.probation, car_refine_steps: int = TunerSettings.car_refine_steps,
                 actuator_lag: float = TunerSettings.actuator_lag,
                 sensor_delay: int = TunerSettings.sensor_delay) -> None:
        TunerSettings(hop, apply_mode, hysteresis, bound_tolerance, apply_delay, merge_tolerance,   # checks them
                      consistency_limit, refine_steps, noise_std, bool(refined_gains), max_interval, friction_limit,
                      margin_tolerance_deg, crossover_tolerance, oscillation_limit, bool(probation), car_refine_steps,
                      actuator_lag, sensor_delay)
        if checks.window != predictor.window:
            raise ValueError(f"window {checks.window} differs from the model's {predictor.window}")
        self.predictor, self.checks = predictor, checks
        self.hop, self.apply_mode, self.hysteresis = int(hop), apply_mode, float(hysteresis)
        self.bound_tolerance, self.apply_delay = float(bound_tolerance), int(apply_delay)
        self.merge_tolerance = float(merge_tolerance)
        self.consistency_limit, self.refine_steps = float(consistency_limit), int(refine_steps)
        self.noise_std, self.refined_gains = float(noise_std), bool(refined_gains)
        self.max_interval, self.friction_limit = float(max_interval), float(friction_limit)
        self.margin_tolerance_deg, self.crossover_tolerance = float(margin_tolerance_deg), float(crossover_tolerance)
        self.oscillation_limit, self.probation = float(oscillation_limit), bool(probation)
        self.car_refine_steps, self.actuator_lag = int(car_refine_steps), float(actuator_lag)
        self.sensor_delay = int(sensor_delay)
        self.intervals = intervals                            # an IntervalCalibration of this model, or None
        rule = predictor.spec.get("rule") if isinstance(getattr(predictor, "spec", None), dict) else None
        self.rule_crossover_hz = float((rule or {}).get("crossover_hz", DEFAULT_SPEC.crossover_hz))
        self.rule_margin_deg = float((rule or {}).get("phase_margin_deg", DEFAULT_SPEC.phase_margin_deg))
        # The consistency check simulates the paper's twin: it applies to models of that family (E2).
        self.checks_consistency = getattr(predictor, "experiment", None) == "e2"
        self._inverse = None
        if self.checks_consistency:              # built here: its imports take ~2 s, not to be paid mid-run
            from .identification.consistency import twin_inverse
            vehicle = predictor.spec["vehicle"]
            self._inverse = twin_inverse(float(vehicle["speed_mps"]), float(vehicle["ts_s"]))
        # Models of the real-car family estimate μ, ΔM, τ, d: the refinement fits the car from there.
        self._car_spec = None
        if getattr(predictor, "experiment", None) == "e3" and getattr(predictor, "takes_speed", False):
            from .core.experiments import spec_from_dict
            self._car_spec = spec_from_dict(predictor.spec)
        self._last: tuple[float, float] | None = None         # the previous window's own estimate
        self.pairer, self.buffer = SamplePairer(), SampleBuffer(checks.window)
        self.speeds = SpeedTrack(keep=2 * checks.window)
        self.takes_speed = bool(getattr(predictor, "takes_speed", False))
        self.speed_range = predictor.label_bounds.get("speed") if self.takes_speed else None
        self.trained_speed = getattr(predictor, "trained_speed", None)
        self.current: tuple[float, float] | None = None       # gains in force in the controller
        self.good: tuple[float, float] | None = None          # the last gains that passed probation (or the first)
        # Every change of the gains in force, by the stamp it took effect: since, gains, widths, open (on probation,
        # undecided). A window is judged against the change in force at its start, whatever came since (the
        # controller's answer to a revert may arrive before the samples of the window that caused it).
        self._changes: list[dict] = []
        self._widths: dict[tuple[float, float], tuple[float, float]] = {}   # published gains → their intervals
        self._speeds: dict[tuple[float, float], float | None] = {}         # published gains → their window's speed
        self._judged_speed: float | None = None
        self._recent: deque = deque(maxlen=4)                 # (start, end, Verdict) of the last windows judged
        self._swap_ns: int | None = None                      # stamp of the last swap: older samples are not used
        self._pending_swaps: list[int] = []                   # swaps announced, no sample under them yet
        self.counts = {"windows": 0, "rejected": 0, "published": 0, "applied": 0, "reverted": 0}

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
            self._changes, self._recent = [], deque(maxlen=4)   # stamps of the old time base: no probation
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

    def controller_changed(self, stamp_ns: int, gains: tuple[float, float]) -> WindowResult | None:
        """The gains in force changed from sample `stamp_ns` on (a /controller/gains message). Returns a revert
        when a window under the new gains was judged before this message came (topics are not ordered among
        each other) and fails their probation."""
        gains = (float(gains[0]), float(gains[1]))
        changed = self.current is not None and gains != self.current
        if self.good is None:
            self.good = gains                            # the gains the loop started with: the first good ones
        self.current = gains
        if changed:
            # Any new gain set is on probation (the tuner's, an operator's, anyone's), unless it is the last
            # good one coming back (a revert landing).
            change = {"since": int(stamp_ns), "gains": gains, "widths": self._widths.get(gains, (0.0, 0.0)),
                      "speed": self._speeds.get(gains), "open": gains != self.good}
            self._changes = sorted(self._changes + [change], key=lambda c: c["since"])[-8:]
            # Dropped when the first sample under the new gains comes: a swap's message may overtake the last
            # samples under the old gains (the topics are not ordered among each other), and those may still
            # complete a window that ends before the swap.
            self._pending_swaps = sorted(self._pending_swaps + [int(stamp_ns)])
            last = self.buffer.last_stamp
            while self._pending_swaps and last is not None and last >= self._pending_swaps[0]:
                self._swap_ns = self._pending_swaps.pop(0)
                self.buffer.drop_before(self._swap_ns)
            if change["open"]:
                for start, end, v in self._recent:
                    if self._change_at(start) is change:
                        return self._on_probation(start, end, v)
        return None

    @property
    def trial(self) -> dict | None:
        """The latest change of the gains, if it is still on probation."""
        return self._changes[-1] if self._changes and self._changes[-1]["open"] else None

    def _change_at(self, stamp: int) -> dict | None:
        at = None
        for c in self._changes:
            if c["since"] <= stamp:
                at = c
        return at

    def _on_probation(self, start: int, end: int, v: Verdict) -> WindowResult | None:
        """The revert, if the window [start, end] is under gains on probation and fails them."""
        change = self._change_at(start)
        if not (self.probation and self.apply_mode == "live" and change is not None and change["open"]
                and self.good is not None):
            return None
        bad = change["gains"]
        cause = self._probation(v, change)
        if cause is None:
            return None
        self._last = None
        self.counts["reverted"] += 1
        self.counts["published"] += 1
        self.counts["applied"] += 1
        apply_at = end + self.apply_delay * round(self.checks.ts_s * 1e9)
        return WindowResult(start, end, self.good[0], self.good[1], None, True, apply_at,
                            f"reverted kp {bad[0]:.4g}, Ti {bad[1]:.4g} to the last good gains: {cause}",
                            v.network_s, v.plant, v.kind, True)

    def _consistency(self, u: np.ndarray, y: np.ndarray, kp: float, ti: float) -> tuple[dict, str | None, str | None]:
        """The plant estimate (μ̂, ΔM̂, residual/σ, intervals, margins) and the kind and reason to refuse, if any."""
        from .core.analysis import twin_loop_margin
        from .identification.consistency import check_consistency
        sigma = self.noise_std or float(self.predictor.spec["noise_std"])
        inv = self._inverse
        c = check_consistency(u, y, kp, ti, sigma, inv, self.refine_steps)
        plant = {"mu": c.mu, "mass_delta": c.mass_delta, "residual_ratio": c.ratio, "kp_network": kp,
                 "ti_network": ti}
        if c.ratio > self.consistency_limit:
            return plant, "consistency", (
                f"the twin at mu {c.mu:.3g}, mass_delta {c.mass_delta:.0f} kg leaves {c.ratio:.2f} sigma "
                f"of residual (limit {self.consistency_limit:g}): not a plant of the model's family")
        if self.refined_gains:
            from .core.rule import tune
            g = tune(c.mu, c.mass_delta, inv.params)
            kp, ti = float(g.kp), float(g.ti)
            plant.update(kp_refined=kp, ti_refined=ti)
        if self.intervals is not None:
            s_kp, s_ti = c.log_gain_std(inv)
            reason = self._intervals(plant, kp, ti, s_kp, s_ti, math.sqrt(max(c.cov[0, 0], 0.0)),
                                     math.sqrt(max(c.cov[1, 1], 0.0)))
            if reason is not None:
                return plant, "interval", reason
        lateral = float(np.max(np.abs(c.fitted))) * inv.params.speed_mps / (max(c.mu, 1e-6) * GRAVITY)
        plant["lateral_fraction"] = lateral
        if self.friction_limit > 0 and lateral > self.friction_limit:
            return plant, "friction", (f"vx|r| reaches {lateral:.2f} of mu g (limit {self.friction_limit:g}): past "
                                       "the tyres' linear range")
        if self.margin_tolerance_deg > 0:
            pm, fc = twin_loop_margin(kp, ti, *inv.matrices(c.mu, c.mass_delta), inv.params.ts_s)
            plant.update(phase_margin_deg=pm, crossover_hz=fc)
            if not (abs(pm - self.rule_margin_deg) <= self.margin_tolerance_deg
                    and abs(fc / self.rule_crossover_hz - 1) <= self.crossover_tolerance):
                return plant, "margin", (
                    f"on the identified plant the gains give {pm:.1f} deg at {fc:.2f} Hz, the spec "
                    f"{self.rule_margin_deg:g} +- {self.margin_tolerance_deg:g} deg at {self.rule_crossover_hz:g} Hz "
                    f"+- {100 * self.crossover_tolerance:g} %")
        return plant, None, None

    def _refine_car(self, u, y, speed: float, kp: float, ti: float,
                    plant: dict) -> tuple[float, float, dict, str | None, str | None]:
        """The network's plant estimate refined on the window (the extended gray-box's output error, the car's
        known actuator lag and latency where set), and R of the refined car: (kp, Ti, plant, kind and reason
        to refuse). The refined car's residual is the family's consistency check: above `consistency_limit` σ
        the window is refused (1.25: 0.0-1.4 % of in-family E3 windows, docs/trust.md). The gains' and the
        plant's intervals come from the refinement's covariance and a calibration made for the same actuator
        setting (`actuator_mode`)."""
        from .core.car import SENSOR_DELAYS
        from .identification.graybox import car_refine
        from .identification.information import rule_with_gradient
        spec = self._car_spec
        delay = self.sensor_delay
        if delay < 0:
            delay = int(np.clip(round(plant["sensor_delay"]), 0, max(SENSOR_DELAYS)))
        lag = self.actuator_lag if self.actuator_lag >= 0 else None
        f = car_refine(u, y, speed, delay, (plant["mu"], plant["mass_delta"], plant["actuator_lag"]), lag=lag,
                       iterations=self.car_refine_steps, params=spec.vehicle)
        g_kp, g_ti, feasible, grad = rule_with_gradient(f.mu, f.mass_delta, speed, f.actuator_lag, delay,
                                                        spec.vehicle, spec.rule)
        sigma = self.noise_std or float(spec.noise_std)
        # the refined estimate's deviations: Θ's covariance through the rule's gradient (log Ti = log kp − log ki)
        g = np.vstack([grad[0, 0], grad[0, 0] - grad[0, 1]])
        s_kp, s_ti = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, f.cov, g), 0.0))
        plant = {**plant, "mu": f.mu, "mass_delta": f.mass_delta, "actuator_lag": f.actuator_lag,
                 "sensor_delay": float(delay), "residual_ratio": f.rms_residual / sigma, "kp_network": kp,
                 "ti_network": ti, "log_kp_std": float(s_kp), "log_ti_std": float(s_ti),
                 "mu_std": math.sqrt(max(f.cov[0, 0], 0.0)), "mass_delta_std": math.sqrt(max(f.cov[1, 1], 0.0))}
        ratio = plant["residual_ratio"]
        if self.consistency_limit > 0 and ratio > self.consistency_limit:
            return kp, ti, plant, "consistency", (
                f"the car at mu {f.mu:.3g}, mass_delta {f.mass_delta:.0f} kg, lag {1e3 * f.actuator_lag:.1f} ms, "
                f"latency {delay} leaves {ratio:.2f} sigma of residual (limit {self.consistency_limit:g}): not a "
                "car of the model's family")
        if not feasible[0]:
            return kp, ti, plant, "bounds", (f"the rule has no gains for the refined car (mu {f.mu:.3g}, lag "
                                             f"{f.actuator_lag:.3g} s)")
        kp, ti = float(g_kp[0]), float(g_ti[0])
        reason = check_estimate(kp, ti, self.predictor.label_bounds, self.bound_tolerance)
        if reason is not None:
            return kp, ti, plant, "bounds", reason
        if self.intervals is not None and self.intervals.actuator == self.actuator_mode:
            reason = self._intervals(plant, kp, ti, s_kp, s_ti, plant["mu_std"], plant["mass_delta_std"])
            if reason is not None:
                return kp, ti, plant, "interval", reason
        return kp, ti, plant, None, None

    @property
    def actuator_mode(self) -> str:
        """'known' when the car's actuator lag and latency are both set, else 'estimated'."""
        return actuator_setting("e3", self.actuator_lag, self.sensor_delay)

    def _intervals(self, plant: dict, kp: float, ti: float, s_kp: float, s_ti: float, s_mu: float,
                   s_dm: float) -> str | None:
        """The calibrated 95 % intervals of the gains and the plant, into `plant`; why to refuse, if too wide."""
        kp_lo, kp_hi, w_kp = self.intervals.gain_interval("kp", kp, s_kp)
        ti_lo, ti_hi, w_ti = self.intervals.gain_interval("ti", ti, s_ti)
        mu_lo, mu_hi = self.intervals.plant_interval("mu", plant["mu"], s_mu)
        dm_lo, dm_hi = self.intervals.plant_interval("mass_delta", plant["mass_delta"], s_dm)
        plant.update(kp_low=kp_lo, kp_high=kp_hi, ti_low=ti_lo, ti_high=ti_hi, kp_halfwidth=w_kp,
                     ti_halfwidth=w_ti, mu_low=max(mu_lo, 0.0), mu_high=mu_hi,
                     mass_delta_low=max(dm_lo, 0.0), mass_delta_high=dm_hi)     # neither is ever < 0
        if self.max_interval > 0 and max(w_kp, w_ti) > self.max_interval:
            return (f"the 95 % interval is +-{100 * w_kp:.1f} % on kp, +-{100 * w_ti:.1f} % on Ti (limit "
                    f"{100 * self.max_interval:g} %): the window says too little")
        return None

    def judge(self, stamps: np.ndarray, u: np.ndarray, y: np.ndarray, speeds: np.ndarray | None = None) -> Verdict:
        """Every check of one window that needs no history, in order; `speeds` per sample (NaN: not measured),
        else the speeds this tuner received."""
        self._judged_speed = None
        v = self._judge(stamps, u, y, speeds)
        return v if self._judged_speed is None else replace(v, speed=self._judged_speed)

    def _judge(self, stamps: np.ndarray, u: np.ndarray, y: np.ndarray, speeds: np.ndarray | None) -> Verdict:
        network_s = 0.0
        if self.oscillation_limit > 0 and np.all(np.isfinite(u)) and len(u) == self.checks.window:
            share = oscillation_share(u, self.rule_crossover_hz, self.checks.ts_s)
            if share > self.oscillation_limit:
                return Verdict(math.nan, math.nan, f"{100 * share:.0f} % of the steer's power lies above "
                               f"{0.5 * self.rule_crossover_hz:g} Hz (limit {100 * self.oscillation_limit:g} %): "
                               "the loop oscillates", "oscillation", None, network_s)
        reason = check_window(stamps, u, y, self.checks)
        if reason is not None:
            return Verdict(math.nan, math.nan, reason, "window", None, network_s)
        measured = self.speeds.at(stamps) if speeds is None else np.asarray(speeds, float)
        speed = None
        if self.takes_speed:
            speed, reason = check_speed(measured, self.checks,
                                        None if self.speed_range is None else tuple(self.speed_range),
                                        self.bound_tolerance)
        elif self.trained_speed is not None and not np.all(np.isnan(measured)):
            _, reason = check_speed(measured, self.checks, (self.trained_speed, self.trained_speed),
                                    self.bound_tolerance)       # a speed is measured: it must be the model's
        if reason is not None:
            return Verdict(math.nan, math.nan, reason, "speed", None, network_s)
        self._judged_speed = speed
        plant = None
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
        if reason is not None:
            return Verdict(kp, ti, reason, "bounds", plant, network_s)
        if self.checks_consistency and self.consistency_limit > 0:
            plant, kind, reason = self._consistency(u, y, kp, ti)
            if reason is None and self.refined_gains:
                kp, ti = plant["kp_refined"], plant["ti_refined"]
            return Verdict(kp, ti, reason, kind, plant, network_s)
        if self._car_spec is not None and self.car_refine_steps > 0 and plant and "actuator_lag" in plant:
            kp, ti, plant, kind, reason = self._refine_car(u, y, speed, kp, ti, plant)
            if reason is not None:
                return Verdict(kp, ti, reason, kind, plant, network_s)
        if plant and "mu" in plant and self.friction_limit > 0 and speed is not None:
            lateral = float(np.max(np.abs(y))) * speed / (max(plant["mu"], 1e-6) * GRAVITY)
            plant["lateral_fraction"] = lateral
            if lateral > self.friction_limit:
                return Verdict(kp, ti, f"vx|r| reaches {lateral:.2f} of the estimated mu g (limit "
                               f"{self.friction_limit:g}): past the tyres' linear range", "friction", plant, network_s)
        return Verdict(kp, ti, None, None, plant, network_s)

    def _probation(self, v: Verdict, trial: dict) -> str | None:
        """For a window under gains on probation: why to revert them, or None (then they pass, or, where the
        window said nothing about them, stay on probation). Closes the probation unless the window said nothing."""
        if v.reason is not None and v.kind not in REVERT_KINDS:
            return None                                  # the window says nothing (excitation, gaps, …): wait
        trial["open"] = False
        if v.kind in REVERT_KINDS:
            return v.reason
        widths = (v.plant or {}).get("kp_halfwidth"), (v.plant or {}).get("ti_halfwidth")
        at = trial.get("speed")
        if at and v.speed and abs(v.speed / at - 1.0) > self.checks.max_speed_change:
            return None          # estimated at another speed: the window cannot contradict them (nor confirm)
        if widths[0] is not None:
            for name, new, old, w_new, w_old in (("kp", v.kp, trial["gains"][0], widths[0], trial["widths"][0]),
                                                 ("Ti", v.ti, trial["gains"][1], widths[1], trial["widths"][1])):
                if abs(math.log(new / old)) > w_new + w_old:
                    return (f"the window under them estimates {name} {new:.4g}, outside the interval of the "
                            f"applied {old:.4g} (+-{100 * (w_new + w_old):.1f} % together)")
        self.good = trial["gains"]
        return None

    def evaluate(self, stamps: np.ndarray, u: np.ndarray, y: np.ndarray) -> WindowResult:
        self.counts["windows"] += 1
        v = self.judge(stamps, u, y)
        kp, ti, reason, plant = v.kp, v.ti, v.reason, v.plant
        start, end = int(stamps[0]), int(stamps[-1])
        apply_at = end + self.apply_delay * round(self.checks.ts_s * 1e9)
        self._recent.append((start, end, v))
        revert = self._on_probation(start, end, v)
        if revert is not None:
            return revert
        if reason is not None:
            self._last = None
            self.counts["rejected"] += 1
            return WindowResult(int(stamps[0]), end, kp, ti, reason, False, apply_at, f"rejected: {reason}",
                                v.network_s, plant, v.kind)
        own = (kp, ti)
        last, self._last = self._last, own
        if self.merge_tolerance > 0 and last is not None and relative_change(last, own) <= self.merge_tolerance:
            kp, ti = math.sqrt(kp * last[0]), math.sqrt(ti * last[1])
        apply = self.apply_mode == "live" and (self.current is None or
                                               should_apply(self.current, (kp, ti), self.hysteresis))
        if apply and plant and "kp_halfwidth" in plant:
            self._widths = {(kp, ti): (plant["kp_halfwidth"], plant["ti_halfwidth"])}
        if apply:
            self._speeds = {(kp, ti): v.speed}
        self.counts["published"] += 1
        self.counts["applied"] += int(apply)
        why = "applied" if apply else ("log only" if self.apply_mode != "live" else "within hysteresis")
        return WindowResult(int(stamps[0]), end, kp, ti, None, apply, apply_at, why, v.network_s, plant)


PLANT_KEYS = ("mu", "mass_delta", "log_kp_std", "log_ti_std", "mu_std", "mass_delta_std", "residual_ratio",
              "kp_low", "kp_high", "ti_low", "ti_high", "mu_low", "mu_high", "mass_delta_low", "mass_delta_high",
              "kp_halfwidth", "ti_halfwidth")


def judge_windows(predictor, u: np.ndarray, y: np.ndarray, speed: np.ndarray, actuator_lag=None, sensor_delay=None,
                  car_refine_steps: int = TunerSettings.car_refine_steps, intervals=None) -> dict[str, np.ndarray]:
    """The tuner's gains for windows (M, N) of a model of the real-car family, each judged alone by `judge`
    with the signal checks off (every window is estimated; the trust checks stay on), at each window's speed
    (M,); `actuator_lag`, `sensor_delay` (M,) tell it each car's actuator (None: estimated); `intervals` an
    IntervalCalibration. Returns kp, ti (NaN where refused), kind (str, '' where accepted), the seconds per
    window (network included) and the plant estimate's PLANT_KEYS (NaN where not computed)."""
    m, n = np.shape(u)
    ts = float(predictor.spec["vehicle"]["ts_s"])
    checks = WindowChecks(window=n, ts_s=ts, min_steer_rms_rad=0.0, min_steer_frequency_hz=0.0,
                          max_saturated_fraction=1.0)
    tuner = WindowTuner(predictor, checks, oscillation_limit=0.0, car_refine_steps=car_refine_steps,
                        intervals=intervals)
    stamps = np.arange(n, dtype=np.int64) * round(ts * 1e9)
    out = {"kp": np.full(m, np.nan), "ti": np.full(m, np.nan), "kind": np.full(m, "", dtype=object),
           "seconds": np.zeros(m), **{k: np.full(m, np.nan) for k in PLANT_KEYS}}
    for i in range(m):
        if actuator_lag is not None:
            tuner.actuator_lag = float(actuator_lag[i])
        if sensor_delay is not None:
            tuner.sensor_delay = int(sensor_delay[i])
        t0 = time.perf_counter()
        v = tuner.judge(stamps, u[i], y[i], np.full(n, float(speed[i])))
        out["seconds"][i] = time.perf_counter() - t0
        if v.reason is None:
            out["kp"][i], out["ti"][i] = v.kp, v.ti
        else:
            out["kind"][i] = v.kind or "refused"
        for k in PLANT_KEYS:
            if v.plant and k in v.plant:
                out[k][i] = v.plant[k]
    return out
