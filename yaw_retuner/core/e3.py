"""Experiment E3: the closed-loop windows of E2 on the whole real-car family (docs/design.md, "E3").

Each scenario is a car of the family — speed, actuator lag, yaw-rate latency, linear or Pacejka tyres — at
a road μ and load ΔM, driven plausibly: a random-steering driver whose yaw-rate request peaks at a drawn
share of the road's grip (at most 0.45 μg, clipped there), so that the window's peak vx·|r| stays
≤ 0.5 μg. The PI in the loop has the gains R gives the *same car* at another μ', ΔM' (the hardware does not
change when the road does). Label: R on the window's true plant (for Pacejka tyres its linearisation).

Tyre mix: half the windows Pacejka, half linear. Pacejka is the real car; the linear car is the same plant
sampled exactly, whose windows R labels without any approximation. A model trained on both learns that
within plausible driving the tyre model does not move the gains, and one that sees only one cannot.

Windows whose peak vx·|r| would exceed 0.5 μg (the PI overshoots a little) are re-run with the request
scaled down, with the same noise, until none does: beyond it the windows are the tuner's to refuse.

Randomness: scenario parameters from `default_rng(seed)` in a fixed order (mu, mass_delta, mu', mass_delta',
speed, actuator lag, sensor delay, tyre, request share, bandwidth); signals of each chunk of 4096 scenarios
from a generator spawned from the seed — so a seed gives the same file with any number of workers.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .blas import one_blas_thread
from .car import ACTUATOR_LAG_RANGE, GRAVITY, SENSOR_DELAYS, SPEED_RANGE, Cars, Plants, transfer_functions
from .analysis import closed_loop_poles_tf
from .closed_loop import run_closed_loop
from .driver import (MAX_LATERAL_FRACTION, Driver, DriverProfile, lateral_yaw_rate_limit, nominal_yaw_gain,
                     plausible_request, plausible_steer_rms)
from .e2 import DEFAULT_NOISE_STD
from .pi import DEFAULT_STEER_LIMIT_RAD
from .rule import DEFAULT_SPEC, LoopShapingSpec, tune_transfer_functions
from .signals import PRBS_PERIOD, prbs_windows
from .specs import dict_to_spec, spec_to_dict
from .vehicle import MASS_DELTA_RANGE, MU_RANGE, NOMINAL, VehicleParams

__all__ = ["E3Spec", "generate_e3"]

_CHUNK = 4096
_RETRIES = 6


@dataclass(frozen=True)
class E3Spec:
    experiment: str = "e3"
    spec_version: int = 1
    window: int = 250
    warmup: int = 250
    noise_std: float = DEFAULT_NOISE_STD
    request_fraction_range: tuple[float, float] = (0.2, 0.45)      # the request's peak, share of μ g
    max_lateral_fraction: float = MAX_LATERAL_FRACTION            # windows' peak vx·|r| / (μ g) at most
    bandwidth_hz_range: tuple[float, float] = (0.3, 1.5)           # of the random steering
    speed_range: tuple[float, float] = SPEED_RANGE
    actuator_lag_range: tuple[float, float] = ACTUATOR_LAG_RANGE
    sensor_delays: tuple[int, ...] = SENSOR_DELAYS
    pacejka_fraction: float = 0.5
    substeps: int = 4                                              # RK4 substeps per sample (Pacejka)
    dither_amplitude_rad: float = 0.0
    steer_limit_rad: float = DEFAULT_STEER_LIMIT_RAD
    plant_model: str = "car"                                       # "paper": the Euler twin, driven the same way
    mu_range: tuple[float, float] = MU_RANGE
    mass_delta_range: tuple[float, float] = MASS_DELTA_RANGE
    vehicle: VehicleParams = field(default_factory=lambda: NOMINAL)
    rule: LoopShapingSpec = DEFAULT_SPEC

    def to_dict(self) -> dict:
        """The fields, and the tyre mix spelt out for readers of the metadata (derived: ignored on reading)."""
        tyres = {"linear": 1.0 - self.pacejka_fraction, "pacejka": self.pacejka_fraction}
        return {**spec_to_dict(self), "tyres": tyres}

    @classmethod
    def from_dict(cls, d: dict) -> "E3Spec":
        return dict_to_spec(cls, {k: v for k, v in d.items() if k != "tyres"})


def _draw(m: int, seed: int, spec: E3Spec) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"mu": rng.uniform(*spec.mu_range, m), "mass_delta": rng.uniform(*spec.mass_delta_range, m),
            "mu_loop": rng.uniform(*spec.mu_range, m), "mass_delta_loop": rng.uniform(*spec.mass_delta_range, m),
            "speed": rng.uniform(*spec.speed_range, m), "actuator_lag": rng.uniform(*spec.actuator_lag_range, m),
            "sensor_delay": rng.choice(np.asarray(spec.sensor_delays), m),
            "pacejka": rng.random(m) < spec.pacejka_fraction,
            "request_fraction": rng.uniform(*spec.request_fraction_range, m),
            "bandwidth_hz": rng.uniform(*spec.bandwidth_hz_range, m)}


def _chunk(p: dict[str, np.ndarray], child: np.random.SeedSequence, spec: E3Spec) -> dict[str, np.ndarray]:
    """Simulate one chunk of scenarios (arrays (k,)); returns its windows and labels."""
    k, n, w = len(p["mu"]), spec.window, spec.warmup
    ts = spec.vehicle.ts_s
    model = spec.plant_model
    true = Plants.make(p["mu"], p["mass_delta"], p["speed"], p["actuator_lag"], p["sensor_delay"], p["pacejka"],
                       model=model)
    loop_car = Plants.make(p["mu_loop"], p["mass_delta_loop"], p["speed"], p["actuator_lag"], p["sensor_delay"],
                           model=model)
    reduce = model == "car"
    tf_true = transfer_functions(true, spec.vehicle)
    labels = tune_transfer_functions(tf_true, spec.rule, reduce=reduce)
    mu_loop, md_loop = p["mu_loop"].copy(), p["mass_delta_loop"].copy()
    in_loop = tune_transfer_functions(transfer_functions(loop_car, spec.vehicle), spec.rule, reduce=reduce)
    # A loop that the other road's gains make unstable is no drive (measured: 1 in 41,000 windows): move that
    # road halfway to the true one until the loop is stable (the true road's own gains always are).
    for _ in range(12):
        if not np.all(in_loop.feasible):
            break
        bad = np.max(np.abs(closed_loop_poles_tf(in_loop.kp, in_loop.ti, tf_true)), axis=1) >= 1.0
        if not bad.any():
            break
        mu_loop[bad] = 0.5 * (mu_loop[bad] + p["mu"][bad])
        md_loop[bad] = 0.5 * (md_loop[bad] + p["mass_delta"][bad])
        loop_car = Plants.make(mu_loop, md_loop, p["speed"], p["actuator_lag"], p["sensor_delay"], model=model)
        in_loop = tune_transfer_functions(transfer_functions(loop_car, spec.vehicle), spec.rule, reduce=reduce)
    if not (np.all(labels.feasible) and np.all(in_loop.feasible)):
        raise ValueError("rule infeasible for part of the E3 range")
    crng = np.random.default_rng(child)
    steer_rms = plausible_steer_rms(p["mu"], p["speed"], p["request_fraction"], spec.vehicle)
    driver = Driver(DriverProfile("random"), ts, crng, batch=k, amplitude=steer_rms, bandwidth=p["bandwidth_hz"])
    gain = nominal_yaw_gain(spec.vehicle, p["speed"])
    col = (slice(None), None)
    reference = plausible_request(gain[col] * driver.run(w + n), p["mu"][col], p["speed"][col],
                                  p["request_fraction"][col])
    noise = spec.noise_std * crng.standard_normal((k, w + n))
    dither = None
    if spec.dither_amplitude_rad > 0:
        dither = prbs_windows(crng.integers(0, PRBS_PERIOD, k), w + n, spec.dither_amplitude_rad)
    limit = lateral_yaw_rate_limit(p["mu"], p["speed"], spec.max_lateral_fraction)     # peak |r| [rad/s]
    out = {key: np.empty((k, w + n)) for key in ("u", "y", "y_clean", "yaw_rate")}
    scale = np.ones(k)
    for group in (np.flatnonzero(~true.pacejka), np.flatnonzero(true.pacejka)):   # one tyre model per run
        todo = group
        for _ in range(_RETRIES):
            if todo.size == 0:
                break
            run = run_closed_loop(Cars(true.subset(todo), spec.vehicle, spec.substeps),
                                  reference[todo] * scale[todo, None], in_loop.kp[todo], in_loop.ti[todo], ts,
                                  noise=noise[todo], dither=None if dither is None else dither[todo],
                                  steer_limit_rad=spec.steer_limit_rad)
            for key in out:
                out[key][todo] = getattr(run, key)
            peak = np.max(np.abs(run.yaw_rate[:, w:]), axis=1)
            over = peak > limit[todo]
            scale[todo[over]] *= 0.97 * limit[todo[over]] / peak[over]
            todo = todo[over]
        if todo.size:
            raise RuntimeError(f"{todo.size} E3 windows stay past the lateral limit after {_RETRIES} re-runs")
    cut = {key: v[:, w:] for key, v in out.items()}
    peak_fraction = np.max(np.abs(cut["yaw_rate"]), axis=1) * p["speed"] / (p["mu"] * GRAVITY)
    return {"u": cut["u"], "y": cut["y"], "y_clean": cut["y_clean"], "reference": reference[:, w:] * scale[:, None],
            "kp": labels.kp, "ti": labels.ti, "crossover_hz": labels.crossover_hz,
            "crossover_reduced": labels.crossover_reduced, "kp_loop": in_loop.kp, "ti_loop": in_loop.ti,
            "mu_loop": mu_loop, "mass_delta_loop": md_loop,
            "amplitude_rad": steer_rms * scale, "lateral_accel_peak": peak_fraction}


def _chunk_job(args):
    return _chunk(*args)


def generate_e3(scenarios: int, seed: int, spec: E3Spec = E3Spec(), progress: Callable[[int], None] | None = None,
                workers: int = 1, signal_seed: int | None = None) -> dict[str, np.ndarray]:
    """Arrays u, y, y_clean, reference (M, N); kp, ti (labels), crossover_hz, crossover_reduced, kp_loop,
    ti_loop, mu, mass_delta, mu_loop, mass_delta_loop, speed, actuator_lag, sensor_delay, pacejka, request_fraction,
    bandwidth_hz, amplitude_rad (the steer rms), lateral_accel_peak (the window's peak vx·|r| / (μ g)) (M).

    `workers` > 1 simulates chunks in that many processes; the result is the same. `signal_seed` (default
    `seed`) draws the steering and the noise: another one gives new windows of the same plants (a
    validation experiment).
    """
    if not (isinstance(scenarios, (int, np.integer)) and scenarios > 0):
        raise ValueError(f"scenarios must be a positive integer, got {scenarios!r}")
    if not (isinstance(workers, int) and 1 <= workers <= (os.cpu_count() or 1) * 4):
        raise ValueError(f"workers must be an integer in [1, {(os.cpu_count() or 1) * 4}], got {workers!r}")
    check_spec(spec)
    m = int(scenarios)
    params = _draw(m, seed, spec)
    bounds = [(s, min(s + _CHUNK, m)) for s in range(0, m, _CHUNK)]
    children = np.random.SeedSequence(seed if signal_seed is None else signal_seed).spawn(len(bounds))
    jobs = [({key: v[a:b] for key, v in params.items()}, children[c], spec) for c, (a, b) in enumerate(bounds)]
    parts = []
    if workers == 1 or len(jobs) == 1:
        for job in jobs:
            parts.append(_chunk(*job))
            if progress is not None:
                progress(len(job[0]["mu"]))
    else:
        # Workers with single-threaded BLAS: with its default threads each would fight the other over the
        # cores (measured: two workers slower than one process).
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("fork"),
                                 initializer=one_blas_thread) as pool:
            for part, job in zip(pool.map(_chunk_job, jobs), jobs):
                parts.append(part)
                if progress is not None:
                    progress(len(job[0]["mu"]))
    out = {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    for key, value in params.items():                 # the drawn parameters (the loop's road as used, above)
        out.setdefault(key, value)
    return out


def check_spec(spec: E3Spec) -> None:
    """ValueError unless the spec stays within the family and the plausible-driving limit."""
    if not 0.0 <= spec.pacejka_fraction <= 1.0:
        raise ValueError(f"pacejka_fraction must lie in [0, 1], got {spec.pacejka_fraction}")
    if not (0 < spec.request_fraction_range[0] <= spec.request_fraction_range[1] <= spec.max_lateral_fraction):
        raise ValueError("the request's share of μ g must lie in (0, max_lateral_fraction]")
    if spec.plant_model not in ("car", "paper"):
        raise ValueError(f"plant_model must be car or paper, got {spec.plant_model!r}")
    if spec.plant_model == "paper" and (spec.actuator_lag_range != (0.0, 0.0) or spec.sensor_delays != (0,)
                                        or spec.pacejka_fraction):
        raise ValueError("the paper's twin has no actuator lag, no latency and linear tyres")
    if not (math.isfinite(spec.noise_std) and spec.noise_std >= 0):
        raise ValueError(f"noise_std must be finite and >= 0, got {spec.noise_std}")
