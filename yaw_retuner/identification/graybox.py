"""Gray-box identification: output-error (prediction-error) estimate of Θ = (mu, mass_delta) in the known
single-track structure, from Θ0 = (0.7, 150 kg) — what MATLAB's `pem` does on an `idgrey` model.

The model output for a candidate Θ is the twin's response from x0 = 0, computed as the transfer function
N(z)/D(z) of `discrete_matrices` (so the structure is exactly the twin's), filtered with `lfilter`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from ..core.vehicle import NOMINAL, VehicleParams, discrete_matrices

__all__ = ["THETA0", "GrayBoxFit", "twin_transfer_function", "graybox_fit"]

THETA0 = (0.7, 150.0)
_SCALE = np.array([0.1, 100.0])          # typical sizes of mu and mass_delta, for the optimiser


@dataclass(frozen=True)
class GrayBoxFit:
    mu: float
    mass_delta: float
    rms_residual: float
    evaluations: int
    converged: bool


def twin_transfer_function(mu: float, mass_delta: float, params: VehicleParams = NOMINAL):
    """(b, a) in powers of z^-1 with y = b/a u: b = [0, n1, n0], a = [1, d1, d0] (one-sample delay)."""
    a_m, b_m = discrete_matrices(mu, mass_delta, params)
    a11, a12, a21, a22 = a_m[0, 0], a_m[0, 1], a_m[1, 0], a_m[1, 1]
    return (np.array([0.0, b_m[1], a21 * b_m[0] - a11 * b_m[1]]),
            np.array([1.0, -(a11 + a22), a11 * a22 - a12 * a21]))


def graybox_fit(u: np.ndarray, y: np.ndarray, theta0: tuple[float, float] = THETA0,
                params: VehicleParams = NOMINAL, estimate_x0: bool = False) -> GrayBoxFit:
    """Minimise sum (y − ŷ(Θ))² over Θ (trust-region reflective least squares), bounded to the twin's
    domain: 0.02 ≤ mu ≤ 5, 0 ≤ mass_delta ≤ 5000 kg.

    E1 windows start from rest (x0 = 0). Closed-loop windows cut from a running loop do not: with
    `estimate_x0` the initial state is estimated too, by variable projection — for each Θ the free
    response (spanned by two solutions of the homogeneous difference equation) is fitted linearly.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(y)
    impulses = np.zeros((2, n))
    impulses[0, 0] = impulses[1, 1] = 1.0

    def residual(th: np.ndarray) -> np.ndarray:
        b, a = twin_transfer_function(th[0], th[1], params)
        r = y - lfilter(b, a, u)
        if estimate_x0:
            free = lfilter([1.0], a, impulses, axis=1).T           # (N, 2)
            coef, *_ = np.linalg.lstsq(free, r, rcond=None)
            r = r - free @ coef
        return r

    lower = [0.02, 0.0]
    upper = [5.0, 5000.0]
    sol = least_squares(residual, np.asarray(theta0, float), x_scale=_SCALE, bounds=(lower, upper),
                        method="trf", xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=200)
    return GrayBoxFit(mu=float(sol.x[0]), mass_delta=float(sol.x[1]),
                      rms_residual=float(np.sqrt(np.mean(sol.fun ** 2))), evaluations=int(sol.nfev),
                      converged=bool(sol.success))
