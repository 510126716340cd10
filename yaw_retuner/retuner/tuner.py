"""The run-time tuner without ROS: samples in, checked windows through the network, decisions out.

One window's way (`WindowTuner`): the `SampleStream` pairs the halves and cuts a window every `hop` samples;
`judge` runs every check that needs no history, in one line: the steer's oscillation, the window's signals,
its measured speed, the network, the labels' bounds, then the model's plant family (`families`: refinement,
consistency, intervals, margins, tyre range); `evaluate` adds the history: `Probation` of gains newly in force,
merging and hysteresis. `yaw-retuner predict --checks` calls `judge`; the tuner node and the bag replay call
`add` and `controller_changed` with the same halves in the same order, so a replay with the online model
reproduces the online gains exactly.

In steady driving `evaluate` hands `judge` what the last accepted window left (`families.WarmStart`): a model
of the real-car family then decides the window warm where it can (`CarFamily.judge_warm`: one Gauss-Newton step
from the last full decision's car, R's gains to first order, every check), else in full.

With `merge_tolerance` > 0, an accepted window whose kp and Ti both agree with the previous accepted window's
own estimate within that relative tolerance publishes the geometric mean of the two (off by default).
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from ..core.vehicle_file import vehicle_of
from ..core.window import check_estimate, check_speed, check_window, relative_change, should_apply
from .actuator import ActuatorLearner
from .families import Actuator, CarFamily, actuator_setting, family_for, rule_targets
from .probation import ForeignChanges, Probation
from .settings import SETTINGS_TABLE, TunerSettings
from .stream import SampleStream

__all__ = ["WindowResult", "WindowTuner", "Verdict", "oscillation_share", "judge_windows", "PLANT_KEYS",
           "window_speed", "offline_tuner", "network_estimate", "source_reason"]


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

    kp: float                  # the network's gains (NaN if it did not run), or those of the refined plant
    ti: float
    reason: str | None
    kind: str | None
    plant: dict | None
    network_s: float
    speed: float | None = None   # the window's mean measured speed (models over speeds, once checked)
    warm: object = None          # accepted on the real-car family: the `WarmStart` the next window may decide from


def oscillation_share(u: np.ndarray, crossover_hz: float, ts_s: float) -> float:
    """Share of the steer's power (mean removed) at or above half the crossover frequency."""
    u = np.asarray(u, float)
    power = np.abs(np.fft.rfft(u - u.mean())) ** 2
    total = power.sum()
    if not total > 0:
        return 0.0
    return float(power[_first_bin(len(u), ts_s, 0.5 * crossover_hz):].sum() / total)


@functools.lru_cache(maxsize=16)
def _first_bin(n: int, ts_s: float, hz: float) -> int:
    """The first bin of an n-point real FFT at or above `hz` (the bins' frequencies increase)."""
    return int(np.searchsorted(np.fft.rfftfreq(n, ts_s), hz, side="left"))


def window_speed(predictor, measured: np.ndarray, checks, tolerance: float) -> tuple[float | None, str | None]:
    """The window's speed for a model over speeds (mean, checked against its trained range); for a model of one
    speed, a refusal if the window was driven at another."""
    if getattr(predictor, "takes_speed", False):
        trained = predictor.label_bounds.get("speed")
        return check_speed(measured, checks, None if trained is None else tuple(trained), tolerance)
    speed = getattr(predictor, "trained_speed", None)
    if speed is not None and not np.all(np.isnan(measured)):
        return None, check_speed(measured, checks, (speed, speed), tolerance)[1]
    return None, None


def network_estimate(predictor, u: np.ndarray, y: np.ndarray, speed: float | None,
                     start_only: bool = False) -> tuple[float, float, dict | None, float]:
    """The network's gains of one window, its plant estimate (models over speeds) and the seconds it took.
    `start_only`: the estimate only starts the refinement, one pass suffices (no mirror image's average: the
    refined gains moved by < 0.01 % rms on 600 windows, the network's own kp from 4.7 to 4.9 %)."""
    t0 = time.perf_counter()
    plant = None
    if getattr(predictor, "takes_speed", False):
        est = predictor.predict_plant(u, y, speed=speed, mirror=not start_only)
        kp_a, ti_a = est.pop("kp"), est.pop("ti")
        plant = {k: float(v[0]) for k, v in est.items()} or None
    else:
        kp_a, ti_a = predictor.predict(u, y)
    return float(kp_a[0]), float(ti_a[0]), plant, time.perf_counter() - t0


def source_reason(foreign: ForeignChanges, conflicts, start: int, end: int) -> str | None:
    """Why the window [start, end] is not one source's: foreign gain changes in it, or samples that came twice
    with different values."""
    twice = sum(start <= t <= end for t in conflicts)
    return foreign.reason(start, end) or (f"{twice} of the window's samples came twice with different values: a "
                                          "second source on /yaw_rate or /steer" if twice else None)


def _refused(reason: str, kind: str, kp: float = math.nan, ti: float = math.nan, plant=None, network_s=0.0,
             speed=None) -> Verdict:
    return Verdict(kp, ti, reason, kind, plant, network_s, speed)


class WindowTuner:
    def __init__(self, predictor, settings: TunerSettings | None = None, intervals=None) -> None:
        self.predictor = predictor
        self.settings = settings or TunerSettings()
        self.checks = self.settings.checks(predictor.window, predictor.ts_s)
        self.vehicle = vehicle_of(self.settings.vehicle)      # VehicleFileError (a ValueError) if unusable
        self.family = family_for(predictor, intervals,        # intervals: a calibration, several, or None
                                 None if self.settings.vehicle == "" else self.vehicle)
        self.rule_margin_deg, self.rule_crossover_hz = rule_targets(predictor)
        self.stream, self.probation = SampleStream(predictor.window), Probation()
        self._last: tuple[float, float] | None = None         # the previous window's own estimate
        self._warm = None                                     # what the previous window leaves a warm decision
        f = self.family                                       # the car's actuator, learned over windows
        self.learner = ActuatorLearner(f.spec.vehicle, self.settings.noise_std or f.spec.noise_std,
                                       described=f.described) if isinstance(f, CarFamily) else None
        self.counts = {"windows": 0, "rejected": 0, "published": 0, "applied": 0, "reverted": 0, "warm": 0}
        self.foreign = ForeignChanges()

    @property
    def car(self):
        """The car the tuner tunes (`VehicleParams`): the family's (its vehicle, or its model's own), else the
        vehicle setting's."""
        return self.family.spec.vehicle if isinstance(self.family, CarFamily) else self.vehicle.params

    def update(self, **changed) -> None:
        """New values of some settings (validated as a whole: ValueError leaves the old ones)."""
        fixed = [k for k, v in changed.items() if k in SETTINGS_TABLE and SETTINGS_TABLE[k][2].read_only
                 and v != getattr(self.settings, k)]
        if fixed:
            raise ValueError(f"{', '.join(fixed)}: fixed at start-up")
        settings = replace(self.settings, **changed)
        self.settings, self.checks = settings, settings.checks(self.predictor.window, self.predictor.ts_s)
        self._warm = None                                     # the next window is decided in full

    @property
    def actuator(self) -> Actuator:
        """The actuator lag and latency the refinement uses: told, learned, or (None) estimated per window."""
        return self.learner.actuator(self.settings) if self.learner else Actuator.told(self.settings)

    @property
    def good(self):
        return self.probation.good

    @property
    def trial(self):
        return self.probation.trial

    def add(self, stamp_ns: int, name: str, value: float) -> WindowResult | None:
        """Half a sample ("u" steer or "y" yaw rate), or the measured speed ("v"); a WindowResult when it
        completes a due window."""
        restarted, window = self.stream.add(stamp_ns, name, value, self.settings.hop)
        if restarted:                                    # a new drive: stamps of the old time base, no probation
            self._last = self._warm = None
            self.probation.restart()
        return None if window is None else self.evaluate(*window)

    def controller_changed(self, stamp_ns: int, gains: tuple[float, float]) -> WindowResult | None:
        """The gains in force changed from sample `stamp_ns` on (a /controller/gains message). Returns a revert
        when a window under the new gains was judged before this message came (topics are not ordered among
        each other) and fails their probation.

        A change stamped more than a window before the newest sample is stale (or forged) and ignored. Changes
        this tuner did not cause that come faster than one per window are one oscillating source: no probation
        for them, no swap of the stream (the hop schedule stands), and the windows they overlap are refused."""
        window_ns = self.checks.window * round(self.checks.ts_s * 1e9)
        last = self.stream.buffer.last_stamp
        if last is not None and stamp_ns < last - window_ns:
            self.counts["stale_changes"] = self.counts.get("stale_changes", 0) + 1
            return None
        change = self.probation.changed(stamp_ns, (float(gains[0]), float(gains[1])))
        if change is None:
            return None
        if self.foreign.storm(change, self.probation.requested, window_ns):
            return None
        self.stream.swap(stamp_ns)
        for start, end, v in (self.probation.recent if change.open else ()):
            if self.probation.change_at(start) is change:
                return self._on_probation(start, end, v)
        return None

    def _on_probation(self, start: int, end: int, v: Verdict) -> WindowResult | None:
        """The revert, if the window [start, end] is under gains on probation and fails them."""
        p, change = self.probation, self.probation.change_at(start)
        if not (self.settings.probation and self.settings.apply_mode == "live" and change is not None
                and change.open and p.good is not None):
            return None
        cause = p.cause(v, change, self.checks.max_speed_change)
        if cause is None:
            return None
        self._last = self._warm = None
        for k in ("reverted", "published", "applied"):
            self.counts[k] += 1
        bad = change.gains
        return WindowResult(start, end, p.good[0], p.good[1], None, True, self._apply_at(end),
                            f"reverted kp {bad[0]:.4g}, Ti {bad[1]:.4g} to the last good gains: {cause}",
                            v.network_s, v.plant, v.kind, True)

    def _apply_at(self, end: int) -> int:
        return end + self.settings.apply_delay * round(self.checks.ts_s * 1e9)

    def judge(self, stamps: np.ndarray, u: np.ndarray, y: np.ndarray, speeds: np.ndarray | None = None,
              actuator: Actuator | None = None, warm=None) -> Verdict:
        """Every check of one window that needs no history, in order; `speeds` per sample (NaN: not measured),
        else the speeds this tuner received; `actuator` the car's (default: this tuner's). `warm`: the previous
        window's `WarmStart`, to decide from it in place of the network and the full refinement where it can
        (`CarFamily.judge_warm`)."""
        s, checks = self.settings, self.checks
        if s.oscillation_limit > 0 and np.all(np.isfinite(u)) and len(u) == checks.window:
            share = oscillation_share(u, self.rule_crossover_hz, checks.ts_s)
            if share > s.oscillation_limit:
                return _refused(f"{100 * share:.0f} % of the steer's power lies above {0.5 * self.rule_crossover_hz:g}"
                                f" Hz (limit {100 * s.oscillation_limit:g} %): the loop oscillates", "oscillation")
        reason = check_window(stamps, u, y, checks)
        if reason is not None:
            return _refused(reason, "window")
        measured = self.stream.speeds_at(stamps) if speeds is None else np.asarray(speeds, float)
        speed, reason = window_speed(self.predictor, measured, checks, s.bound_tolerance)
        if reason is not None:
            return _refused(reason, "speed")
        actuator = actuator or self.actuator
        if warm is not None:
            j = self.family.judge_warm(u, y, speed, warm, s, actuator)
            if j is not None:
                return Verdict(j.kp, j.ti, None, None, j.plant, 0.0, speed, j.warm)
        kp, ti, plant, network_s = network_estimate(self.predictor, u, y, speed, self.family.refines(s))
        reason = check_estimate(kp, ti, self.predictor.label_bounds, s.bound_tolerance)
        if reason is not None:
            return _refused(reason, "bounds", kp, ti, plant, network_s, speed)
        j = self.family.judge(u, y, speed, kp, ti, plant, s, actuator)
        return Verdict(j.kp, j.ti, j.reason, j.kind, j.plant, network_s, speed, j.warm)

    def evaluate(self, stamps: np.ndarray, u: np.ndarray, y: np.ndarray) -> WindowResult:
        self.counts["windows"] += 1
        start, end, s = int(stamps[0]), int(stamps[-1]), self.settings
        source = source_reason(self.foreign, self.stream.pairer.conflicts, start, end)
        # a warm decision only once the actuator's evidence is no longer wanted (it starts from the network's)
        warm = self._warm if self.learner is None or not self.learner.wants(s) else None
        v = _refused(source, "source") if source else self.judge(stamps, u, y, warm=warm)
        self._warm = v.warm if v.reason is None else None
        if v.plant and "warm" in v.plant:
            self.counts["warm"] += 1
        if self.learner is not None:             # after the window's own decision: it counts from the next one
            self.learner.learn_from(u, y, v.speed, v.plant, s, v.kind)
        self.probation.recent.append((start, end, v))
        trial = self.probation.change_at(start)
        trial = trial if trial is not None and trial.open else None
        revert = self._on_probation(start, end, v)
        if revert is not None:
            return revert
        superseded = trial is not None and not trial.open and trial.superseded
        if v.reason is not None:
            self._last = None
            self.counts["rejected"] += 1
            return WindowResult(start, end, v.kp, v.ti, v.reason, False, self._apply_at(end), f"rejected: {v.reason}",
                                v.network_s, v.plant, v.kind)
        kp, ti = own = (v.kp, v.ti)
        last, self._last = self._last, own
        if s.merge_tolerance > 0 and last is not None and relative_change(last, own) <= s.merge_tolerance:
            kp, ti = math.sqrt(kp * last[0]), math.sqrt(ti * last[1])
        current = self.probation.current
        apply = s.apply_mode == "live" and (current is None or should_apply(current, (kp, ti), s.hysteresis))
        if apply:
            widths = (v.plant["kp_halfwidth"], v.plant["ti_halfwidth"]) if v.plant and "kp_halfwidth" in v.plant \
                else None
            self.probation.published((kp, ti), widths, v.speed)
        self.counts["published"] += 1
        self.counts["applied"] += int(apply)
        why = "applied" if apply else ("log only" if s.apply_mode != "live" else "within hysteresis")
        if superseded and apply:
            why = f"applied in place of kp {trial.gains[0]:.4g}, Ti {trial.gains[1]:.4g} on probation: {superseded}"
        return WindowResult(start, end, kp, ti, None, apply, self._apply_at(end), why, v.network_s, v.plant)


PLANT_KEYS = ("mu", "mass_delta", "log_kp_std", "log_ti_std", "mu_std", "mass_delta_std", "residual_ratio", "pacejka",
              "kp_low", "kp_high", "ti_low", "ti_high", "mu_low", "mu_high", "mass_delta_low", "mass_delta_high",
              "kp_halfwidth", "ti_halfwidth")


def offline_tuner(predictor, model: str, intervals: str | None,
                  actuator: tuple[float, int] = (-1.0, -1)) -> WindowTuner:
    """The tuner's decision code with its default settings (log only), for judging windows offline; the model's
    interval calibration (`intervals`: a file, '' for the model's own next to it, 'none' for none) of the
    actuator setting; the car's actuator lag [s] and latency [samples] where known (-1: estimated).
    IntervalError for a calibration that cannot be used, ValueError for an actuator out of range."""
    from ..identification.intervals import calibration_for
    cal, _ = calibration_for(model, intervals, actuator_setting(predictor.experiment, *actuator))
    settings = TunerSettings(apply_mode="log_only", actuator_lag=float(actuator[0]), sensor_delay=int(actuator[1]))
    return WindowTuner(predictor, settings, intervals=cal)


def judge_windows(predictor, u: np.ndarray, y: np.ndarray, speed: np.ndarray, actuator_lag=None, sensor_delay=None,
                  car_refine_steps: int = TunerSettings.car_refine_steps, intervals=None,
                  pacejka=None, vehicle: str = "") -> dict[str, np.ndarray]:
    """The tuner's gains for windows (M, N) of a model of the real-car family, each judged alone by `judge`
    with the signal checks off (every window is estimated; the trust checks stay on), at each window's speed
    (M,); `actuator_lag`, `sensor_delay` (M,) tell it each car's actuator (None: estimated), `pacejka` (M,)
    bool its tyre model (None: the settings' choice, each window fitting both); `intervals` an
    IntervalCalibration; `vehicle` the car's file or name. Returns kp, ti (NaN where refused), kind (str, ''
    where accepted), the seconds per window (network included) and the plant estimate's PLANT_KEYS (NaN where
    not computed)."""
    m, n = np.shape(u)
    ts = float(predictor.spec["vehicle"]["ts_s"])
    settings = TunerSettings(min_steer_rms_deg=0.0, min_steer_frequency_hz=0.0, max_saturated_fraction=1.0,
                             oscillation_limit=0.0, car_refine_steps=car_refine_steps, vehicle=vehicle)
    tuner = WindowTuner(predictor, settings, intervals)
    stamps = np.arange(n, dtype=np.int64) * round(ts * 1e9)
    out = {"kp": np.full(m, np.nan), "ti": np.full(m, np.nan), "kind": np.full(m, "", dtype=object),
           "seconds": np.zeros(m), **{k: np.full(m, np.nan) for k in PLANT_KEYS}}
    for i in range(m):
        actuator = Actuator.of(-1.0 if actuator_lag is None else actuator_lag[i],
                               -1 if sensor_delay is None else sensor_delay[i],
                               None if pacejka is None else ("pacejka" if pacejka[i] else "linear"))
        t0 = time.perf_counter()
        v = tuner.judge(stamps, u[i], y[i], np.full(n, float(speed[i])), actuator)
        out["seconds"][i] = time.perf_counter() - t0
        if v.reason is None:
            out["kp"][i], out["ti"][i] = v.kp, v.ti
        else:
            out["kind"][i] = v.kind or "refused"
        for k in PLANT_KEYS:
            if v.plant and k in v.plant:
                out[k][i] = v.plant[k]
    return out
