"""Batch closed-loop simulation: the loop the nodes run (reference → PI → twin → noisy yaw rate), vectorised.

Per sample k: y_k = C x_k, y_meas,k = y_k + n_k, e_k = r_k − y_meas,k, u_k = PI(e_k) (+ dither d_k),
x_{k+1} = A x_k + B u_k. The same `pi_update` and `advance` as `PIController` and `Twin` step it, so a
node graph in lock-step reproduces this sample for sample.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pi import DEFAULT_STEER_LIMIT_RAD, pi_update, validate_gains
from .vehicle import advance

__all__ = ["ClosedLoopRun", "simulate_closed_loop"]


@dataclass(frozen=True)
class ClosedLoopRun:
    """Shape: every array is (M, N)."""

    u: np.ndarray          # applied steer [rad]
    y: np.ndarray          # measured yaw rate [rad/s]
    y_clean: np.ndarray    # true yaw rate [rad/s]


def simulate_closed_loop(a: np.ndarray, b: np.ndarray, reference: np.ndarray, kp, ti, ts_s: float,
                         noise: np.ndarray | None = None, dither: np.ndarray | None = None,
                         steer_limit_rad: float = DEFAULT_STEER_LIMIT_RAD,
                         x0: np.ndarray | None = None) -> ClosedLoopRun:
    """Simulate M loops of N samples; a (M, 2, 2), b (M, 2), reference/noise/dither (M, N), kp/ti (M) or scalar."""
    reference = np.asarray(reference, dtype=float)
    if reference.ndim != 2 or reference.shape[0] != a.shape[0]:
        raise ValueError(f"reference must be (M, N) with M = {a.shape[0]}, got {reference.shape}")
    m, n = reference.shape
    for name, arr in (("noise", noise), ("dither", dither)):
        if arr is not None and np.shape(arr) != (m, n):
            raise ValueError(f"{name} must be {(m, n)}, got {np.shape(arr)}")
    validate_gains(kp, ti)
    kp = np.broadcast_to(np.asarray(kp, float), (m,))
    ti = np.broadcast_to(np.asarray(ti, float), (m,))
    x = np.zeros((m, 2)) if x0 is None else np.array(x0, dtype=float).reshape(m, 2)
    integ = np.zeros(m)
    e_prev = np.zeros(m)
    u = np.empty((m, n))
    y = np.empty((m, n))
    y_clean = np.empty((m, n))
    for k in range(n):
        y_clean[:, k] = x[:, 1]
        y[:, k] = y_clean[:, k] if noise is None else y_clean[:, k] + noise[:, k]
        e = reference[:, k] - y[:, k]
        u_k, integ = pi_update(integ, e_prev, e, kp, ti, ts_s, steer_limit_rad)
        e_prev = e
        if dither is not None:
            u_k = u_k + dither[:, k]
        u[:, k] = u_k
        x = advance(a, b, x, u_k)
    return ClosedLoopRun(u=u, y=y, y_clean=y_clean)
