"""Gray-box identification: output-error (prediction-error) estimate of Θ = (mu, mass_delta) in the known
single-track structure, from Θ0 = (0.7, 150 kg) — what MATLAB's `pem` does on an `idgrey` model.

The model output for a candidate Θ is the twin's response from x0 = 0, computed as the transfer function
N(z)/D(z) of `discrete_matrices` (`twin_polynomials`: the structure is exactly the twin's), filtered with `lfilter`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from ..core.vehicle import NOMINAL, VehicleParams, discrete_matrices, twin_polynomials
from .pacejka import PacejkaCar, pacejka_residual

__all__ = ["THETA0", "GrayBoxFit", "twin_transfer_function", "output_error", "output_errors", "graybox_fit",
           "CarGrayBoxFit", "CAR_THETA0", "CAR_BOUNDS", "CAR_STEPS", "car_residuals", "car_residual", "car_refine",
           "CarPoint", "car_point", "car_points", "car_step", "car_lm", "car_lm_latencies", "CAR_TYRES",
           "PACEJKA_STEPS", "fixed_jacobian_steps", "choose_tyres", "car_graybox_fit"]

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
    # car_refine: (3, 3) covariance of (μ, ΔM, τ), σ̂² (JᵀJ)⁻¹ with σ̂ the residual's rms (zero rows and
    # columns for a parameter held fixed, or a lag the fit holds at 0)
    cov: np.ndarray | None = None
    tyre: str = "linear"          # car_refine: the tyre model whose fit is kept
    # car_refine with both tyre models fitted: the log-likelihood ratio of the Pacejka car's fit against the
    # linear car's, (N/2) log(cost_linear / cost_pacejka) (σ unknown); > 0 favours Pacejka tyres
    tyre_log_ratio: float | None = None


_CAR_SCALE = np.array([0.1, 100.0, 0.01])
CAR_THETA0 = (0.7, 150.0, 0.015)


CAR_BOUNDS = (np.array([0.02, 0.0, 0.0]), np.array([5.0, 5000.0, 0.1]))     # μ, ΔM [kg], τ [s]


START_MUS = np.linspace(0.3, 1.1, 9)       # the friction values `friction_start` chooses among (with its own)


def friction_start(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, theta0,
                   params: VehicleParams = NOMINAL, mus=None) -> tuple[float, float, float]:
    """The start of a fit on a car the estimate Θ0 = (μ, ΔM, τ) was not made for (a network of another car):
    the one of START_MUS and Θ0's own μ, at Θ0's ΔM and τ, whose linear car leaves the window the least
    residual, in one batched call. A network's μ is the μ of its own car, which another car's window may put
    too far for a few Levenberg-Marquardt steps (measured: docs/vehicles.md)."""
    lo, hi = CAR_BOUNDS
    mu0, dm, lag = float(np.clip(theta0[0], lo[0], hi[0])), float(np.clip(theta0[1], lo[1], hi[1])), float(theta0[2])
    mus = np.append(START_MUS if mus is None else np.asarray(mus, float), mu0)
    pts = np.column_stack([mus, np.full(len(mus), dm), np.full(len(mus), lag)])
    cost = np.sum(car_residuals(u, y, speed, sensor_delay, pts, params) ** 2, axis=1)
    return float(mus[int(np.argmin(cost))]), dm, lag


def car_residuals(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, thetas,
                  params: VehicleParams = NOMINAL) -> np.ndarray:
    """(K, N): y minus the sampled linear car's response to u at each Θ = (μ, ΔM, τ) of `thetas` (K, 3), at
    the known speed and latency d, with the window's initial state projected out (variable projection: each
    initial state of the filter z^−d N/D is a linear term, fitted by least squares). The K cars are sampled in
    one call. Zero for the noise-free reading of a linear car in the family."""
    th = np.atleast_2d(np.asarray(thetas, dtype=float))
    return _residuals_of(u, y, _sampled_cars(th, speed, int(sensor_delay), params), int(sensor_delay))


def _sampled_cars(th: np.ndarray, speed: float, d, params: VehicleParams):
    from ..core.car import Plants, transfer_functions
    return transfer_functions(Plants.make(th[:, 0], th[:, 1], speed, th[:, 2], d), params)


def _residuals_of(u, y, tf, d: int, bases=None) -> np.ndarray:
    """`car_residuals` of sampled cars `tf` (their transfer functions) with latency d; `bases` the cars' free
    responses' orthonormal bases for this window length (`_free_bases`), computed here where not given."""
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    q = _free_bases(tf, d, len(y)) if bases is None else bases
    out = np.empty((len(tf.num), len(y)))
    for k in range(len(tf.num)):
        out[k] = y - lfilter(np.concatenate([np.zeros(d), tf.num[k]]), np.concatenate([tf.den[k], np.zeros(d)]), u)
    coef = np.matmul(out[:, None, :], q)                                           # (K, 1, 3 + d)
    return out - np.matmul(coef, q.transpose(0, 2, 1))[:, 0, :]     # the initial state projected out


def _free_bases(tf, d: int, n: int) -> np.ndarray:
    """(K, N, 3 + d): orthonormal bases of each car's responses to its initial states over N samples (the
    free responses of the filter z^−d N/D, which depend on the car alone, not on the window); a direction
    they do not span (singular value below lstsq's cut-off) is a zero column."""
    order = 3 + d
    impulses = np.zeros((order, n))
    zi = np.eye(order)
    free = np.empty((len(tf.num), n, order))
    for k in range(len(tf.num)):
        b = np.concatenate([np.zeros(d), tf.num[k]])
        a = np.concatenate([tf.den[k], np.zeros(d)])
        free[k] = lfilter(b, a, impulses, axis=1, zi=zi)[0].T
    q, sv, _ = np.linalg.svd(free, full_matrices=False)
    return q * (sv > sv[:, :1] * (np.finfo(float).eps * max(n, order)))[:, None, :]


@dataclass(frozen=True)
class CarPoint:
    """The sampled linear car at Θ and at its forward-difference neighbours in the free parameters (τ free
    unless `lag` held it), at one speed and latency: what an evaluation of the output error and its Jacobian
    on a window filters with. Made once (`car_point`), it serves every window of that car and speed."""

    theta: np.ndarray
    speed: float
    sensor_delay: int
    free: list
    scale: np.ndarray
    cars: object                  # the transfer functions of Θ and its neighbours (core.car.TransferFunctions)
    thetas: np.ndarray            # (len(free) + 1, 3): Θ, then each neighbour
    params: VehicleParams = NOMINAL
    kept: dict = field(default_factory=dict, compare=False)    # what serves every window of a length

    def bases_for(self, n: int) -> np.ndarray:
        """The cars' `_free_bases` for windows of n samples."""
        if ("bases", n) not in self.kept:
            self.kept["bases", n] = _free_bases(self.cars, self.sensor_delay, n)
        return self.kept["bases", n]

    def pacejka_for(self, n: int) -> PacejkaCar:
        """The Pacejka car at Θ for windows of n samples."""
        if ("pacejka", n) not in self.kept:
            self.kept["pacejka", n] = PacejkaCar(self.speed, self.sensor_delay, self.theta, n, self.params)
        return self.kept["pacejka", n]


def car_point(theta, speed: float, sensor_delay: int, lag: float | None = None,
              params: VehicleParams = NOMINAL) -> CarPoint:
    """The `CarPoint` of Θ (clipped to CAR_BOUNDS; `lag` in place of its τ, held)."""
    return car_points([theta], speed, [sensor_delay], lag, params)[0]


def car_points(thetas, speed: float, sensor_delays, lag: float | None = None,
               params: VehicleParams = NOMINAL) -> list[CarPoint]:
    """The `CarPoint`s of several Θ, each at its latency, at one speed: their cars sampled in one call."""
    lo, hi = CAR_BOUNDS
    if lag is not None and not (np.isfinite(lag) and lo[2] <= lag <= hi[2]):
        raise ValueError(f"lag must be in [{lo[2]:g}, {hi[2]:g}] s, got {lag!r}")
    free = [0, 1] if lag is not None else [0, 1, 2]
    k = len(free) + 1
    centres, pts = [], []
    for theta in thetas:
        theta = np.clip(np.asarray(theta, dtype=float), lo, hi)
        if lag is not None:
            theta[2] = lag
        cars = np.repeat(theta[None], k, axis=0)
        for i, j in enumerate(free):
            cars[i + 1, j] += CAR_STEPS[j]
        centres.append(theta)
        pts.append(cars)
    delays = [int(d) for d in sensor_delays]
    tf = _sampled_cars(np.vstack(pts), speed, np.repeat(delays, k), params)
    return [CarPoint(theta, float(speed), d, free, _CAR_SCALE[free], tf.subset(slice(i * k, (i + 1) * k)),
                     pts[i], params) for i, (theta, d) in enumerate(zip(centres, delays))]


def _evaluate(u, y, point: CarPoint, lag_prior) -> tuple[np.ndarray, np.ndarray]:
    """(r, Jacobian of r in the scaled free parameters) at the point's Θ on the window, the prior's row last."""
    res = np.hstack([_residuals_of(u, y, point.cars, point.sensor_delay, point.bases_for(len(y))),
                     _lag_prior_row(point.thetas, lag_prior)])
    jac = (res[1:] - res[0]).T / CAR_STEPS[point.free] * point.scale      # (N, free), scaled parameters
    return res[0], jac


def car_residual(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, theta,
                 params: VehicleParams = NOMINAL) -> np.ndarray:
    """`car_residuals` at one Θ (N,)."""
    return car_residuals(u, y, speed, sensor_delay, np.asarray(theta, float)[None], params)[0]


CAR_STEPS = np.array([1e-4, 0.05, 1e-6])     # forward-difference steps of μ, ΔM [kg], τ [s]
# fixed-Jacobian steps of the tyre models from the linear car's fit: one reaches what two and three do (kp 0.53 %,
# ki 0.41 % rms on 150 Pacejka windows of the family, the actuator told)
PACEJKA_STEPS = 1


def _bounded_step(h: np.ndarray, g: np.ndarray, lam: float, x: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray) -> np.ndarray:
    """The damped Gauss-Newton step (scaled parameters) of gradient g and Gauss-Newton matrix h on the box
    [lo, hi]: a parameter at a bound is held there when the gradient, or the step solved without it held,
    points out of the box, and the step is solved again on the others (projected Newton with an active set).
    Clipping the joint step instead moves the free ones by what was computed for a move of the held ones too:
    at a corner of the family (no actuator lag, no load) that stopped μ 4 % short of the fit."""
    n = len(g)
    if ((x > lo) & (x < hi)).all():                    # the usual case, inside the box: nothing held, one solve
        return np.linalg.solve(h + lam * np.diag(np.diag(h)) + 1e-12 * np.eye(n), -g)
    held = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
    step = np.zeros(n)
    while not held.all():
        f = ~held
        hf = h[np.ix_(f, f)]
        step[:] = 0.0
        step[f] = np.linalg.solve(hf + lam * np.diag(np.diag(hf)) + 1e-12 * np.eye(int(f.sum())), -g[f])
        out = f & (((x <= lo) & (step < 0)) | ((x >= hi) & (step > 0)))
        if not out.any():
            return step
        held |= out
    return np.zeros(n)


def _lag_prior_row(theta: np.ndarray, prior) -> np.ndarray:
    """The prior on τ as one more residual: (τ − τ̂)·σ/σ_τ, in the output's units (prior = (τ̂, σ_τ, σ))."""
    if prior is None:
        return np.zeros((len(theta), 0))
    mean, std, noise = prior
    return ((theta[:, 2] - mean) * (noise / std))[:, None]


def car_lm(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, theta0, lag: float | None = None,
           iterations: int = 3, params: VehicleParams = NOMINAL, lag_prior=None):
    """`car_refine`'s Levenberg-Marquardt iterations: (Θ, residual r, Jacobian of r in the scaled free
    parameters, cost rᵀr, evaluations, the last accepted step's largest scaled move, the free indices, their
    scales). `lag_prior` (τ̂, σ_τ, σ): τ free with a Gaussian prior, a last row of r (and of the Jacobian)."""
    if lag is not None and lag_prior is not None:
        raise ValueError("lag fixes τ and lag_prior frees it: give one")
    if lag_prior is not None and not (np.isfinite(lag_prior).all() and lag_prior[1] > 0 and lag_prior[2] > 0):
        raise ValueError(f"lag_prior must be (mean, std > 0, noise std > 0), got {lag_prior!r}")
    return car_lm_latencies(u, y, speed, [sensor_delay], [theta0], lag, iterations, params, lag_prior)[0]


def car_lm_latencies(u: np.ndarray, y: np.ndarray, speed: float, sensor_delays, thetas0, lag: float | None = None,
                     iterations: int = 3, params: VehicleParams = NOMINAL, lag_prior=None) -> list[tuple]:
    """`car_lm` of one window at several latencies, each from its own start Θ0: each fit's iterations are
    `car_lm`'s (its own damping, its own accepted steps), the cars of all of them sampled in one call per
    iteration. A list of `car_lm`'s returns, one per latency."""
    if not (isinstance(iterations, int) and iterations >= 0):
        raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
    lo, hi = CAR_BOUNDS
    points = car_points(thetas0, speed, sensor_delays, lag, params)
    free, scale = points[0].free, points[0].scale
    fits = []
    for p in points:
        r, jac = _evaluate(u, y, p, lag_prior)
        fits.append(_LMFit(p.theta, r, jac, float(r @ r), 1e-3, len(free) + 1, np.inf))
    for _ in range(iterations):
        cands = []
        for f in fits:
            step = _bounded_step(f.jac.T @ f.jac, f.jac.T @ f.r, f.lam, f.theta[free], lo[free], hi[free]) * scale
            cand = f.theta.copy()
            cand[free] = np.clip(f.theta[free] + step, lo[free], hi[free])
            cands.append(cand)
        for f, cand, p in zip(fits, cands, car_points(cands, speed, sensor_delays, lag, params)):
            rc, jc = _evaluate(u, y, p, lag_prior)
            f.evaluations += len(free) + 1
            if float(rc @ rc) <= f.cost:
                f.moved = float(np.max(np.abs(cand[free] - f.theta[free]) / scale))
                f.theta, f.r, f.jac, f.cost, f.lam = cand, rc, jc, float(rc @ rc), f.lam * 0.1
            else:
                f.lam *= 10.0
    return [(f.theta, f.r, f.jac, f.cost, f.evaluations, f.moved, free, scale) for f in fits]


@dataclass
class _LMFit:
    """One fit's state in `car_lm_latencies`: Θ, its residual, Jacobian and cost, the damping, the evaluations
    so far, the last accepted step's largest scaled move."""

    theta: np.ndarray
    r: np.ndarray
    jac: np.ndarray
    cost: float
    lam: float
    evaluations: int
    moved: float


def fixed_jacobian_steps(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, theta, jac: np.ndarray,
                         free, scale: np.ndarray, iterations: int = PACEJKA_STEPS, params: VehicleParams = NOMINAL,
                         lag_prior=None, tyre: str = "pacejka") -> tuple[np.ndarray, np.ndarray, float, int]:
    """Gauss-Newton steps of the `tyre` car's output error from Θ (the linear car's fit), with the linear car's
    Jacobian `jac` (N, free) in the scaled free parameters: near the fit the tyres' nonlinearity moves the
    residual, not its sensitivities, so one evaluation per step suffices and the fixed point is the Pacejka
    car's (its gradient with the linear Jacobian vanishes where the residual is the noise). The linear car is
    continued the same way, so that both tyre models' fits have had the same steps when they are compared. A
    step that raises the residual is refused. `lag_prior` as `car_lm`'s. Returns (Θ, residual, cost,
    evaluations)."""
    lower, upper = CAR_BOUNDS
    theta = np.array(theta, dtype=float)
    free = list(free)
    model = pacejka_residual if tyre == "pacejka" else car_residual

    def residual(th):
        return np.concatenate([model(u, y, speed, sensor_delay, th, params), _lag_prior_row(th[None], lag_prior)[0]])

    r = residual(theta)
    cost, evaluations = float(r @ r), 1
    h = jac.T @ jac
    for _ in range(iterations):
        step = _bounded_step(h, jac.T @ r, 0.0, theta[free], lower[free], upper[free]) * scale
        if not np.any(step):
            break
        cand = theta.copy()
        cand[free] = np.clip(theta[free] + step, lower[free], upper[free])
        rc = residual(cand)
        evaluations += 1
        if float(rc @ rc) > cost:
            break
        theta, r, cost = cand, rc, float(rc @ rc)
    return theta, r, cost, evaluations


CAR_TYRES = ("linear", "pacejka", "either")


def choose_tyres(u, y, speed: float, sensor_delay: int, theta, r, cost: float, jac, free, scale, tyres: str,
                 iterations: int = PACEJKA_STEPS, params: VehicleParams = NOMINAL, lag_prior=None):
    """The linear car's fit (Θ, r, cost, its Jacobian) continued for the `tyres` asked (CAR_TYRES): unchanged
    for "linear"; `fixed_jacobian_steps` of the Pacejka car for "pacejka"; of both for "either", keeping the one
    with the smaller residual. Returns (Θ, r, cost, the tyre model kept, the log-likelihood ratio of the
    Pacejka fit against the linear (N/2) log(S_linear / S_Pacejka), None for "linear", evaluations)."""
    if tyres not in CAR_TYRES:
        raise ValueError(f"tyres must be one of {', '.join(CAR_TYRES)}, got {tyres!r}")
    if tyres == "linear" or iterations <= 0:
        return theta, r, cost, "linear", None, 0
    models = ("pacejka",) if tyres == "pacejka" else ("linear", "pacejka")
    fits = {t: fixed_jacobian_steps(u, y, speed, sensor_delay, theta, jac, free, scale, iterations, params,
                                    lag_prior, t) for t in models}
    linear_cost = fits["linear"][2] if "linear" in fits else cost
    log_ratio = 0.5 * len(y) * math.log(max(linear_cost, 1e-300) / max(fits["pacejka"][2], 1e-300))
    tyre = "pacejka" if tyres == "pacejka" or log_ratio > 0 else "linear"
    th, res, c, _ = fits[tyre]
    return th, res, c, tyre, log_ratio, sum(f[3] for f in fits.values())


def car_refine(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, theta0, lag: float | None = None,
               iterations: int = 3, params: VehicleParams = NOMINAL, tyres: str = "linear",
               pacejka_iterations: int = PACEJKA_STEPS, lag_prior=None) -> CarGrayBoxFit:
    """A few Levenberg-Marquardt steps of the extended gray-box's output error from a warm start Θ0 = (μ, ΔM,
    τ) (a network's plant estimate): what the tuner of the real-car family runs on each window. `lag` fixes τ
    (the car's measured actuator lag) and leaves (μ, ΔM); the latency d is given. Each step samples the car
    and its forward-difference neighbours in one call; a step that raises the residual is refused and the
    damping raised. Bounds as `car_graybox_fit`'s. `lag_prior` (τ̂, σ_τ, σ) instead of `lag`: τ fitted too, with
    a Gaussian prior (a lag learned to ± σ_τ), whose uncertainty the covariance then carries.

    `tyres` "pacejka": the linear car's fit is continued by `pacejka_iterations` steps of the Pacejka car's
    (`fixed_jacobian_steps`, from the linear fit and with its Jacobian); "either": the linear car's is continued
    by as many, and the tyre model with the smaller residual is kept. In a curve the Pacejka tyre's local
    stiffness is below its zero-slip one, which the linear car's fit then takes for a lower μ; the Pacejka car's
    μ is the zero-slip one. At low lateral acceleration the two fits agree."""
    if tyres not in CAR_TYRES:
        raise ValueError(f"tyres must be one of {', '.join(CAR_TYRES)}, got {tyres!r}")
    theta, r, jac, cost, evaluations, moved, free, scale = car_lm(u, y, speed, sensor_delay, theta0, lag,
                                                                  iterations, params, lag_prior)
    n = len(y)
    theta, r, cost, tyre, log_ratio, used = choose_tyres(u, y, speed, sensor_delay, theta, r, cost, jac, free,
                                                         scale, tyres, pacejka_iterations, params, lag_prior)
    evaluations += used
    return _car_fit(theta, r, jac, free, scale, n, int(sensor_delay), evaluations, moved, tyre, log_ratio, lag_prior)


def car_step(u: np.ndarray, y: np.ndarray, point: CarPoint, tyre: str = "linear", lag_prior=None) -> CarGrayBoxFit:
    """One Gauss-Newton step of `car_refine`'s output error from the point's Θ (a car refined on an earlier
    window of the same car, at this window's speed): one evaluation of the point's cars on the window, no line
    search, no tyre choice. Near the window's own fit one step reaches what `car_refine`'s steps from a
    network's start do (docs/results.md, the warm decision). The residual and the covariance are those at Θ,
    the car evaluated: what that car leaves of this window, which the step lowers by the linearised model.
    `tyre` "pacejka": the residual is the Pacejka car's at Θ, the Jacobian the linear car's (as
    `fixed_jacobian_steps`). `lag_prior` as `car_refine`'s (for a point whose τ is free). The point keeps what
    serves every window (the free responses' bases, the Pacejka car)."""
    if tyre not in ("linear", "pacejka"):
        raise ValueError(f"tyre must be linear or pacejka, got {tyre!r}")
    theta, free, scale, d = point.theta, point.free, point.scale, point.sensor_delay
    r, jac = _evaluate(u, y, point, lag_prior)
    evaluations = len(free) + 1
    if tyre == "pacejka":
        r = np.concatenate([point.pacejka_for(len(y)).residual(u, y), _lag_prior_row(theta[None], lag_prior)[0]])
        evaluations += 1
    lo, hi = CAR_BOUNDS
    step = _bounded_step(jac.T @ jac, jac.T @ r, 0.0, theta[free], lo[free], hi[free]) * scale
    new = theta.copy()
    new[free] = np.clip(theta[free] + step, lo[free], hi[free])
    moved = float(np.max(np.abs(new[free] - theta[free]) / scale))
    return _car_fit(new, r, jac, free, scale, len(y), d, evaluations, moved, tyre, None, lag_prior)


def _car_fit(theta, r, jac, free, scale, n: int, sensor_delay: int, evaluations: int, moved: float, tyre: str,
             log_ratio, lag_prior) -> CarGrayBoxFit:
    """The fit at Θ from its residual r and Jacobian (scaled free parameters): σ̂ the window's own rms residual,
    the covariance σ̂² (JᵀJ)⁻¹ of the parameters the fit moves."""
    sigma2 = float(r[:n] @ r[:n]) / n                  # the window's own residual (without the prior's row)
    # The covariance of the parameters the fit moves. A lag the fit holds at τ = 0 (the gradient pushing it
    # below) is taken as known there, as a told one is: a lag is never negative, and a car without one (a
    # quarter of the family) would otherwise get the prior's or the window's spread on both sides of zero.
    # ΔM keeps its spread at its bound (an interval [0, 0] would not cover a light load).
    lo, _ = CAR_BOUNDS
    k = len(free)                                      # free is (μ, ΔM) or (μ, ΔM, τ)
    if k == 3 and theta[2] <= lo[2] and float(jac[:, 2] @ r) > 0:
        k = 2
    cov = np.zeros((3, 3))
    cov[:k, :k] = sigma2 * _inverse((jac[:, :k].T @ jac[:, :k])) * np.outer(scale[:k], scale[:k])
    if lag_prior is not None and cov[2, 2] > 0:        # a learned lag: its posterior is never negative
        shrink = math.sqrt(_truncated_variance_ratio(float(theta[2]), math.sqrt(cov[2, 2])))
        cov[2, :] *= shrink
        cov[:, 2] *= shrink
    # converged: the last accepted step moved no parameter by more than 1e-3 of its typical size
    return CarGrayBoxFit(mu=float(theta[0]), mass_delta=float(theta[1]), actuator_lag=float(theta[2]),
                         sensor_delay=sensor_delay, rms_residual=float(np.sqrt(sigma2)),
                         evaluations=evaluations, converged=moved < 1e-3, cov=cov, tyre=tyre,
                         tyre_log_ratio=log_ratio)


def _inverse(h: np.ndarray) -> np.ndarray:
    """The inverse of a Gauss-Newton matrix; its pseudo-inverse where it is singular."""
    try:
        inv = np.linalg.inv(h)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(h)
    return inv if np.all(np.isfinite(inv)) else np.linalg.pinv(h)


def _truncated_variance_ratio(mean: float, std: float) -> float:
    """Var / std² of a normal N(mean, std²) truncated to [0, ∞): 1 far from the bound, 1 − 2/π at it. A lag
    fitted with a learned lag's prior near 0 (a quarter of the family has none) has a posterior that stops at
    0; its one-sided spread is what the gains' intervals should carry, not the two-sided one."""
    alpha = -mean / std
    tail = 0.5 * math.erfc(alpha / math.sqrt(2.0))             # P(x > 0)
    if tail < 1e-300:
        return 1.0
    lam = math.exp(-0.5 * alpha * alpha) / math.sqrt(2.0 * math.pi) / tail
    return float(min(max(1.0 + alpha * lam - lam * lam, 0.0), 1.0))


def car_graybox_fit(u: np.ndarray, y: np.ndarray, speed: float, delays=(0, 1, 2), theta0=CAR_THETA0,
                    params: VehicleParams = NOMINAL) -> CarGrayBoxFit:
    """Output-error fit of (μ, ΔM, τ) of the sampled continuous car at the known speed, for each latency d in
    `delays` (d is discrete: each is fitted and the best kept), with the initial state of the window estimated
    by variable projection (`car_residual`).

    Bounds: 0.02 ≤ μ ≤ 5, 0 ≤ ΔM ≤ 5000 kg, 0 ≤ τ ≤ 0.1 s. The model is the linear car (for Pacejka tyres,
    its zero-slip linearisation, which plausible driving keeps it near).
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    best = None
    for d in delays:
        sol = least_squares(lambda th, d=d: car_residual(u, y, speed, d, th, params), np.asarray(theta0, float),
                            x_scale=_CAR_SCALE, bounds=CAR_BOUNDS, method="trf",
                            xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=200)
        fit = CarGrayBoxFit(mu=float(sol.x[0]), mass_delta=float(sol.x[1]), actuator_lag=float(sol.x[2]),
                            sensor_delay=int(d), rms_residual=float(np.sqrt(np.mean(sol.fun ** 2))),
                            evaluations=int(sol.nfev), converged=bool(sol.success))
        if best is None or fit.rms_residual < best.rms_residual:
            best = fit
    return best
