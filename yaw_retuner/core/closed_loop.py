"""Batch closed-loop simulation: the loop the nodes run (reference → PI → twin → noisy yaw rate), vectorised.

Per sample k: y_k = C x_k, y_meas,k = y_k + n_k, e_k = r_k − y_meas,k, u_k = PI(e_k) (+ dither d_k),
x_{k+1} = A x_k + B u_k. The same `pi_update` and plant step as `PIController` and the plant node use, so a
node graph in lock-step reproduces this sample for sample. Any plant with `measured()` and `step(u)` runs
in it: the paper's twin (E2) or cars of the real-car family (E3).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .pi import DEFAULT_STEER_LIMIT_RAD, pi_update, validate_gains

__all__ = ["ClosedLoopRun", "Plant", "run_open_loop", "run_closed_loop"]


@dataclass(frozen=True)
class ClosedLoopRun:
    """Shape: every array is (M, N)."""

    u: np.ndarray          # applied steer [rad]
    y: np.ndarray          # measured yaw rate [rad/s]
    y_clean: np.ndarray    # the sensor's reading without noise [rad/s] (the true yaw rate d samples ago)
    yaw_rate: np.ndarray | None = None     # the true yaw rate r(t_k) [rad/s]


class Plant(Protocol):
    """What the loop needs of M plants: the noise-free reading before u_k, then a step under u_k."""

    def measured(self) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> None: ...

    @property
    def yaw_rate(self) -> np.ndarray: ...


def run_open_loop(plant: Plant, u: np.ndarray) -> np.ndarray:
    """The noise-free readings (M, N) of M plants under the steer u (M, N): y_k before u_k is applied."""
    u = np.asarray(u, dtype=float)
    m = plant.measured().shape[0]
    if u.ndim != 2 or u.shape[0] != m:
        raise ValueError(f"u must be (M, N) with M = {m}, got {u.shape}")
    y = np.empty(u.shape)
    for k in range(u.shape[1]):
        y[:, k] = plant.measured()
        plant.step(u[:, k])
    return y


def run_closed_loop(plant: Plant, reference: np.ndarray, kp, ti, ts_s: float, noise: np.ndarray | None = None,
                    dither: np.ndarray | None = None, steer_limit_rad: float = DEFAULT_STEER_LIMIT_RAD,
                    record_yaw_rate: bool = True) -> ClosedLoopRun:
    """M loops of N samples around any `Plant` (the twin, or `car.Cars` of the real-car family)."""
    reference = np.asarray(reference, dtype=float)
    if reference.ndim != 2:
        raise ValueError(f"reference must be (M, N), got {reference.shape}")
    m, n = reference.shape
    if plant.measured().shape != (m,):
        raise ValueError(f"reference must be (M, N) with M = {plant.measured().shape[0]}, got {reference.shape}")
    for name, arr in (("noise", noise), ("dither", dither)):
        if arr is not None and np.shape(arr) != (m, n):
            raise ValueError(f"{name} must be {(m, n)}, got {np.shape(arr)}")
    validate_gains(kp, ti)
    kp = np.broadcast_to(np.asarray(kp, float), (m,))
    ti = np.broadcast_to(np.asarray(ti, float), (m,))
    integ = np.zeros(m)
    e_prev = np.zeros(m)
    u = np.empty((m, n))
    y = np.empty((m, n))
    y_clean = np.empty((m, n))
    r_true = np.empty((m, n)) if record_yaw_rate else None
    for k in range(n):
        y_clean[:, k] = plant.measured()
        if r_true is not None:
            r_true[:, k] = plant.yaw_rate
        y[:, k] = y_clean[:, k] if noise is None else y_clean[:, k] + noise[:, k]
        e = reference[:, k] - y[:, k]
        u_k, integ = pi_update(integ, e_prev, e, kp, ti, ts_s, steer_limit_rad)
        e_prev = e
        if dither is not None:
            u_k = u_k + dither[:, k]
        u[:, k] = u_k
        plant.step(u_k)
    return ClosedLoopRun(u=u, y=y, y_clean=y_clean, yaw_rate=r_true)
