"""Single-track (bicycle) model of the car: the digital twin of docs/design.md §2.

State x = [beta, r] (side-slip angle [rad], yaw rate [rad/s]), input u = front road-wheel steer [rad],
output y = r. Forward-Euler discretisation A = I + Ts*Ac, B = Ts*Bc, as in the paper.

Everything broadcasts over arrays of Θ = (mu, mass_delta): a scalar Θ gives matrices of shape (2, 2) and
(2,), an array of shape S gives (*S, 2, 2) and (*S, 2). This is the twin's definition: the family's stepper
`car.Cars` steps plants of model "paper" with these matrices, bit for bit as `advance` (test_car), and that
stepper runs the plant node and generates every data set (E1, E2, E3), so offline and online cannot drift.
`Twin` and `simulate_open_loop` step the definition itself: the tests' reference for the stepper.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "VehicleParams", "NOMINAL", "MU_RANGE", "MASS_DELTA_RANGE", "NOMINAL_MU", "NOMINAL_MASS_DELTA",
    "validate_theta", "continuous_matrices", "discrete_matrices", "TwinMatrices", "advance", "twin_polynomials",
    "frequency_response", "steady_state_gain", "Twin", "simulate_open_loop",
]

MU_RANGE = (0.3, 1.1)
MASS_DELTA_RANGE = (0.0, 300.0)   # kg
NOMINAL_MU = 1.0                  # dry road, the car of the paper's table
NOMINAL_MASS_DELTA = 0.0


@dataclass(frozen=True)
class VehicleParams:
    """Physical constants of a car (SI units); the defaults are the two-seat sports car of the paper.

    `cf_n_per_rad`, `cr_n_per_rad`: each axle's cornering stiffness at μ = 1 (both tyres). `pacejka_shape`: the
    Pacejka tyres' C_s (their B follows from the stiffness, `car.tyre_constants`). `steering_ratio`: measured
    steer per road-wheel steer (1: the steer is measured at the road wheel, as in the paper); the model's input is
    the measured steer, so the rule's kp is in its units. Other cars: a vehicle file (`core.vehicle_file`)."""

    mass_kg: float = 1729.0
    lf_m: float = 1.49
    lr_m: float = 1.16
    jz_kgm2: float = 2483.0
    cf_n_per_rad: float = 1.42e5
    cr_n_per_rad: float = 2.93e5
    speed_mps: float = 20.0
    ts_s: float = 0.02
    pacejka_shape: float = 1.3
    steering_ratio: float = 1.0

    def __post_init__(self) -> None:
        for name in ("mass_kg", "lf_m", "lr_m", "jz_kgm2", "cf_n_per_rad", "cr_n_per_rad", "speed_mps",
                     "ts_s", "pacejka_shape", "steering_ratio"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.floating, np.integer)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not self.pacejka_shape < 2.0:
            raise ValueError(f"pacejka_shape (C_s) must lie in (0, 2), got {self.pacejka_shape!r}: at 2 and above "
                             "sin(C_s atan(B alpha)) turns negative at large slip")

    def with_speed(self, speed_mps: float) -> "VehicleParams":
        from dataclasses import replace
        return replace(self, speed_mps=float(speed_mps))


NOMINAL = VehicleParams()


def validate_theta(mu, mass_delta) -> tuple[np.ndarray, np.ndarray]:
    """Return (mu, mass_delta) as float arrays, or raise ValueError saying what is wrong."""
    mu = np.asarray(mu, dtype=float)
    mass_delta = np.asarray(mass_delta, dtype=float)
    if not np.all(np.isfinite(mu)) or np.any(mu <= 0):
        raise ValueError(f"mu (friction scale) must be finite and > 0, got {_worst(mu, mu <= 0)}")
    if not np.all(np.isfinite(mass_delta)) or np.any(mass_delta < 0):
        raise ValueError(f"mass_delta must be finite and >= 0 kg, got {_worst(mass_delta, mass_delta < 0)}")
    try:
        np.broadcast_shapes(mu.shape, mass_delta.shape)
    except ValueError as e:
        raise ValueError(f"mu of shape {mu.shape} and mass_delta of shape {mass_delta.shape} do not broadcast") from e
    return mu, mass_delta


def _worst(a: np.ndarray, bad: np.ndarray):
    flat = a.ravel()
    idx = np.flatnonzero(~np.isfinite(flat) | bad.ravel())
    return flat[idx[0]] if idx.size else flat[0]


def continuous_matrices(mu, mass_delta, params: VehicleParams = NOMINAL, speed=None) -> tuple[np.ndarray, np.ndarray]:
    """Ac of shape (..., 2, 2) and Bc of shape (..., 2) of the linear single-track model.

    `speed` [m/s] (broadcasts against Θ) replaces params.speed_mps: one speed per plant.
    """
    mu, mass_delta = validate_theta(mu, mass_delta)
    p = params
    v = np.asarray(p.speed_mps if speed is None else speed, dtype=float)
    mu, mass_delta, v = np.broadcast_arrays(mu, mass_delta, v)
    cf = mu * p.cf_n_per_rad
    cr = mu * p.cr_n_per_rad
    m = p.mass_kg + mass_delta
    ac = np.empty(mu.shape + (2, 2))
    ac[..., 0, 0] = -(cf + cr) / (m * v)
    ac[..., 0, 1] = (p.lr_m * cr - p.lf_m * cf) / (m * v * v) - 1.0
    ac[..., 1, 0] = (p.lr_m * cr - p.lf_m * cf) / p.jz_kgm2
    ac[..., 1, 1] = -(p.lf_m ** 2 * cf + p.lr_m ** 2 * cr) / (p.jz_kgm2 * v)
    steer = 1.0 / p.steering_ratio                 # road-wheel steer per measured steer
    bc = np.empty(mu.shape + (2,))
    bc[..., 0] = cf / (m * v) * steer
    bc[..., 1] = cf * p.lf_m / p.jz_kgm2 * steer
    return ac, bc


def discrete_matrices(mu, mass_delta, params: VehicleParams = NOMINAL, speed=None) -> tuple[np.ndarray, np.ndarray]:
    """Forward-Euler A = I + Ts*Ac, B = Ts*Bc (the paper's discretisation); C = [0, 1], D = 0."""
    ac, bc = continuous_matrices(mu, mass_delta, params, speed)
    return np.eye(2) + params.ts_s * ac, params.ts_s * bc


class TwinMatrices:
    """`discrete_matrices` at one speed, fast for a few Θ at a time (the tuner's per-window check).

    Every entry of A and B is c0 + c1·μ + c2·μ/(m + ΔM) (the tyre forces scale with μ, the mass divides
    the lateral ones); the coefficients are solved once from `discrete_matrices` itself at three plants,
    so the model stays in one place. Equal to it to rounding (test_consistency).
    """

    def __init__(self, params: VehicleParams = NOMINAL) -> None:
        self.params = params
        mu, dm = np.array([1.0, 1.0, 0.5]), np.array([0.0, 1000.0, 0.0])
        a, b = discrete_matrices(mu, dm, params)
        basis = self._features(mu, dm)                                       # (3, 3)
        flat = np.concatenate([a.reshape(3, 4), b], axis=1)                  # (3, 6)
        self._coef = np.linalg.solve(basis, flat)                            # (3, 6)

    def _features(self, mu: np.ndarray, mass_delta: np.ndarray) -> np.ndarray:
        return np.stack([np.ones_like(mu), mu, mu / (self.params.mass_kg + mass_delta)], axis=-1)

    def __call__(self, mu, mass_delta) -> tuple[np.ndarray, np.ndarray]:
        mu, mass_delta = np.asarray(mu, float), np.asarray(mass_delta, float)
        flat = self._features(mu, mass_delta) @ self._coef
        return flat[..., :4].reshape(mu.shape + (2, 2)), flat[..., 4:]


def advance(a: np.ndarray, b: np.ndarray, x: np.ndarray, u) -> np.ndarray:
    """x_{k+1} = A x_k + B u_k, element-wise over any leading batch shape (x: (..., 2), u: (...))."""
    x_next = np.empty(np.broadcast_shapes(x.shape, a.shape[:-1]))
    x_next[..., 0] = a[..., 0, 0] * x[..., 0] + a[..., 0, 1] * x[..., 1] + b[..., 0] * u
    x_next[..., 1] = a[..., 1, 0] * x[..., 0] + a[..., 1, 1] * x[..., 1] + b[..., 1] * u
    return x_next


def twin_polynomials(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """N, D (..., 3) of C (zI − A)^{-1} B = N(z)/D(z) for the two-state twin, descending powers of z.

    The one place the twin's transfer function is expanded (gray-box fit, loop poles and margins, the
    "paper" plants of the car family all use it): N = [0, B2, A21 B1 − A11 B2], D = [1, −(A11 + A22),
    A11 A22 − A12 A21]. Read in powers of z^-1 the same arrays are (b, a) of y = b/a u for `lfilter`.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    a11, a12, a21, a22 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
    b1, b2 = b[..., 0], b[..., 1]
    shape = np.broadcast_shapes(a11.shape, b1.shape)
    num, den = np.zeros(shape + (3,)), np.ones(shape + (3,))
    num[..., 1], num[..., 2] = b2, a21 * b1 - a11 * b2
    den[..., 1], den[..., 2] = -(a11 + a22), a11 * a22 - a12 * a21
    return num, den


def frequency_response(a: np.ndarray, b: np.ndarray, omega, ts_s: float) -> np.ndarray:
    """P(e^{j omega Ts}) = C (zI - A)^{-1} B of the discrete model; omega in rad/s, broadcasts.

    For the 2x2 case C (zI - A)^{-1} B = (A21 B1 + (z - A11) B2) / ((z - A11)(z - A22) - A12 A21).
    """
    z = np.exp(1j * np.asarray(omega, dtype=float) * ts_s)
    a11, a12, a21, a22 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
    b1, b2 = b[..., 0], b[..., 1]
    return (a21 * b1 + (z - a11) * b2) / ((z - a11) * (z - a22) - a12 * a21)


def steady_state_gain(mu, mass_delta, params: VehicleParams = NOMINAL, speed=None):
    """DC gain yaw rate / steer [1/s] of the discrete model (equal to the continuous one); `speed` [m/s]
    broadcasts and replaces params.speed_mps."""
    a, b = discrete_matrices(mu, mass_delta, params, speed)
    return np.real(frequency_response(a, b, 0.0, params.ts_s))[()]


class Twin:
    """The digital twin stepped one sample at a time by its definition (the tests' reference; the plant node
    and the data sets step `car.Cars`).

    y_k = C x_k is available before u_k is applied; `step(u_k)` moves to x_{k+1}. Changing Θ keeps the
    state, as a friction drop on a moving car does.
    """

    def __init__(self, mu: float = NOMINAL_MU, mass_delta: float = NOMINAL_MASS_DELTA,
                 params: VehicleParams = NOMINAL) -> None:
        self.params = params
        self.x = np.zeros(2)
        self.set_theta(mu, mass_delta)

    def set_theta(self, mu: float, mass_delta: float) -> None:
        self._a, self._b = discrete_matrices(float(mu), float(mass_delta), self.params)
        self.mu, self.mass_delta = float(mu), float(mass_delta)

    @property
    def yaw_rate(self) -> float:
        return float(self.x[1])

    def step(self, steer_rad: float) -> float:
        """Apply u_k, advance to x_{k+1} and return y_{k+1}."""
        if not np.isfinite(steer_rad):
            raise ValueError(f"steer must be finite, got {steer_rad!r}")
        self.x = advance(self._a, self._b, self.x, float(steer_rad))
        return self.yaw_rate

    def reset(self) -> None:
        self.x = np.zeros(2)


def simulate_open_loop(a: np.ndarray, b: np.ndarray, u: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
    """Clean output y (M, N) for inputs u (M, N) from x0 (default 0): y_k = C x_k, so y_0 = C x0."""
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or a.shape[:-2] != u.shape[:1]:
        raise ValueError(f"u must be (M, N) with M = {a.shape[:-2]}, got {u.shape}")
    m, n = u.shape
    x = np.zeros((m, 2)) if x0 is None else np.array(x0, dtype=float).reshape(m, 2)
    y = np.empty((m, n))
    for k in range(n):
        y[:, k] = x[:, 1]
        x = advance(a, b, x, u[:, k])
    return y
