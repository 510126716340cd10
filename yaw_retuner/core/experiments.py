"""Experiment E1 of docs/design.md §3: open-loop PRBS windows of the perturbed twin, labelled by R(Θ true).

Draw order from one `np.random.Generator(seed)` (fixed, so a seed reproduces a file exactly, whatever the
chunk size): mu (M), mass_delta (M), PRBS offsets (M), then N(0, 1) noise (M, N) row by row.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .rule import DEFAULT_SPEC, LoopShapingSpec, tune
from .signals import PRBS_BITS, PRBS_PERIOD, PRBS_TAPS, add_snr_noise, prbs_windows
from .specs import dict_to_spec, spec_to_dict
from .car import Cars, Plants
from .closed_loop import run_open_loop
from .vehicle import MASS_DELTA_RANGE, MU_RANGE, NOMINAL, VehicleParams

__all__ = ["E1Spec", "generate_e1", "e1_windows", "spec_from_dict", "generator_for"]


@dataclass(frozen=True)
class E1Spec:
    """Every constant of E1; stored in each dataset's metadata."""

    experiment: str = "e1"
    spec_version: int = 1
    window: int = 250
    amplitude_rad: float = math.radians(1.0)
    snr_db: float = 30.0
    prbs_bits: int = PRBS_BITS
    prbs_taps: tuple[int, ...] = PRBS_TAPS
    prbs_period: int = PRBS_PERIOD
    mu_range: tuple[float, float] = MU_RANGE
    mass_delta_range: tuple[float, float] = MASS_DELTA_RANGE
    vehicle: VehicleParams = field(default_factory=lambda: NOMINAL)
    rule: LoopShapingSpec = DEFAULT_SPEC

    @classmethod
    def from_dict(cls, d: dict) -> "E1Spec":
        return dict_to_spec(cls, d)

    def to_dict(self) -> dict:
        return spec_to_dict(self)


def generate_e1(scenarios: int, seed: int, spec: E1Spec = E1Spec(), chunk: int = 8192,
                progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Arrays u, y (M, N) [rad, rad/s], y_clean, kp, ti, mu, mass_delta, prbs_offset (M).

    `progress(n)` is called with the number of scenarios finished in each chunk.
    """
    if not (isinstance(scenarios, (int, np.integer)) and scenarios > 0):
        raise ValueError(f"scenarios must be a positive integer, got {scenarios!r}")
    if chunk <= 0:
        raise ValueError(f"chunk must be > 0, got {chunk}")
    rng = np.random.default_rng(seed)
    m = int(scenarios)
    mu = rng.uniform(*spec.mu_range, m)
    mass_delta = rng.uniform(*spec.mass_delta_range, m)
    offset = rng.integers(0, spec.prbs_period, m)
    gains = tune(mu, mass_delta, spec.vehicle, spec.rule)
    if not np.all(gains.feasible):
        bad = np.flatnonzero(~gains.feasible)[0]
        raise ValueError(f"rule infeasible for mu={mu[bad]:.4g}, mass_delta={mass_delta[bad]:.4g}")
    u, y, y_clean = _windows(mu, mass_delta, offset, rng, spec, chunk, progress)
    return {"u": u, "y": y, "y_clean": y_clean, "kp": np.asarray(gains.kp), "ti": np.asarray(gains.ti),
            "mu": mu, "mass_delta": mass_delta, "prbs_offset": offset}


def _windows(mu, mass_delta, offset, rng, spec: E1Spec, chunk: int = 8192, progress=None):
    m, n = len(mu), spec.window
    u = prbs_windows(offset, n, spec.amplitude_rad)
    y_clean = np.empty((m, n))
    y = np.empty((m, n))
    for start in range(0, m, chunk):
        sl = slice(start, min(start + chunk, m))
        twins = Cars(Plants.make(mu[sl], mass_delta[sl], spec.vehicle.speed_mps, model="paper"), spec.vehicle)
        y_clean[sl] = run_open_loop(twins, u[sl])
        y[sl] = add_snr_noise(y_clean[sl], spec.snr_db, rng.standard_normal((sl.stop - sl.start, n)))
        if progress is not None:
            progress(sl.stop - sl.start)
    return u, y, y_clean


def e1_windows(mu, mass_delta, seed: int, spec: E1Spec = E1Spec()) -> tuple[np.ndarray, np.ndarray]:
    """New E1 windows (u, y) of given plants: another PRBS offset and fresh noise — e.g. the separate
    validation experiment the black-box workflow selects its model on."""
    mu, mass_delta = np.atleast_1d(np.asarray(mu, float)), np.atleast_1d(np.asarray(mass_delta, float))
    rng = np.random.default_rng(seed)
    offset = rng.integers(0, spec.prbs_period, len(mu))
    u, y, _ = _windows(mu, mass_delta, offset, rng, spec)
    return u, y


def spec_from_dict(d: dict):
    """The experiment spec (E1Spec or E2Spec) stored in a dataset's or a model's metadata."""
    from .e2 import E2Spec
    from .e3 import E3Spec
    cls = {"e1": E1Spec, "e2": E2Spec, "e3": E3Spec}.get(d.get("experiment"))
    if cls is None:
        raise ValueError(f"unknown experiment {d.get('experiment')!r}")
    if d.get("spec_version") != cls.spec_version:
        raise ValueError(f"{cls.experiment} spec version {d.get('spec_version')} is not {cls.spec_version}")
    return cls.from_dict(d)


def generator_for(d: dict, low_mass_fraction: float = 0.0) -> Callable[[int, int], dict[str, np.ndarray]]:
    """A function (scenarios, seed) → windows of the experiment described by the metadata `d`
    (`low_mass_fraction`: E2 only, see `generate_e2`)."""
    from .e2 import E2Spec, generate_e2
    from .e3 import E3Spec, generate_e3
    spec = spec_from_dict(d)
    if isinstance(spec, E3Spec):
        if low_mass_fraction:
            raise ValueError("low_mass_fraction is an E2 option; this is an E3 experiment")
        return lambda m, seed: generate_e3(m, seed, spec)
    if isinstance(spec, E2Spec):
        return lambda m, seed: generate_e2(m, seed, spec, low_mass_fraction=low_mass_fraction)
    if low_mass_fraction:
        raise ValueError("low_mass_fraction is an E2 option; this is an E1 experiment")
    return lambda m, seed: generate_e1(m, seed, spec)


def sign_symmetric(d: dict) -> bool:
    """Whether the experiment's windows are as likely as their mirror images (u, y) → (−u, −y).

    E2 and E3 without dither are: the driver's random steer, the PI, the plant (the Pacejka tyre's force is
    odd in the slip angle too) and the noise are all odd-symmetric.
    E1 is not (the complement of the PRBS is not a shift of it), nor is E2 with a PRBS dither. Where it
    holds, a model's estimate is averaged over a window and its mirror image (in log-gain space), which
    removes part of its error for free (measured in the README).
    """
    return d.get("experiment") in ("e2", "e3") and float(d.get("dither_amplitude_rad", 0.0)) == 0.0
