"""What a pair of PI gains achieves on a plant: gain crossover, phase margin, closed-loop stability.

Used to report the rule's result, to score estimated gains on the true plant (the paper's Fig. 6), and
checked against python-control in the tests. Vectorised over a batch of plants and gains.
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .car import TransferFunctions, twin_transfer_functions
from .pi import pi_frequency_response, pi_frequency_response_scalar
from .vehicle import twin_polynomials

__all__ = ["LoopMargins", "loop_margins", "loop_margins_tf", "closed_loop_poles", "closed_loop_poles_tf",
           "twin_transfer_functions", "twin_loop_margin"]


@dataclass(frozen=True)
class LoopMargins:
    """Phase margin [deg] at the gain crossover [Hz] with the smallest margin; NaN where |L| never
    crosses 1. `stable` is closed-loop stability from the poles."""

    phase_margin_deg: np.ndarray
    crossover_hz: np.ndarray
    stable: np.ndarray
    crossovers: np.ndarray | None = None     # how many gain crossovers the loop has (a fast car can have several)
    crossings: tuple | None = None           # every crossover: (plant index, frequency [Hz], phase margin [deg])


def closed_loop_poles(kp, ti, a: np.ndarray, b: np.ndarray, ts_s: float) -> np.ndarray:
    """Poles (..., 3) of the loop Tustin PI + twin, from (z−1)D(z) + kp((1+α)z + α−1)N(z), α = Ts/(2Ti)."""
    kp, ti = np.asarray(kp, float), np.asarray(ti, float)
    num, den = twin_polynomials(a, b)
    d1, d0, n1, n0 = den[..., 1], den[..., 2], num[..., 1], num[..., 2]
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


def closed_loop_poles_tf(kp, ti, tf: TransferFunctions) -> np.ndarray:
    """Poles (M, 4 + max d) of Tustin PI + z^−d N/D: roots of (z−1) D z^d + kp((1+α)z + α−1) N, α = Ts/(2Ti)
    (plants with a shorter delay get extra roots at 0)."""
    kp, ti = np.broadcast_to(np.asarray(kp, float), (len(tf),)), np.broadcast_to(np.asarray(ti, float), (len(tf),))
    dmax = int(tf.delay.max()) if len(tf) else 0
    n = 5 + dmax
    al = tf.ts_s / (2.0 * ti)
    ones = np.ones(len(tf))
    dz = _polymul(np.stack([ones, -ones], axis=-1), tf.den)                        # (z−1) D, degree 4
    pi = _polymul(np.stack([kp * (1.0 + al), kp * (al - 1.0)], axis=-1), tf.num)   # degree ≤ 4 (leading 0)
    char = np.zeros((len(tf), n))
    for d in np.unique(tf.delay):                                                 # (z−1) D z^d + PI·N, padded
        rows = tf.delay == d
        char[rows, :5] = dz[rows]
        char[rows, 5 + d - pi.shape[1]:5 + d] += pi[rows]
    comp = np.zeros((len(tf), n - 1, n - 1))
    comp[:, 0, :] = -char[:, 1:] / char[:, :1]
    comp[:, np.arange(1, n - 1), np.arange(n - 2)] = 1.0
    return np.linalg.eigvals(comp)


def _polymul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise product of polynomials (M, p) · (M, q) → (M, p + q − 1), descending powers."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i:i + b.shape[1]] += a[:, i:i + 1] * b
    return out


def loop_margins_tf(kp, ti, tf: TransferFunctions, grid_points: int = 2000) -> LoopMargins:
    """Phase margin at every gain crossover of C(kp, Ti)·P up to Nyquist, like `control.stability_margins`
    with returnall; reports the crossover with the smallest margin, the number of crossovers and stability.

    A log grid brackets every crossing of |L| = 1; bisection refines each to ~1e-12 relative.
    """
    kp, ti = np.broadcast_arrays(np.asarray(kp, float), np.asarray(ti, float))
    shape = kp.shape if kp.ndim else (len(tf),)
    kp, ti = np.broadcast_to(kp, (len(tf),)), np.broadcast_to(ti, (len(tf),))
    ts_s = tf.ts_s

    def loop(rows, w):
        return pi_frequency_response(kp[rows], ti[rows], w, ts_s) * tf.response(w, index=rows)

    nyq = math.pi / ts_s
    grid = np.geomspace(1e-3, nyq * (1 - 1e-9), grid_points)
    every = np.arange(len(tf))
    mag = np.log(np.abs(loop(every[:, None], grid[None, :])))
    rows, cols = np.nonzero(np.sign(mag[:, :-1]) != np.sign(mag[:, 1:]))
    lo, hi = np.log(grid[cols]), np.log(grid[cols + 1])
    sign_lo = np.sign(mag[rows, cols])
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        m = np.log(np.abs(loop(rows, np.exp(mid))))
        same = np.sign(m) == sign_lo
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    w = np.exp(0.5 * (lo + hi))
    pm = np.degrees(np.angle(loop(rows, w))) + 180.0
    pm = np.where(pm > 180.0, pm - 360.0, pm)
    n = len(tf)
    best_pm = np.full(n, np.nan)
    best_w = np.full(n, np.nan)
    order = np.argsort(-np.abs(pm))           # write largest |pm| first so the smallest wins
    best_pm[rows[order]] = pm[order]
    best_w[rows[order]] = w[order]
    stable = np.max(np.abs(closed_loop_poles_tf(kp, ti, tf)), axis=-1) < 1.0
    count = np.bincount(rows, minlength=n)
    return LoopMargins(phase_margin_deg=best_pm.reshape(shape)[()],
                       crossover_hz=(best_w / (2 * math.pi)).reshape(shape)[()],
                       stable=stable.reshape(shape)[()], crossovers=count.reshape(shape)[()],
                       crossings=(rows, w / (2 * math.pi), pm))


def loop_margins(kp, ti, a: np.ndarray, b: np.ndarray, ts_s: float, grid_points: int = 2000) -> LoopMargins:
    """`loop_margins_tf` for the paper's two-state twin (a, b) of any batch shape broadcasting with the gains."""
    kp, ti = np.broadcast_arrays(np.asarray(kp, float), np.asarray(ti, float))
    shape = np.broadcast_shapes(kp.shape, a.shape[:-2])
    a = np.broadcast_to(a, shape + (2, 2)).reshape(-1, 2, 2)
    b = np.broadcast_to(b, shape + (2,)).reshape(-1, 2)
    res = loop_margins_tf(np.broadcast_to(kp, shape).ravel(), np.broadcast_to(ti, shape).ravel(),
                          twin_transfer_functions(a, b, ts_s), grid_points)
    return LoopMargins(*(np.asarray(v).reshape(shape)[()] for v in
                         (res.phase_margin_deg, res.crossover_hz, res.stable, res.crossovers)))


@lru_cache(maxsize=8)
def _log_grid(ts_s: float, points: int) -> np.ndarray:
    return np.log(np.geomspace(1e-3, math.pi / ts_s * (1 - 1e-9), points))


def twin_loop_margin(kp: float, ti: float, a: np.ndarray, b: np.ndarray, ts_s: float, points: int = 128,
                     iterations: int = 30) -> tuple[float, float]:
    """(phase margin [deg], crossover [Hz]) of the PI on one two-state twin, at the crossover with the smallest
    margin; (NaN, NaN) if |L| never crosses 1. The tuner's check before apply, so it is cheap: the loop of
    `loop_margins` on a coarser grid (NumPy), each crossing refined by regula falsi (Illinois) in log ω in plain
    floats; it meets python-control's margins to 1e-3 deg (test_trust)."""
    (_, n1, n0), (_, d1, d0) = (tuple(float(v) for v in c) for c in twin_polynomials(a, b))
    x = _log_grid(float(ts_s), int(points))
    w = np.exp(x)
    z = np.exp(1j * w * ts_s)
    f = np.log(np.abs(pi_frequency_response(kp, ti, w, ts_s) * (n1 * z + n0) / ((z + d1) * z + d0)))

    def loop(omega: float) -> complex:       # the same C · N/D at one ω
        zz = cmath.exp(1j * omega * ts_s)
        return pi_frequency_response_scalar(kp, ti, omega, ts_s) * (n1 * zz + n0) / ((zz + d1) * zz + d0)

    best = (math.nan, math.nan)
    for c in np.flatnonzero(np.sign(f[:-1]) != np.sign(f[1:])):
        lo, hi, flo, fhi = float(x[c]), float(x[c + 1]), float(f[c]), float(f[c + 1])
        side = 0
        for _ in range(iterations):
            if hi - lo < 1e-12:
                break
            mid = hi - fhi * (hi - lo) / (fhi - flo)
            fm = math.log(abs(loop(math.exp(mid))))
            if (fm > 0) == (flo > 0):
                lo, flo = mid, fm
                if side == 1:
                    fhi /= 2          # Illinois: the end that stays twice has its value halved
                side = 1
            else:
                hi, fhi = mid, fm
                if side == -1:
                    flo /= 2
                side = -1
            if fm == 0.0:
                break
        omega = math.exp(lo if abs(flo) < abs(fhi) else hi)
        pm = math.degrees(cmath.phase(loop(omega))) + 180.0
        pm = pm - 360.0 if pm > 180.0 else pm
        if math.isnan(best[0]) or abs(pm) < abs(best[0]):
            best = (pm, omega / (2 * math.pi))
    return best
