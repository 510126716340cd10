"""The plant family a model knows, behind one interface: `judge(u, y, speed, kp, ti, plant, settings, actuator)`
takes the network's gains and plant estimate and returns a `Judged` (the gains to publish, the plant estimate
with its intervals, and the kind and reason to refuse, if any). Chosen once from the model (`family_for`):

- `TwinFamily` (models of the paper's twin, E2): the twin at the plant the gains imply, refined on the window,
  must explain it (consistency); intervals, tyre range and the gains' margins on the identified plant.
- `CarFamily` (models of the real-car family, E3): the network's (μ, ΔM, τ, d) refined on the window by the
  extended gray-box's output error, the gains R of the refined car, the refined car's consistency, the rule's
  bounds and the intervals from the refinement's covariance.
- `BareFamily` (models of one plant, E1): the network's gains as they are.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..core.analysis import twin_loop_margin
from ..core.car import GRAVITY, SENSOR_DELAYS, Plants
from ..core.envelope import compute_envelope
from ..core.experiments import spec_from_dict
from ..core.rule import DEFAULT_SPEC, tune, tune_plants
from ..core.vehicle_file import Vehicle
from ..core.window import check_estimate
from ..identification.consistency import check_consistency, twin_inverse
from ..identification.graybox import car_point, car_refine, car_step, friction_start
from ..identification.information import rule_with_gradient
from .settings import TunerSettings

__all__ = ["Judged", "Actuator", "WarmStart", "family_for", "BareFamily", "TwinFamily", "CarFamily", "rule_targets",
           "family_calibrations", "interval_reason", "actuator_setting"]


# A described car: the grid of the rule's bounds for its refined gains.
DESCRIBED_GRID_POINTS = 7


@dataclass(frozen=True)
class Actuator:
    """What a car family's refinement takes as known of the car's hardware: the actuator lag [s] and latency
    [samples], None where estimated on the window (lag fitted with μ and ΔM, latency the network's), and the
    tyre model ("linear" or "pacejka"; None: the settings' `tyres`). `mode` names the interval calibration."""

    lag: float | None = None
    delay: int | None = None
    tyres: str | None = None
    lag_std: float | None = None     # a learned lag's standard deviation [s]: the refinement takes it as a prior

    @property
    def mode(self) -> str:
        return "known" if self.lag is not None and self.delay is not None else "estimated"

    @classmethod
    def of(cls, lag: float, delay: int, tyres: str | None = None) -> "Actuator":
        """From told values, a negative one unknown."""
        return cls(None if lag < 0 else float(lag), None if delay < 0 else int(delay), tyres)

    @classmethod
    def told(cls, settings: TunerSettings) -> "Actuator":
        return cls.of(settings.actuator_lag, settings.sensor_delay)


def actuator_setting(experiment: str | None, actuator_lag: float, sensor_delay: int) -> str | None:
    """A tuner's actuator setting, which names the interval calibration it uses: for a model of the real-car
    family the mode of its told actuator ("known" when lag and latency are both told, >= 0; else "estimated");
    None for a model of the twin, which has no actuator."""
    return Actuator.of(actuator_lag, sensor_delay).mode if experiment == "e3" else None


@dataclass(frozen=True)
class WarmStart:
    """What an accepted window of the real-car family leaves the next windows of the same car, for a warm
    decision (`CarFamily.judge_warm`): the car of the last full decision (the base), sampled with its
    neighbours at the window's speed (`graybox.CarPoint`), R's gains there and R's gradient, all made with one
    actuator and tyre model (`key`)."""

    point: object                # graybox.CarPoint of the base car at the last window's speed
    base_speed: float            # the full decision's speed [m/s], where R was computed
    log_gains: np.ndarray        # (log kp, log ki) of R at the base
    grad: np.ndarray             # (2, 3): ∂(log kp, log ki)/∂(μ, ΔM, τ) at the base
    key: tuple                   # (latency, lag held or None, lag prior or None, tyre model) of the refinement
    windows: int = 0             # windows decided warm since the base
    speed_grad: np.ndarray | None = None   # (2,): ∂(log kp, log ki)/∂v at the base, once a window needed it


@dataclass(frozen=True)
class Judged:
    kp: float
    ti: float
    plant: dict | None
    kind: str | None = None
    reason: str | None = None
    warm: WarmStart | None = None    # accepted on the real-car family: what the next window may start from


def family_calibrations(intervals) -> dict:
    """{actuator setting: IntervalCalibration} from one calibration, several, or None."""
    if intervals is None:
        return {}
    if isinstance(intervals, dict):
        return dict(intervals)
    if hasattr(intervals, "gain_interval"):
        return {intervals.actuator: intervals}
    return {c.actuator: c for c in intervals}


def rule_targets(predictor) -> tuple[float, float]:
    """The phase margin [deg] and crossover [Hz] of the rule the model was trained on (the paper's by default)."""
    rule = predictor.spec.get("rule") if isinstance(getattr(predictor, "spec", None), dict) else None
    return (float((rule or {}).get("phase_margin_deg", DEFAULT_SPEC.phase_margin_deg)),
            float((rule or {}).get("crossover_hz", DEFAULT_SPEC.crossover_hz)))


def family_for(predictor, intervals=None, vehicle: Vehicle | None = None):
    """The family of a model (its experiment), with the interval calibrations it may use; `vehicle` the car it
    tunes (None: the model's own). Only the real-car family's refinement takes another car: ValueError for a
    model of the paper's twin or of one plant told to tune another car."""
    experiment = getattr(predictor, "experiment", None)
    cals = family_calibrations(intervals)
    if experiment == "e3" and getattr(predictor, "takes_speed", False):
        return CarFamily(predictor, cals, vehicle)
    if vehicle is not None and not vehicle.is_default:
        raise ValueError(f"vehicle {vehicle.name}: only a model of the real-car family (E3) tunes another car than "
                         f"the paper's; this model is of experiment {experiment or 'unknown'}")
    if experiment == "e2":
        return TwinFamily(predictor, cals)
    return BareFamily(predictor, cals)


def _log_gain_stds(g: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The deviations of (log kp, log Ti) that a covariance of (μ, ΔM, τ) gives through their gradient `g`."""
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, cov, g), 0.0))


def lag_held(cov: np.ndarray) -> np.ndarray:
    """The refinement's covariance of (μ, ΔM, τ) given τ: what the window alone leaves uncertain when the lag is
    the car's, whatever its value (μ and ΔM conditioned on τ, τ's row and column zero)."""
    c = np.array(cov, float)
    if c.shape != (3, 3) or not c[2, 2] > 0:
        return c
    c[:2, :2] -= np.outer(c[:2, 2], c[2, :2]) / c[2, 2]
    c[2, :] = c[:, 2] = 0.0
    return c


def _deviations(grad: np.ndarray, f, prior) -> tuple:
    """A refined car's deviations: its covariance of Θ through R's gradient `grad` (2, 3) of (log kp, log ki)
    (log Ti = log kp − log ki). Returns s_kp, s_ti, `own` (those with a learned lag held; None without a lag
    prior) and the plant estimate's entries of them."""
    g = np.vstack([grad[0], grad[0] - grad[1]])
    s_kp, s_ti = _log_gain_stds(g, f.cov)
    own = None if prior is None else _log_gain_stds(g, lag_held(f.cov))
    return s_kp, s_ti, own, {"log_kp_std": float(s_kp), "log_ti_std": float(s_ti),
                             "mu_std": math.sqrt(max(f.cov[0, 0], 0.0)),
                             "mass_delta_std": math.sqrt(max(f.cov[1, 1], 0.0))}


def interval_reason(cal, settings: TunerSettings, plant: dict, kp: float, ti: float, s_kp: float, s_ti: float,
                    s_mu: float, s_dm: float, own=None) -> str | None:
    """The calibrated 95 % intervals of the gains and the plant, into `plant`; why to refuse, if too wide.

    `own`: the gains' deviations (log kp, log Ti) with a learned lag held, which the check judges instead. A
    learned lag's remaining spread is the car's, the same for every window and for any gains the tuner could
    keep instead; refusing a window for it keeps older gains as uncertain and the plant's change unanswered.
    The published interval keeps it (its coverage)."""
    kp_lo, kp_hi, w_kp = cal.gain_interval("kp", kp, s_kp)
    ti_lo, ti_hi, w_ti = cal.gain_interval("ti", ti, s_ti)
    mu_lo, mu_hi = cal.plant_interval("mu", plant["mu"], s_mu)
    dm_lo, dm_hi = cal.plant_interval("mass_delta", plant["mass_delta"], s_dm)
    plant.update(kp_low=kp_lo, kp_high=kp_hi, ti_low=ti_lo, ti_high=ti_hi, kp_halfwidth=w_kp,
                 ti_halfwidth=w_ti, mu_low=max(mu_lo, 0.0), mu_high=mu_hi,
                 mass_delta_low=max(dm_lo, 0.0), mass_delta_high=dm_hi)     # neither is ever < 0
    if own is not None:
        w_kp, w_ti = cal.gain_halfwidth("kp", own[0]), cal.gain_halfwidth("ti", own[1])
        plant.update(kp_halfwidth_own=w_kp, ti_halfwidth_own=w_ti)
    if settings.max_interval > 0 and max(w_kp, w_ti) > settings.max_interval:
        held = " with the learned lag held" if own is not None else ""
        return (f"the 95 % interval{held} is +-{100 * w_kp:.1f} % on kp, +-{100 * w_ti:.1f} % on Ti (limit "
                f"{100 * settings.max_interval:g} %): the window says too little")
    return None


def friction(y: np.ndarray, speed: float | None, kp: float, ti: float, plant: dict | None,
             settings: TunerSettings) -> Judged:
    """The tyre-range check on the measured yaw rate: vx·|r| against μ̂ g."""
    if plant and "mu" in plant and settings.friction_limit > 0 and speed is not None:
        lateral = float(np.max(np.abs(y))) * speed / (max(plant["mu"], 1e-6) * GRAVITY)
        plant["lateral_fraction"] = lateral
        if lateral > settings.friction_limit:
            return Judged(kp, ti, plant, "friction", f"vx|r| reaches {lateral:.2f} of the estimated mu g (limit "
                          f"{settings.friction_limit:g}): past the tyres' linear range")
    return Judged(kp, ti, plant)


class BareFamily:
    """A model of one plant: no refinement, no consistency check."""

    def __init__(self, predictor, calibrations: dict) -> None:
        self.predictor, self.calibrations = predictor, calibrations

    def judge(self, u, y, speed, kp, ti, plant, settings: TunerSettings, actuator: Actuator) -> Judged:
        return friction(y, speed, kp, ti, plant, settings)

    def refines(self, settings: TunerSettings) -> bool:
        """Whether the network's estimate only starts a refinement whose gains replace it."""
        return False

    def judge_warm(self, u, y, speed, warm, settings: TunerSettings, actuator: Actuator) -> Judged | None:
        """A decision from the previous window's (`CarFamily`'s); None: decide this window in full."""
        return None


class TwinFamily(BareFamily):
    def __init__(self, predictor, calibrations: dict) -> None:
        super().__init__(predictor, calibrations)
        vehicle = predictor.spec["vehicle"]
        self.inverse = twin_inverse(float(vehicle["speed_mps"]), float(vehicle["ts_s"]))
        self.margin_deg, self.crossover_hz = rule_targets(predictor)

    def judge(self, u, y, speed, kp, ti, plant, settings: TunerSettings, actuator: Actuator) -> Judged:
        if settings.consistency_limit <= 0:
            return Judged(kp, ti, plant)
        sigma = settings.noise_std or float(self.predictor.spec["noise_std"])
        inv = self.inverse
        c = check_consistency(u, y, kp, ti, sigma, inv, settings.refine_steps)
        plant = {"mu": c.mu, "mass_delta": c.mass_delta, "residual_ratio": c.ratio, "kp_network": kp,
                 "ti_network": ti}
        if c.ratio > settings.consistency_limit:
            return Judged(kp, ti, plant, "consistency", (
                f"the twin at mu {c.mu:.3g}, mass_delta {c.mass_delta:.0f} kg leaves {c.ratio:.2f} sigma "
                f"of residual (limit {settings.consistency_limit:g}): not a plant of the model's family"))
        if settings.refined_gains:
            g = tune(c.mu, c.mass_delta, inv.params)
            kp, ti = float(g.kp), float(g.ti)
            plant.update(kp_refined=kp, ti_refined=ti)
        if self.calibrations:
            s_kp, s_ti = c.log_gain_std(inv)
            reason = interval_reason(next(iter(self.calibrations.values())), settings, plant, kp, ti, s_kp, s_ti,
                                     math.sqrt(max(c.cov[0, 0], 0.0)), math.sqrt(max(c.cov[1, 1], 0.0)))
            if reason is not None:
                return Judged(kp, ti, plant, "interval", reason)
        lateral = float(np.max(np.abs(c.fitted))) * inv.params.speed_mps / (max(c.mu, 1e-6) * GRAVITY)
        plant["lateral_fraction"] = lateral
        if settings.friction_limit > 0 and lateral > settings.friction_limit:
            return Judged(kp, ti, plant, "friction", f"vx|r| reaches {lateral:.2f} of mu g (limit "
                          f"{settings.friction_limit:g}): past the tyres' linear range")
        if settings.margin_tolerance_deg > 0:
            pm, fc = twin_loop_margin(kp, ti, *inv.matrices(c.mu, c.mass_delta), inv.params.ts_s)
            plant.update(phase_margin_deg=pm, crossover_hz=fc)
            if not (abs(pm - self.margin_deg) <= settings.margin_tolerance_deg
                    and abs(fc / self.crossover_hz - 1) <= settings.crossover_tolerance):
                return Judged(kp, ti, plant, "margin", (
                    f"on the identified plant the gains give {pm:.1f} deg at {fc:.2f} Hz, the spec "
                    f"{self.margin_deg:g} +- {settings.margin_tolerance_deg:g} deg at {self.crossover_hz:g} Hz "
                    f"+- {100 * settings.crossover_tolerance:g} %"))
        return Judged(kp, ti, plant)


class CarFamily(BareFamily):
    def __init__(self, predictor, calibrations: dict, vehicle: Vehicle | None = None) -> None:
        super().__init__(predictor, calibrations)
        self.spec = spec_from_dict(predictor.spec)
        self.model_vehicle = self.spec.vehicle            # the car the network was trained on
        self.described = False
        self.label_bounds = predictor.label_bounds
        if vehicle is not None:
            self.use_vehicle(vehicle)

    def use_vehicle(self, vehicle: Vehicle) -> None:
        """Refine and tune on `vehicle` (the network still gives the start). Another car than the model's gets
        its own bounds for the refined gains: R over its family at its speeds (`compute_envelope`, 0.3 s)."""
        own = self.model_vehicle
        params = replace(vehicle.params, speed_mps=own.speed_mps, ts_s=own.ts_s)
        self.spec = replace(self.spec, vehicle=params)
        self.described = params != own
        self.label_bounds = self.predictor.label_bounds
        if self.described:
            lo, hi = vehicle.speed_range
            env = compute_envelope(np.linspace(lo, hi, 6), DESCRIBED_GRID_POINTS, params)
            self.label_bounds = {"kp": [float(env.kp_lo.min()), float(env.kp_hi.max())],
                                 "ti": [float(env.ti_lo.min()), float(env.ti_hi.max())]}

    def start(self, u, y, speed: float, delay: int, plant: dict, lag: float) -> tuple[float, float, float]:
        """Where the refinement starts: the network's (μ, ΔM, τ); on a described car (not the network's own) the
        friction scan's (`graybox.friction_start`)."""
        theta0 = (plant["mu"], plant["mass_delta"], lag)
        return friction_start(u, y, speed, delay, theta0, self.spec.vehicle) if self.described else theta0

    def refines(self, settings: TunerSettings) -> bool:
        return settings.car_refine_steps > 0

    def judge(self, u, y, speed, kp, ti, plant, settings: TunerSettings, actuator: Actuator) -> Judged:
        if settings.car_refine_steps > 0 and plant and "actuator_lag" in plant:
            j = self.refine(u, y, speed, kp, ti, plant, settings, actuator)
            if j.reason is not None:
                return j
            f = friction(y, speed, j.kp, j.ti, j.plant, settings)
            return f if f.reason is not None else replace(f, warm=j.warm)
        return friction(y, speed, kp, ti, plant, settings)

    def _fitted(self, settings: TunerSettings, actuator: Actuator, delay: int) -> tuple:
        """(σ, lag held or None, lag prior or None, tyre model to fit) of a refinement with `actuator`."""
        sigma = settings.noise_std or float(self.spec.noise_std)
        lag, prior = actuator.lag, None
        if lag is not None and actuator.lag_std:           # a learned lag: fitted with it as the prior
            lag, prior = None, (lag, actuator.lag_std, sigma)
        return sigma, lag, prior, settings.tyres_to_fit(actuator.tyres)

    def judge_warm(self, u, y, speed, warm: WarmStart | None, settings: TunerSettings,
                   actuator: Actuator) -> Judged | None:
        """The warm decision of a window in steady driving: one Gauss-Newton step from the last full decision's
        refined car (`graybox.car_step`, its sampled cars kept while the speed is the same), and the gains of R
        moved from that decision's by R's gradient there (first order in the car and the speed), with the full
        decision's checks: the residual (of the base car, which the step only lowers), the rule's bounds, the
        calibrated intervals and the tyre range. None, for a full decision, where the actuator or tyre model is
        not the one `warm` was made with, the latency is not known, `warm_windows` are used up, the gains moved
        more than `warm_step`, or any check would refuse: the warm path never refuses a window, the full
        decision does."""
        if warm is None or speed is None or actuator.delay is None or warm.windows >= settings.warm_windows:
            return None
        sigma, lag, prior, tyre = self._fitted(settings, actuator, actuator.delay)
        if (actuator.delay, lag, prior, tyre) != warm.key or tyre == "either":
            return None
        speed_grad, by_speed = warm.speed_grad, np.zeros(2)
        if speed != warm.base_speed:
            speed_grad = self._speed_gradient(warm) if speed_grad is None else speed_grad
            by_speed = speed_grad * (speed - warm.base_speed)
            if not float(np.max(np.abs(by_speed))) <= settings.warm_step:
                return None                            # the speed alone moved the gains too far
        point = warm.point
        if speed != point.speed:                       # the same car sampled at this window's speed
            point = car_point(point.theta, speed, actuator.delay, lag, self.spec.vehicle)
        f = car_step(u, y, point, tyre, prior)
        ratio = f.rms_residual / sigma
        if settings.consistency_limit > 0 and ratio > settings.consistency_limit:
            return None
        theta = np.array([f.mu, f.mass_delta, f.actuator_lag])
        moved = warm.grad @ (theta - point.theta) + by_speed
        if not float(np.max(np.abs(moved))) <= settings.warm_step:
            return None
        log_kp, log_ki = warm.log_gains + moved
        kp, ti = math.exp(log_kp), math.exp(log_kp - log_ki)
        s_kp, s_ti, own, deviations = _deviations(warm.grad, f, prior)
        plant = {"mu": f.mu, "mass_delta": f.mass_delta, "actuator_lag": f.actuator_lag,
                 "sensor_delay": float(actuator.delay), "pacejka": float(tyre == "pacejka"), "residual_ratio": ratio,
                 **deviations, "warm": float(warm.windows + 1)}
        if check_estimate(kp, ti, self.label_bounds, settings.bound_tolerance) is not None or \
                self._interval(settings, actuator, tyre, plant, kp, ti, s_kp, s_ti, own) is not None:
            return None
        j = friction(y, speed, kp, ti, plant, settings)
        if j.reason is not None:
            return None
        return replace(j, warm=replace(warm, point=point, windows=warm.windows + 1, speed_grad=speed_grad))

    def _interval(self, settings: TunerSettings, actuator: Actuator, tyre: str, plant: dict, kp: float, ti: float,
                  s_kp: float, s_ti: float, own) -> str | None:
        """`interval_reason` with the calibration of the actuator setting, of windows whose fit had this tyre
        model (no calibration: no intervals, no refusal)."""
        cal = self.calibrations.get(actuator.mode)
        if cal is None:
            return None
        return interval_reason(cal.for_tyre(tyre), settings, plant, kp, ti, s_kp, s_ti, plant["mu_std"],
                               plant["mass_delta_std"], own)

    def _speed_gradient(self, warm: WarmStart) -> np.ndarray:
        """∂(log kp, log ki)/∂v of R at the base car, by a forward difference of 0.1 % of the speed."""
        h = 1e-3 * warm.base_speed
        mu, dm, lag = warm.point.theta
        r = tune_plants(Plants.make(mu, dm, warm.base_speed + h, lag, warm.key[0]), self.spec.vehicle,
                        self.spec.rule or DEFAULT_SPEC)
        kp = float(r.kp[0])
        return (np.array([math.log(kp), math.log(kp / float(r.ti[0]))]) - warm.log_gains) / h

    def refine(self, u, y, speed, kp, ti, plant, settings: TunerSettings, actuator: Actuator) -> Judged:
        """The network's plant estimate refined on the window (the extended gray-box's output error, the car's
        actuator lag and latency where `actuator` gives them), and R of the refined car. The refined car's
        residual is the family's consistency check. The gains' and the plant's intervals come from the
        refinement's covariance and a calibration made for the same actuator setting."""
        spec = self.spec
        delay = actuator.delay
        if delay is None:
            delay = int(np.clip(round(plant["sensor_delay"]), 0, max(SENSOR_DELAYS)))
        sigma, lag, prior, tyres = self._fitted(settings, actuator, delay)
        start = plant["actuator_lag"] if prior is None else prior[0]
        theta0 = self.start(u, y, speed, delay, plant, start if lag is None else lag)
        f = car_refine(u, y, speed, delay, theta0, lag=lag,
                       iterations=settings.car_refine_steps, params=spec.vehicle, lag_prior=prior, tyres=tyres)
        g_kp, g_ti, feasible, grad = rule_with_gradient(f.mu, f.mass_delta, speed, f.actuator_lag, delay,
                                                        spec.vehicle, spec.rule)
        s_kp, s_ti, own, deviations = _deviations(grad[0], f, prior)
        network = {f"{k}_network": plant[k] for k in ("mu", "mass_delta", "actuator_lag", "sensor_delay")}
        plant = {**plant, **network, "mu": f.mu, "mass_delta": f.mass_delta, "actuator_lag": f.actuator_lag,
                 "sensor_delay": float(delay), "pacejka": float(f.tyre == "pacejka"),
                 "residual_ratio": f.rms_residual / sigma, "kp_network": kp, "ti_network": ti, **deviations}
        if f.tyre_log_ratio is not None:
            plant["tyre_log_ratio"] = f.tyre_log_ratio
        ratio = plant["residual_ratio"]
        if settings.consistency_limit > 0 and ratio > settings.consistency_limit:
            return Judged(kp, ti, plant, "consistency", (
                f"the car at mu {f.mu:.3g}, mass_delta {f.mass_delta:.0f} kg, lag {1e3 * f.actuator_lag:.1f} ms, "
                f"latency {delay} leaves {ratio:.2f} sigma of residual (limit {settings.consistency_limit:g}): not "
                "a car of the model's family"))
        if not feasible[0]:
            return Judged(kp, ti, plant, "bounds", f"the rule has no gains for the refined car (mu {f.mu:.3g}, lag "
                          f"{f.actuator_lag:.3g} s)")
        kp, ti = float(g_kp[0]), float(g_ti[0])
        reason = check_estimate(kp, ti, self.label_bounds, settings.bound_tolerance)
        if reason is not None:
            return Judged(kp, ti, plant, "bounds", reason)
        reason = self._interval(settings, actuator, f.tyre, plant, kp, ti, s_kp, s_ti, own)
        if reason is not None:
            return Judged(kp, ti, plant, "interval", reason)
        if settings.warm_windows == 0 or tyres == "either":
            return Judged(kp, ti, plant)
        warm = WarmStart(car_point((f.mu, f.mass_delta, f.actuator_lag), speed, delay, lag, spec.vehicle),
                         float(speed), np.log([kp, kp / ti]), np.asarray(grad[0], float), (delay, lag, prior, tyres))
        return Judged(kp, ti, plant, warm=warm)
