"""Gray-box identification: output-error (prediction-error) estimate of Θ = (mu, mass_delta) in the known
single-track structure, from Θ0 = (0.7, 150 kg) — what MATLAB's `pem` does on an `idgrey` model.

The model output for a candidate Θ is the twin's response from x0 = 0, computed as the transfer function
N(z)/D(z) of `discrete_matrices` (`twin_polynomials`: the structure is exactly the twin's), filtered with `lfilter`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from ..core.vehicle import NOMINAL, VehicleParams, discrete_matrices, twin_polynomials

__all__ = ["THETA0", "GrayBoxFit", "twin_transfer_function", "output_error", "output_errors", "graybox_fit",
           "CarGrayBoxFit", "CAR_THETA0", "car_graybox_fit"]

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
    return twin_polynomials(*discrete_matrices(mu, mass_delta, params))


def unit_impulses(n: int) -> np.ndarray:
    impulses = np.zeros((2, n))
    impulses[0, 0] = impulses[1, 1] = 1.0
    return impulses


def output_error(u: np.ndarray, y: np.ndarray, mu: float, mass_delta: float, params: VehicleParams = NOMINAL,
                 estimate_x0: bool = True, impulses: np.ndarray | None = None) -> np.ndarray:
    """y − ŷ(Θ): the twin's response to u, with the initial state fitted (variable projection: the free
    response, spanned by two solutions of the homogeneous difference equation, fitted linearly)."""
    return output_errors(u, y, np.array([mu], float), np.array([mass_delta], float), params, estimate_x0,
                         impulses)[0]


def output_errors(u: np.ndarray, y: np.ndarray, mu: np.ndarray, mass_delta: np.ndarray,
                  params: VehicleParams = NOMINAL, estimate_x0: bool = True,
                  impulses: np.ndarray | None = None, matrices=None) -> np.ndarray:
    """`output_error` at K candidates Θ at once (K, N): the matrices of all in one call (`matrices`: a
    `TwinMatrices` of `params`, faster), the free response fitted by its 2×2 normal equations (what makes
    the tuner's check cheap enough to run on every window)."""
    mu, mass_delta = np.asarray(mu, float), np.asarray(mass_delta, float)
    num, den = twin_polynomials(*(matrices(mu, mass_delta) if matrices is not None
                                  else discrete_matrices(mu, mass_delta, params)))
    imp = unit_impulses(len(y)) if impulses is None and estimate_x0 else impulses
    out = np.empty((len(num), len(y)))
    for k in range(len(num)):
        r = y - lfilter(num[k], den[k], u)
        if estimate_x0:
            f = np.empty((2, len(y)))                               # the free responses to imp's two impulses
            f[0] = lfilter([1.0], den[k], imp[0])
            if imp[1, 0] == 0 and imp[1, 1] == 1:                   # the second a shift of the first (LTI)
                f[1, 0], f[1, 1:] = 0.0, f[0, :-1]
            else:
                f[1] = lfilter([1.0], den[k], imp[1])
            g00, g01, g11 = f[0] @ f[0], f[0] @ f[1], f[1] @ f[1]
            h0, h1 = f[0] @ r, f[1] @ r
            det = g00 * g11 - g01 * g01
            if det > 1e-12 * g00 * g11:
                r = r - ((g11 * h0 - g01 * h1) / det) * f[0] - ((g00 * h1 - g01 * h0) / det) * f[1]
            else:                                                    # degenerate basis: least squares
                coef, *_ = np.linalg.lstsq(f.T, r, rcond=None)
                r = r - f.T @ coef
        out[k] = r
    return out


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
    impulses = unit_impulses(len(y))

    def residual(th: np.ndarray) -> np.ndarray:
        return output_error(u, y, th[0], th[1], params, estimate_x0, impulses)

    lower = [0.02, 0.0]
    upper = [5.0, 5000.0]
    sol = least_squares(residual, np.asarray(theta0, float), x_scale=_SCALE, bounds=(lower, upper),
                        method="trf", xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=200)
    return GrayBoxFit(mu=float(sol.x[0]), mass_delta=float(sol.x[1]),
                      rms_residual=float(np.sqrt(np.mean(sol.fun ** 2))), evaluations=int(sol.nfev),
                      converged=bool(sol.success))


@dataclass(frozen=True)
class CarGrayBoxFit:
    """The extended gray-box estimate of a car of the family at its known speed."""

    mu: float
    mass_delta: float
    actuator_lag: float          # s
    sensor_delay: int            # samples
    rms_residual: float
    evaluations: int
    converged: bool


_CAR_SCALE = np.array([0.1, 100.0, 0.01])
CAR_THETA0 = (0.7, 150.0, 0.015)


def car_graybox_fit(u: np.ndarray, y: np.ndarray, speed: float, delays=(0, 1, 2), theta0=CAR_THETA0,
                    params: VehicleParams = NOMINAL) -> CarGrayBoxFit:
    """Output-error fit of (μ, ΔM, τ) of the sampled continuous car at the known speed, for each latency d in
    `delays` (d is discrete: each is fitted and the best kept), with the initial state of the window estimated
    by variable projection (every initial state of the filter z^−d N/D is a linear term).

    Bounds: 0.02 ≤ μ ≤ 5, 0 ≤ ΔM ≤ 5000 kg, 0 ≤ τ ≤ 0.1 s. The model is the linear car (for Pacejka tyres,
    its zero-slip linearisation, which plausible driving keeps it near).
    """
    from ..core.car import Plants, transfer_functions
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(y)
    best = None
    for d in delays:
        order = 3 + d
        basis = np.eye(order)

        def model(th, d=d, order=order, basis=basis):
            tf = transfer_functions(Plants.make(th[0], th[1], speed, th[2], d), params)
            b = np.concatenate([np.zeros(d), tf.num[0]])
            a = np.concatenate([tf.den[0], np.zeros(d)])
            free = np.stack([lfilter(b, a, np.zeros(n), zi=basis[j])[0] for j in range(order)], axis=1)
            return lfilter(b, a, u), free

        def residual(th):
            yhat, free = model(th)
            r = y - yhat
            coef, *_ = np.linalg.lstsq(free, r, rcond=None)
            return r - free @ coef

        sol = least_squares(residual, np.asarray(theta0, float), x_scale=_CAR_SCALE,
                            bounds=([0.02, 0.0, 0.0], [5.0, 5000.0, 0.1]), method="trf", xtol=1e-10, ftol=1e-12,
                            gtol=1e-12, max_nfev=200)
        fit = CarGrayBoxFit(mu=float(sol.x[0]), mass_delta=float(sol.x[1]), actuator_lag=float(sol.x[2]),
                            sensor_delay=int(d), rms_residual=float(np.sqrt(np.mean(sol.fun ** 2))),
                            evaluations=int(sol.nfev), converged=bool(sol.success))
        if best is None or fit.rms_residual < best.rms_residual:
            best = fit
    return best
