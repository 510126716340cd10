"""The output error of the Pacejka car, cheap enough for every window: the linear car's response plus the
response to the tyres' departure from their zero-slip line, evaluated along the trajectory (a fixed-point
iteration on the tyre forces).

The Pacejka car is the linear car with each axle's force μ F_z sin(C_s atan(B α)) in place of μ C_0 α. Write
the difference, normalised by μ F_z, as w(α) = sin(C_s atan(B α)) − C_s B α: then

    ẋ = A x + b δ + G w(α(x, δ)),    x = [β, r],

with G the force inputs of the rates (`car.tyre_constants`). Between two samples w is taken linear in time
(first-order hold, exact for the linear part), so over one sample

    x_{k+1} = A_d x_k + b_d u_k + Γ₀ w_k⁺ + Γ₁ (w_{k+1}⁻ − w_k⁺),

where w_k⁺ is w at the start of sample k and w_{k+1}⁻ at its end (they differ for τ = 0, where δ jumps with u).
Pass 1 evaluates w along the linear car's trajectory (first order in the tyres' nonlinearity); each further
pass along the trajectory the previous one gave. Within plausible driving (peak lateral acceleration ≤ 0.5 μg)
two passes leave less than 0.05 noise σ against the RK4 simulator (tested).

The window's initial state is projected out as the linear car's is (`graybox.car_residuals`): the free
responses of the state, read through the latency, and the d readings from before the window.
"""
from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from ..core.car import Plants, charpoly3, sampled_matrices, slip_angles, tyre_constants
from ..core.vehicle import NOMINAL, VehicleParams, continuous_matrices

__all__ = ["PACEJKA_PASSES", "PacejkaCar", "pacejka_residual", "hold_inputs"]

PACEJKA_PASSES = 2
# The prior on the window's initial state [β (rad), r (rad/s), δ (rad)] where the tyres' trajectory starts, in
# units of a reading's noise: a few times what plausible driving reaches, so that it only bounds a state the
# window does not observe.
INITIAL_STATE_STD = (0.05, 0.5, 0.1)
PRIOR_NOISE = 1e-3                    # rad/s: the family's yaw-rate noise, the scale of the prior's rows


def _free_states(ad: np.ndarray, n: int) -> np.ndarray:
    """The free state trajectories (3 states, 3 initial directions, N+1), x_k = A^k e_i for k = 0 … N. Every
    entry of A^k obeys the recurrence of det(zI − A) (Cayley-Hamilton): the powers past A² come from one filter
    over the nine entries, started at A⁰, A¹, A²."""
    a2 = ad @ ad
    first = np.stack([np.eye(3), ad, a2]).reshape(3, 9).T                 # (9 entries, k = 0, 1, 2)
    den = charpoly3(ad)
    powers = np.empty((9, n + 1))
    powers[:, :3] = first[:, : min(3, n + 1)]
    if n + 1 > 3:
        # the filter's state after outputs y_0, y_1, y_2 (direct form II transposed, b = [1])
        zi = -np.stack([den[1] * first[:, 2] + den[2] * first[:, 1] + den[3] * first[:, 0],
                        den[2] * first[:, 2] + den[3] * first[:, 1], den[3] * first[:, 2]], axis=1)
        powers[:, 3:] = lfilter([1.0], den, np.zeros((9, n - 2)), axis=1, zi=zi)[0]
    return powers.reshape(3, 3, n + 1)                                     # [state j, direction i, k]


def _forced_numerators(ad: np.ndarray, bd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The state's forced response x_{k+1} = A x_k + b u_k as filters: det(zI − A) (4,) and the numerators
    (3 powers of z⁻¹, 3 states) of adj(zI − A) b z⁻³ = (b z² + (A + c₁ I) b z + (A² + c₁ A + c₂ I) b) z⁻³
    (Cayley-Hamilton), c the denominator's coefficients."""
    den = charpoly3(ad)
    a_b = ad @ bd
    return den, np.stack([bd, a_b + den[1] * bd, ad @ a_b + den[1] * a_b + den[2] * bd])


def _forced_states(den: np.ndarray, numerators: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The forced state trajectory (3, N+1) from x₀ = 0: u through the common denominator once, then each
    state's numerator (delays of one to three samples)."""
    n = len(u)
    w = np.zeros(n + 3)
    w[3:] = lfilter([1.0], den, u)
    return np.outer(numerators[0], w[2:]) + np.outer(numerators[1], w[1:-1]) + np.outer(numerators[2], w[:-2])


def hold_inputs(ac: np.ndarray, phi: np.ndarray, g: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Γ₀ = ∫₀ᵀ e^{Aσ} dσ G and Γ₁ = ∫₀ᵀ e^{A(T−s)} (s/T) ds G (first-order hold), from Φ = e^{AT}:
    Ψ = ∫₀ᵀ e^{Aσ} dσ = A⁻¹ (Φ − I) and ∫₀ᵀ σ e^{Aσ} dσ = A⁻¹ (T Φ − Ψ), so Γ₁ = (Ψ − A⁻¹ (Φ − Ψ/T)) G."""
    inv = np.linalg.inv(ac)                    # the car's A is regular (a finite steady-state yaw gain)
    psi = inv @ (phi - np.eye(2))
    return psi @ g, (psi - inv @ (phi - psi / ts)) @ g


def _tyre_gaps(c, beta, r, delta) -> np.ndarray:
    """w(α) = sin(C_s atan(B α)) − C_s B α of both axles (2, …), the plant's tyre constants `c` (one plant)."""
    out = []
    for alpha, b in zip(slip_angles(c, beta, r, delta), (c.bf[0], c.br[0])):
        x = b * alpha
        out.append(np.sin(c.shape * np.arctan(x)) - c.shape * x)
    return np.stack(out)


def _second_order_response(a2: np.ndarray, v: np.ndarray) -> np.ndarray:
    """x_{k+1} = A x_k + v_k from x₀ = 0 for a 2×2 A and inputs v (2, N): the states (2, N+1)."""
    tr, det = a2[0, 0] + a2[1, 1], a2[0, 0] * a2[1, 1] - a2[0, 1] * a2[1, 0]
    # (zI − A)⁻¹ = adj / det(zI − A), adj = [[z − a11, a01], [a10, z − a00]]: the adjugate's numerators applied
    # to the inputs (delayed by one and two samples), then the common denominator in one filter
    n = v.shape[1]
    e = np.zeros((2, n + 1))
    e[:, 1:] = v
    e[0, 2:] -= a2[1, 1] * v[0, :-1] - a2[0, 1] * v[1, :-1]
    e[1, 2:] += a2[1, 0] * v[0, :-1] - a2[0, 0] * v[1, :-1]
    return lfilter([1.0], [1.0, -tr, det], e, axis=1)


class PacejkaCar:
    """The Pacejka car at Θ = (μ, ΔM, τ), at one speed and latency, for windows of N samples: what its output
    error does not take from the window (the sampled matrices, the state's free responses, the tyre constants,
    the hold inputs, the least squares of the initial state) made once; `residual(u, y)` for each window."""

    def __init__(self, speed: float, sensor_delay: int, theta, n: int, params: VehicleParams = NOMINAL,
                 passes: int = PACEJKA_PASSES) -> None:
        mu, mass_delta, lag = (float(v) for v in theta)
        d, ts = int(sensor_delay), params.ts_s
        plant = Plants.make(mu, mass_delta, speed, lag, d, "pacejka")
        ad, bd = (a[0] for a in sampled_matrices(plant, params))
        self.free = _free_states(ad, n)
        self.den, self.numerators = _forced_numerators(ad, bd)
        c = tyre_constants(plant, params)
        g = np.array([[c.pf[0], c.pr[0]], [c.qf[0], -c.qr[0]]])
        ac, _ = continuous_matrices(mu, mass_delta, params, speed=speed)
        gamma0, gamma1 = hold_inputs(ac, ad[:2, :2], g, ts)
        self.start_input, self.end_input = gamma0 - gamma1, gamma1
        self.c, self.a2, self.lag, self.d, self.n, self.passes = c, ad[:2, :2], lag, d, n, passes
        columns = [self.seen(self.free[1, i]) for i in range(3)]
        for j in range(d):                                 # the d readings taken before the window
            e = np.zeros(n)
            e[j] = 1.0
            columns.append(e)
        basis = np.stack(columns, axis=1)                  # (N, 3 + d)
        # The initial state the tyres' trajectory starts from: fitted with a weak prior on its size. On a car
        # near neutral steer (lr Cr = lf Cf) the yaw rate hardly depends on β, so β0 is all but unobservable;
        # unbounded, its least-squares value fits the noise with a β of radians and slip angles to match
        # (measured: the BMW 320i's Pacejka windows 6.4 σ of residual at the true plant, against 1.0 σ with
        # the prior).
        prior = np.zeros((3 + d, 3 + d))
        prior[np.arange(3), np.arange(3)] = PRIOR_NOISE / np.asarray(INITIAL_STATE_STD)
        self.initial = np.linalg.pinv(np.vstack([basis, prior]))[:3, :n]   # the window's rows of its solution
        q, sv, _ = np.linalg.svd(basis, full_matrices=False)                # the initial state projected out
        self.basis = q[:, sv > sv[0] * np.finfo(float).eps * max(basis.shape)]

    def seen(self, r_states: np.ndarray) -> np.ndarray:
        """r(t_{k−d}) for k = 0 … N−1, zero before the window."""
        d, n = self.d, self.n
        return np.concatenate([np.zeros(d), r_states[: n - d]]) if d else r_states[:n]

    def residual(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """y minus this car's response to the window's u, its initial state projected out (N,)."""
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != (self.n,) or y.shape != (self.n,):
            raise ValueError(f"a window of {self.n} samples expected, got {u.shape} and {y.shape}")
        c, free = self.c, self.free
        forced = _forced_states(self.den, self.numerators, u)
        target = y - self.seen(forced[1])
        delta_x = np.zeros((2, self.n + 1))
        for _ in range(self.passes):
            coef = self.initial @ (target - self.seen(delta_x[1]))
            x = forced + np.einsum("jik,i->jk", free, coef)
            beta, yaw = x[0] + delta_x[0], x[1] + delta_x[1]
            # δ at the start and the end of each sample: a state, continuous in time (the gaps along the whole
            # trajectory, then its starts and ends); without lag u_k over sample k
            if self.lag > 0:
                gaps = _tyre_gaps(c, beta, yaw, x[2])
                ws, we = gaps[:, :-1], gaps[:, 1:]
            else:
                ws, we = _tyre_gaps(c, beta[:-1], yaw[:-1], u), _tyre_gaps(c, beta[1:], yaw[1:], u)
            delta_x = _second_order_response(self.a2, self.start_input @ ws + self.end_input @ we)
        r = target - self.seen(delta_x[1])
        return r - self.basis @ (self.basis.T @ r)


def pacejka_residual(u: np.ndarray, y: np.ndarray, speed: float, sensor_delay: int, theta,
                     params: VehicleParams = NOMINAL, passes: int = PACEJKA_PASSES) -> np.ndarray:
    """y minus the Pacejka car's response to u at Θ = (μ, ΔM, τ), at the known speed and latency d, with the
    window's initial state projected out (N,)."""
    return PacejkaCar(speed, sensor_delay, theta, len(np.asarray(y)), params, passes).residual(u, y)
