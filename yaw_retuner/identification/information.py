"""What one window can tell about the car: the Fisher information of Θ = (μ, ΔM, τ) and the Cramér-Rao bound
it sets on the rule's gains.

A window of the real-car family whose only noise is the yaw-rate sensor's (white, σ) has, given Θ, the
output error's likelihood: the steer at sample k depends on the noise before k only, so the closed loop does
not change it. The information is then JᵀJ/σ², J the Jacobian of `graybox.car_residual` (the sampled linear
car, the window's initial state projected out) at the true Θ, here by central differences; the latency d is
taken as known. An unbiased estimator of log kp has a variance of at least gᵀ I⁻¹ g, g the rule's gradient.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.vehicle import NOMINAL, VehicleParams
from .graybox import CAR_STEPS, car_residual

__all__ = ["PARAMS", "STEPS", "car_information", "rule_with_gradient", "log_gain_gradient", "GainBound",
           "gain_bound"]

PARAMS = ("mu", "mass_delta", "actuator_lag")
STEPS = CAR_STEPS                                    # difference steps of μ, ΔM [kg], τ [s], the gray-box's
_SCALE = np.array([0.1, 100.0, 0.01])                # typical sizes, for a well-conditioned inverse


def car_information(u, y_clean, speed: float, sensor_delay: int, theta, noise_std: float,
                    params: VehicleParams = NOMINAL) -> np.ndarray:
    """(3, 3) Fisher information of (μ, ΔM, τ) in the window (u, y_clean: the steer and the noise-free reading).
    The differences of ΔM and τ are one-sided where the lower side would be negative."""
    if not noise_std > 0:
        raise ValueError(f"noise_std must be > 0, got {noise_std!r}")
    theta = np.asarray(theta, dtype=float)
    cols = []
    for j in range(3):
        hi, lo = theta.copy(), theta.copy()
        hi[j] += STEPS[j]
        lo[j] = max(lo[j] - STEPS[j], 0.0) if j else lo[j] - STEPS[j]
        cols.append((car_residual(u, y_clean, speed, sensor_delay, hi, params)
                     - car_residual(u, y_clean, speed, sensor_delay, lo, params)) / (hi[j] - lo[j]))
    jac = np.stack(cols, axis=1)
    return jac.T @ jac / noise_std ** 2


def rule_with_gradient(mu, mass_delta, speed, actuator_lag, sensor_delay, params: VehicleParams = NOMINAL,
                       spec=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """R on linear cars of the family (arrays (M,)) and its gradient: kp, Ti, feasible (M,) and
    ∂(log kp, log ki)/∂(μ, ΔM, τ) (M, 2, 3) by central differences (one-sided at ΔM, τ = 0); the 7 M cars
    in one call of the rule."""
    from ..core.car import Plants
    from ..core.rule import DEFAULT_SPEC, tune_plants
    theta = np.stack(np.broadcast_arrays(np.atleast_1d(np.asarray(mu, float)), np.asarray(mass_delta, float),
                                         np.asarray(actuator_lag, float)), axis=1)
    m = len(theta)
    pts = np.repeat(theta[None], 7, axis=0)                           # centre, then +, − of each parameter
    for j in range(3):
        pts[1 + 2 * j, :, j] += STEPS[j]
        pts[2 + 2 * j, :, j] -= STEPS[j]
    pts[:, :, 1:] = np.maximum(pts[:, :, 1:], 0.0)
    flat = pts.reshape(-1, 3)
    v = np.broadcast_to(np.asarray(speed, float), (m,))
    d = np.broadcast_to(np.asarray(sensor_delay), (m,))
    r = tune_plants(Plants.make(flat[:, 0], flat[:, 1], np.tile(v, 7), flat[:, 2], np.tile(d, 7)), params,
                    spec or DEFAULT_SPEC)
    kp, ti = r.kp.reshape(7, m), r.ti.reshape(7, m)
    logs = np.stack([np.log(kp), np.log(kp / ti)], axis=-1)           # (7, M, 2)
    grad = np.empty((m, 2, 3))
    for j in range(3):
        dx = pts[1 + 2 * j, :, j] - pts[2 + 2 * j, :, j]
        grad[:, :, j] = (logs[1 + 2 * j] - logs[2 + 2 * j]) / dx[:, None]
    return kp[0], ti[0], r.feasible.reshape(7, m)[0], grad


def log_gain_gradient(mu, mass_delta, speed, actuator_lag, sensor_delay, params: VehicleParams = NOMINAL) -> np.ndarray:
    """(M, 2, 3): ∂(log kp, log ki)/∂(μ, ΔM, τ) of the rule on linear cars of the family (arrays (M,))."""
    return rule_with_gradient(mu, mass_delta, speed, actuator_lag, sensor_delay, params)[3]


@dataclass(frozen=True)
class GainBound:
    """Cramér-Rao standard deviations: of log kp, log ki, log Ti (≈ relative errors) and of each free
    parameter (NaN for a known one)."""

    kp: float
    ki: float
    ti: float
    theta: np.ndarray


def gain_bound(info: np.ndarray, gradient: np.ndarray, known: tuple[str, ...] = (),
               prior_info: np.ndarray | None = None) -> GainBound:
    """The bound of one window from its information (3, 3) and the rule's gradient (2, 3); the parameters in
    `known` are fixed (their rows dropped); `prior_info` (3,) adds a prior's diagonal information."""
    bad = set(known) - set(PARAMS)
    if bad:
        raise ValueError(f"known parameters must be among {', '.join(PARAMS)}, got {sorted(bad)[0]!r}")
    free = [j for j, p in enumerate(PARAMS) if p not in known]
    s = _SCALE[free]
    info = np.asarray(info, float)[np.ix_(free, free)] * np.outer(s, s)
    if prior_info is not None:
        info = info + np.diag(np.asarray(prior_info, float)[free] * s * s)
    cov = np.linalg.inv(info)
    g = np.asarray(gradient, float)[:, free] * s
    g = np.vstack([g, g[0] - g[1]])                                  # log Ti = log kp − log ki
    std = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, cov, g), 0.0))
    theta = np.full(3, np.nan)
    theta[free] = np.sqrt(np.diag(cov)) * s
    return GainBound(kp=float(std[0]), ki=float(std[1]), ti=float(std[2]), theta=theta)
