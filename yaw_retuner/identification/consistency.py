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
from ..core.vehicle import MASS_DELTA_RANGE, MU_RANGE, NOMINAL, TwinMatrices, VehicleParams
from .graybox import output_errors, unit_impulses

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
    cov: np.ndarray          # (2, 2) covariance of Θ̂ = (μ, ΔM): σ̂² (JᵀJ)⁻¹ with σ̂ the residual's rms
    fitted: np.ndarray       # ŷ: the twin's yaw rate at Θ̂ (the measured one less the residual)

    def log_gain_std(self, inverse: "TwinInverse") -> tuple[float, float]:
        """Standard deviations of log kp and log Ti of R at Θ̂ that Θ̂'s covariance implies (linearised)."""
        g = inverse.log_gain_gradient(self.mu, self.mass_delta)
        var = np.einsum("ij,jk,ik->i", g, self.cov, g)
        return float(np.sqrt(max(var[0], 0.0))), float(np.sqrt(max(var[1], 0.0)))


class TwinInverse:
    """R⁻¹ on the paper's twin at one speed: the grid point whose gains are nearest (kp, Ti) in log space;
    also the gradient of R's log gains over Θ (for the intervals) and the twin's matrices (for the check)."""

    def __init__(self, params: VehicleParams = NOMINAL, points: tuple[int, int] = (161, 61)) -> None:
        self._mu = np.linspace(*MU_RANGE, points[0])
        self._dm = np.linspace(*MASS_DELTA_RANGE, points[1])
        mu, dm = np.meshgrid(self._mu, self._dm, indexing="ij")
        g = tune(mu.ravel(), dm.ravel(), params)
        self.params = params
        self.matrices = TwinMatrices(params)
        self._theta = np.stack([mu.ravel(), dm.ravel()], 1)
        self._log = np.stack([np.log(g.kp), np.log(g.ti)], 1)
        logs = self._log.reshape(points + (2,))
        # d log(kp, Ti) / d(μ, ΔM) on the grid: (161, 61, 2 gains, 2 parameters)
        self._grad = np.stack([np.stack(np.gradient(logs[..., k], self._mu, self._dm), -1) for k in range(2)], -2)

    def __call__(self, kp: float, ti: float) -> tuple[float, float]:
        d = (self._log[:, 0] - np.log(kp)) ** 2 + (self._log[:, 1] - np.log(ti)) ** 2
        mu, dm = self._theta[int(np.argmin(d))]
        return float(mu), float(dm)

    def log_gain_gradient(self, mu: float, mass_delta: float) -> np.ndarray:
        """(2, 2): rows log kp, log Ti; columns μ, ΔM; at the grid point nearest Θ (clipped to the grid)."""
        i = int(np.clip(np.searchsorted(self._mu, mu), 0, len(self._mu) - 1))
        j = int(np.clip(np.searchsorted(self._dm, mass_delta), 0, len(self._dm) - 1))
        return self._grad[i, j]


@lru_cache(maxsize=8)
def twin_inverse(speed_mps: float = NOMINAL.speed_mps, ts_s: float = NOMINAL.ts_s) -> TwinInverse:
    """The inverse at a speed and sample time, built once (~10 ms)."""
    from dataclasses import replace
    return TwinInverse(replace(NOMINAL, speed_mps=float(speed_mps), ts_s=float(ts_s)))


def check_consistency(u: np.ndarray, y: np.ndarray, kp: float, ti: float, sigma: float,
                      inverse: TwinInverse | None = None, steps: int = 2) -> Consistency:
    """Θ̂ from the gains, `steps` Gauss-Newton steps of the output error, rms(y − ŷ(Θ̂))/σ, and Θ̂'s
    covariance from the Jacobian of the last step (or of Θ̂ itself with `steps` = 0)."""
    if not sigma > 0:
        raise ValueError(f"the noise level σ must be > 0, got {sigma!r}")
    inverse = inverse or twin_inverse()
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    imp = unit_impulses(len(y))
    theta0 = np.array(inverse(kp, ti))

    def with_jacobian(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu = th[0] + np.array([0.0, _STEP[0], 0.0])
        dm = th[1] + np.array([0.0, 0.0, _STEP[1]])
        r = output_errors(u, y, mu, dm, inverse.params, True, imp, inverse.matrices)
        return r[0], ((r[1:] - r[0]) / _STEP[:, None]).T

    theta = theta0.copy()
    r, jac = with_jacobian(theta)
    for step in range(steps):
        try:
            delta = np.linalg.solve(jac.T @ jac, -(jac.T @ r))
        except np.linalg.LinAlgError:          # a window that does not tell μ from ΔM: no step
            break
        trial = np.clip(theta + delta, *_BOUNDS)
        if step + 1 < steps:
            r_trial, jac_trial = with_jacobian(trial)
        else:
            r_trial = output_errors(u, y, trial[:1], trial[1:], inverse.params, True, imp, inverse.matrices)[0]
            jac_trial = jac                    # the last step's Jacobian: one simulation less, Θ̂ barely moved
        if r_trial @ r_trial >= r @ r:        # no better: keep Θ̂ (a step may overshoot on a misfit)
            break
        theta, r, jac = trial, r_trial, jac_trial
    rms = float(np.sqrt(np.mean(r * r)))
    try:
        cov = rms ** 2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((2, 2), np.inf)
    return Consistency(float(theta[0]), float(theta[1]), rms / sigma, float(theta0[0]), float(theta0[1]),
                       cov, y - r)
