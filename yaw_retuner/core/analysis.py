"""What a pair of PI gains achieves on a plant: gain crossover, phase margin, closed-loop stability.

Used to report the rule's result, to score estimated gains on the true plant (the paper's Fig. 6), and
checked against python-control in the tests. Vectorised over a batch of plants and gains.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .pi import pi_frequency_response
from .vehicle import frequency_response

__all__ = ["LoopMargins", "loop_margins", "closed_loop_poles"]


@dataclass(frozen=True)
class LoopMargins:
    """Phase margin [deg] at the gain crossover [Hz] with the smallest margin; NaN where |L| never
    crosses 1. `stable` is closed-loop stability from the poles."""

    phase_margin_deg: np.ndarray
    crossover_hz: np.ndarray
    stable: np.ndarray


def _loop(kp, ti, a, b, omega, ts_s):
    return pi_frequency_response(kp, ti, omega, ts_s) * frequency_response(a, b, omega, ts_s)


def closed_loop_poles(kp, ti, a: np.ndarray, b: np.ndarray, ts_s: float) -> np.ndarray:
    """Poles (..., 3) of the loop Tustin PI + twin, from (z−1)D(z) + kp((1+α)z + α−1)N(z), α = Ts/(2Ti)."""
    kp, ti = np.asarray(kp, float), np.asarray(ti, float)
    a11, a12, a21, a22 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
    d1, d0 = -(a11 + a22), a11 * a22 - a12 * a21
    n1, n0 = b[..., 1], a21 * b[..., 0] - a11 * b[..., 1]
    al = ts_s / (2.0 * ti)
    c2 = d1 - 1.0 + kp * (1 + al) * n1
    c1 = d0 - d1 + kp * ((1 + al) * n0 + (al - 1) * n1)
    c0 = -d0 + kp * (al - 1) * n0
    c2, c1, c0 = np.broadcast_arrays(c2, c1, c0)
    comp = np.zeros(c2.shape + (3, 3))
    comp[..., 0, :] = np.stack([-c2, -c1, -c0], axis=-1)
    comp[..., 1, 0] = 1.0
    comp[..., 2, 1] = 1.0
    return np.linalg.eigvals(comp)


def loop_margins(kp, ti, a: np.ndarray, b: np.ndarray, ts_s: float, grid_points: int = 2000) -> LoopMargins:
    """Gain crossover and phase margin of C(kp, Ti)·P up to Nyquist, like `control.margin`.

    A log grid brackets every crossing of |L| = 1; bisection refines each to ~1e-12 relative.
    """
    kp, ti = np.broadcast_arrays(np.asarray(kp, float), np.asarray(ti, float))
    shape = np.broadcast_shapes(kp.shape, a.shape[:-2])
    kp, ti = np.broadcast_to(kp, shape).ravel(), np.broadcast_to(ti, shape).ravel()
    a = np.broadcast_to(a, shape + (2, 2)).reshape(-1, 2, 2)
    b = np.broadcast_to(b, shape + (2,)).reshape(-1, 2)
    nyq = math.pi / ts_s
    grid = np.geomspace(1e-3, nyq * (1 - 1e-9), grid_points)
    mag = np.log(np.abs(_loop(kp[:, None], ti[:, None], a[:, None], b[:, None], grid[None, :], ts_s)))
    rows, cols = np.nonzero(np.sign(mag[:, :-1]) != np.sign(mag[:, 1:]))
    lo, hi = np.log(grid[cols]), np.log(grid[cols + 1])
    sign_lo = np.sign(mag[rows, cols])
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        m = np.log(np.abs(_loop(kp[rows], ti[rows], a[rows], b[rows], np.exp(mid), ts_s)))
        same = np.sign(m) == sign_lo
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    w = np.exp(0.5 * (lo + hi))
    pm = np.degrees(np.angle(_loop(kp[rows], ti[rows], a[rows], b[rows], w, ts_s))) + 180.0
    pm = np.where(pm > 180.0, pm - 360.0, pm)
    n = kp.size
    best_pm = np.full(n, np.nan)
    best_w = np.full(n, np.nan)
    order = np.argsort(-np.abs(pm))           # write largest |pm| first so the smallest wins
    best_pm[rows[order]] = pm[order]
    best_w[rows[order]] = w[order]
    stable = np.max(np.abs(closed_loop_poles(kp, ti, a, b, ts_s)), axis=-1) < 1.0
    return LoopMargins(phase_margin_deg=best_pm.reshape(shape)[()],
                       crossover_hz=(best_w / (2 * math.pi)).reshape(shape)[()],
                       stable=stable.reshape(shape)[()])
