"""Does a window belong to the family the model knows? A model-validation check of the network's estimate.

The network gives gains (kp, Ti). On the paper's twin the rule R is one-to-one enough in μ to be inverted:
`TwinInverse` finds the Θ̂ = (μ̂, ΔM̂) whose R is nearest the estimate (in log gains, on a grid). One or two
Gauss-Newton steps of the output error from Θ̂ (the gray-box's own residual, `graybox.output_error`, with the
initial state fitted as the gray-box does) refine it. The normalised residual rms(y − ŷ)/σ then says whether
the twin explains the window: ≈ 1 for a window of the family, larger for a car the twin cannot be (an
actuator lag, a latency, saturated tyres). The tuner refuses a window above a calibrated limit
(benchmarks/consistency.py: ≤ 2 % false refusals on fresh in-family windows).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..core.rule import tune
from ..core.vehicle import MASS_DELTA_RANGE, MU_RANGE, NOMINAL, VehicleParams
from .graybox import unit_impulses, output_error

__all__ = ["Consistency", "TwinInverse", "twin_inverse", "check_consistency"]

_BOUNDS = (np.array([0.05, 0.0]), np.array([3.0, 2000.0]))       # the plant's ranges (PLANT_RANGES)
_STEP = np.array([1e-4, 0.1])                                    # finite-difference steps of μ and ΔM


@dataclass(frozen=True)
class Consistency:
    mu: float                # Θ̂ after refinement
    mass_delta: float
    ratio: float             # rms residual / σ at Θ̂
    mu_gains: float          # Θ̂ from the gains alone (before refinement)
    mass_delta_gains: float


class TwinInverse:
    """R⁻¹ on the paper's twin at one speed: the grid point whose gains are nearest (kp, Ti) in log space."""

    def __init__(self, params: VehicleParams = NOMINAL, points: tuple[int, int] = (161, 61)) -> None:
        mu, dm = np.meshgrid(np.linspace(*MU_RANGE, points[0]), np.linspace(*MASS_DELTA_RANGE, points[1]),
                             indexing="ij")
        g = tune(mu.ravel(), dm.ravel(), params)
        self.params = params
        self._theta = np.stack([mu.ravel(), dm.ravel()], 1)
        self._log = np.stack([np.log(g.kp), np.log(g.ti)], 1)

    def __call__(self, kp: float, ti: float) -> tuple[float, float]:
        d = (self._log[:, 0] - np.log(kp)) ** 2 + (self._log[:, 1] - np.log(ti)) ** 2
        mu, dm = self._theta[int(np.argmin(d))]
        return float(mu), float(dm)


@lru_cache(maxsize=8)
def twin_inverse(speed_mps: float = NOMINAL.speed_mps, ts_s: float = NOMINAL.ts_s) -> TwinInverse:
    """The inverse at a speed and sample time, built once (~10 ms)."""
    from dataclasses import replace
    return TwinInverse(replace(NOMINAL, speed_mps=float(speed_mps), ts_s=float(ts_s)))


def check_consistency(u: np.ndarray, y: np.ndarray, kp: float, ti: float, sigma: float,
                      inverse: TwinInverse | None = None, steps: int = 2) -> Consistency:
    """Θ̂ from the gains, `steps` Gauss-Newton steps of the output error, and rms(y − ŷ(Θ̂))/σ."""
    if not sigma > 0:
        raise ValueError(f"the noise level σ must be > 0, got {sigma!r}")
    inverse = inverse or twin_inverse()
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    imp = unit_impulses(len(y))
    theta0 = np.array(inverse(kp, ti))
    theta = theta0.copy()

    def residual(th: np.ndarray) -> np.ndarray:
        return output_error(u, y, th[0], th[1], inverse.params, True, imp)

    r = residual(theta)
    for _ in range(steps):
        jac = np.empty((len(r), 2))
        for j in range(2):
            th = theta.copy()
            th[j] += _STEP[j]
            jac[:, j] = (residual(th) - r) / _STEP[j]
        delta, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        trial = np.clip(theta + delta, *_BOUNDS)
        r_trial = residual(trial)
        if r_trial @ r_trial >= r @ r:        # no better: keep Θ̂ (a step may overshoot on a misfit)
            break
        theta, r = trial, r_trial
    return Consistency(float(theta[0]), float(theta[1]), float(np.sqrt(np.mean(r * r)) / sigma),
                       float(theta0[0]), float(theta0[1]))
