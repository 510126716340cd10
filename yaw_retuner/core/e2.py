"""Experiment E2 (docs/design.md §6): closed-loop windows — the data the run-time tuner sees.

Each scenario runs the loop the nodes run: a random-steering driver → yaw-rate request (nominal steady-state
gain) → PI with the gains currently in the loop, R(Θ') of another random car Θ' (as after a friction or
load change) → twin with Θ → yaw-rate sensor with white noise of fixed σ (0.0011 rad/s). The window is the
last N samples after a warm-up, so it starts from a running state as at run time. Label: R(Θ).

Randomness: scenario parameters from `default_rng(seed)` in a fixed order (mu, mass_delta, mu', mass_delta',
amplitude, bandwidth); the signals of each chunk of 4096 scenarios from a generator spawned from the seed,
so a seed reproduces a file exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .car import Cars, Plants
from .closed_loop import run_closed_loop
from .driver import Driver, DriverProfile, nominal_yaw_gain
from .pi import DEFAULT_STEER_LIMIT_RAD
from .plant_config import DEFAULT_NOISE_STD
from .rule import DEFAULT_SPEC, LoopShapingSpec, tune
from .signals import PRBS_PERIOD, prbs_windows
from .specs import dict_to_spec, spec_to_dict
from .vehicle import MASS_DELTA_RANGE, MU_RANGE, NOMINAL, VehicleParams

__all__ = ["E2Spec", "generate_e2", "DEFAULT_NOISE_STD"]

_CHUNK = 4096


@dataclass(frozen=True)
class E2Spec:
    experiment: str = "e2"
    spec_version: int = 1
    window: int = 250
    warmup: int = 250
    noise_std: float = DEFAULT_NOISE_STD
    steer_amplitude_deg_range: tuple[float, float] = (1.0, 3.0)     # rms of the driver's steer
    bandwidth_hz_range: tuple[float, float] = (0.3, 1.5)            # of the random steering
    dither_amplitude_rad: float = 0.0                               # PRBS added to the steer (0: none)
    steer_limit_rad: float = DEFAULT_STEER_LIMIT_RAD
    mu_range: tuple[float, float] = MU_RANGE
    mass_delta_range: tuple[float, float] = MASS_DELTA_RANGE
    vehicle: VehicleParams = field(default_factory=lambda: NOMINAL)
    rule: LoopShapingSpec = DEFAULT_SPEC

    def to_dict(self) -> dict:
        return spec_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "E2Spec":
        return dict_to_spec(cls, d)


def generate_e2(scenarios: int, seed: int, spec: E2Spec = E2Spec(),
                progress: Callable[[int], None] | None = None, low_mass_fraction: float = 0.0) -> dict[str, np.ndarray]:
    """Arrays u, y, y_clean, reference (M, N); kp, ti (labels), kp_loop, ti_loop, mu, mass_delta,
    amplitude_rad, bandwidth_hz (M).

    `low_mass_fraction` (training only, default 0: the spec's distribution): that share of the scenarios
    takes its ΔM from the lowest tenth of the range instead — the unloaded car, at the range's edge, is the
    common case, and a network trained on the uniform range pulls its estimates there towards the interior.
    """
    if not (isinstance(scenarios, (int, np.integer)) and scenarios > 0):
        raise ValueError(f"scenarios must be a positive integer, got {scenarios!r}")
    if not 0.0 <= low_mass_fraction <= 1.0:
        raise ValueError(f"low_mass_fraction must be in [0, 1], got {low_mass_fraction!r}")
    m, n, w = int(scenarios), spec.window, spec.warmup
    rng = np.random.default_rng(seed)
    mu = rng.uniform(*spec.mu_range, m)
    mass_delta = rng.uniform(*spec.mass_delta_range, m)
    mu_loop = rng.uniform(*spec.mu_range, m)
    md_loop = rng.uniform(*spec.mass_delta_range, m)
    amp = np.radians(rng.uniform(*spec.steer_amplitude_deg_range, m))
    bw = rng.uniform(*spec.bandwidth_hz_range, m)
    if low_mass_fraction > 0:           # its own stream: the default draws above stay as they were
        lrng = np.random.default_rng([seed, 0x10AD])
        lo, hi = spec.mass_delta_range
        low = lrng.random(m) < low_mass_fraction
        mass_delta[low] = lrng.uniform(lo, lo + 0.1 * (hi - lo), int(low.sum()))
    labels = tune(mu, mass_delta, spec.vehicle, spec.rule)
    in_loop = tune(mu_loop, md_loop, spec.vehicle, spec.rule)
    if not (np.all(labels.feasible) and np.all(in_loop.feasible)):
        raise ValueError("rule infeasible for part of the E2 range")
    g_nom = nominal_yaw_gain(spec.vehicle)
    ts = spec.vehicle.ts_s
    out = {k: np.empty((m, n)) for k in ("u", "y", "y_clean", "reference")}
    children = np.random.SeedSequence(seed).spawn((m + _CHUNK - 1) // _CHUNK)
    for c, start in enumerate(range(0, m, _CHUNK)):
        sl = slice(start, min(start + _CHUNK, m))
        k = sl.stop - sl.start
        crng = np.random.default_rng(children[c])
        driver = Driver(DriverProfile("random"), ts, crng, batch=k, amplitude=amp[sl], bandwidth=bw[sl])
        reference = g_nom * driver.run(w + n)
        noise = spec.noise_std * crng.standard_normal((k, w + n))
        dither = None
        if spec.dither_amplitude_rad > 0:
            dither = prbs_windows(crng.integers(0, PRBS_PERIOD, k), w + n, spec.dither_amplitude_rad)
        twins = Cars(Plants.make(mu[sl], mass_delta[sl], spec.vehicle.speed_mps, model="paper"), spec.vehicle)
        run = run_closed_loop(twins, reference, in_loop.kp[sl], in_loop.ti[sl], ts, noise=noise, dither=dither,
                              steer_limit_rad=spec.steer_limit_rad, record_yaw_rate=False)
        for key, arr in (("u", run.u), ("y", run.y), ("y_clean", run.y_clean), ("reference", reference)):
            out[key][sl] = arr[:, w:]
        if progress is not None:
            progress(k)
    out.update(kp=np.asarray(labels.kp), ti=np.asarray(labels.ti), kp_loop=np.asarray(in_loop.kp),
               ti_loop=np.asarray(in_loop.ti), mu=mu, mass_delta=mass_delta, amplitude_rad=amp, bandwidth_hz=bw)
    return out
