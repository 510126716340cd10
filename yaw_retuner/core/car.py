"""The real-car family: the continuous single-track car, sampled, with actuator, latency and tyres.

The paper's twin (`vehicle`) is the forward-Euler image of the linear car at one speed. A real car is
continuous and a controller samples it: the steer u_k is held over [t_k, t_{k+1}) (zero-order hold) and the
yaw rate is read every Ts. The family (docs/design.md, "The real car"):
- speed vx ∈ [10, 35] m/s, measured (the tuner is given it);
- a first-order steering actuator τ δ̇ = u − δ, τ ∈ [0, 30] ms (τ = 0: δ = u), state [β, r, δ];
- yaw-rate sensor latency d ∈ {0, 1, 2} samples: y_meas,k = r(t_{k−d}) + e_k;
- tyres `linear` (the paper's) or `pacejka`: F_y = μ F_z sin(C_s atan(B α)), B = C_0/(C_s F_z), whose
  zero-slip linearisation is the linear car.

Linear tyres step with the exact discretisation (matrix exponential) of the car with its actuator; Pacejka
tyres with RK4 over `substeps` per sample, the actuator solved exactly inside the sample (an explicit step
on it would blow up for small τ). The paper's Euler twin is the model "paper" of the same representation,
so one simulator (`Cars`) steps M plants of either model at once — the plant node steps one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.linalg import expm

from .vehicle import NOMINAL, VehicleParams, continuous_matrices, twin_polynomials

__all__ = ["SPEED_RANGE", "ACTUATOR_LAG_RANGE", "SENSOR_DELAYS", "TYRES", "MODELS", "PACEJKA_SHAPE", "GRAVITY",
           "MAX_SENSOR_DELAY", "Plants", "sampled_matrices", "TransferFunctions", "PhaseCurve", "transfer_functions",
           "twin_transfer_functions", "Cars", "pacejka_forces", "pacejka_rates", "charpoly3",
           "TyreConstants", "tyre_constants", "slip_angles"]

SPEED_RANGE = (10.0, 35.0)            # m/s
ACTUATOR_LAG_RANGE = (0.0, 0.030)     # s
SENSOR_DELAYS = (0, 1, 2)             # samples
TYRES = ("linear", "pacejka")
MODELS = ("paper", "car")             # the Euler twin of the paper; the sampled continuous car
PACEJKA_SHAPE = NOMINAL.pacejka_shape  # C_s of the paper's car (a vehicle file may give another)
GRAVITY = 9.81                        # m/s²
MAX_SENSOR_DELAY = 8                  # samples a simulator can hold (the family uses 0-2; off-family tests more)
_MAX_LAG_S = 1.0


@dataclass(frozen=True)
class Plants:
    """M plants: every field has shape (M,). `model` is one for the batch: "car" or "paper".

    Build with `Plants.make`, which broadcasts scalars and checks that each plant is physical (family
    membership is a separate question: `family_problem`).
    """

    mu: np.ndarray
    mass_delta: np.ndarray
    speed: np.ndarray                 # m/s
    actuator_lag: np.ndarray          # s
    sensor_delay: np.ndarray          # samples (int)
    pacejka: np.ndarray               # bool: Pacejka tyres, else linear
    model: str = "car"

    @classmethod
    def make(cls, mu, mass_delta, speed=NOMINAL.speed_mps, actuator_lag=0.0, sensor_delay=0, tyre="linear",
             model: str = "car") -> "Plants":
        if model not in MODELS:
            raise ValueError(f"plant model must be one of {', '.join(MODELS)}, got {model!r}")
        if isinstance(tyre, str) or (isinstance(tyre, np.ndarray) and tyre.dtype.kind == "U"):
            bad = set(np.atleast_1d(tyre).tolist()) - set(TYRES)
            if bad:
                raise ValueError(f"tyre must be one of {', '.join(TYRES)}, got {sorted(bad)[0]!r}")
            pac = np.asarray(tyre) == "pacejka"
        else:
            pac = np.asarray(tyre, dtype=bool)
        arrays = np.broadcast_arrays(np.atleast_1d(np.asarray(mu, float)), np.asarray(mass_delta, float),
                                     np.asarray(speed, float), np.asarray(actuator_lag, float),
                                     np.asarray(sensor_delay), pac)
        if arrays[0].ndim != 1:
            raise ValueError(f"plants must be one-dimensional, got shape {arrays[0].shape}")
        mu, md, vx, lag, d, pac = (np.array(a) for a in arrays)
        if not np.all(np.isfinite(mu) & (mu > 0)):
            raise ValueError(f"mu (friction scale) must be finite and > 0, got {_first_bad(mu, mu > 0)}")
        if not np.all(np.isfinite(md) & (md >= 0)):
            raise ValueError(f"mass_delta must be finite and >= 0 kg, got {_first_bad(md, md >= 0)}")
        if not np.all(np.isfinite(vx) & (vx > 0)):
            raise ValueError(f"speed must be finite and > 0 m/s, got {_first_bad(vx, vx > 0)}")
        if not np.all(np.isfinite(lag) & (lag >= 0) & (lag <= _MAX_LAG_S)):
            raise ValueError(f"actuator_lag must lie in [0, {_MAX_LAG_S:g}] s, got {_first_bad(lag, lag >= 0)}")
        df = d.astype(float)
        if not np.all(np.isfinite(df) & (df == np.round(df)) & (df >= 0) & (df <= MAX_SENSOR_DELAY)):
            raise ValueError(f"sensor_delay must be a whole number of samples in [0, {MAX_SENSOR_DELAY}], "
                             f"got {_first_bad(df, (df == np.round(df)) & (df >= 0))}")
        d = df.astype(np.int64)
        if model == "paper" and (np.any(lag != 0) or np.any(d != 0) or np.any(pac)):
            raise ValueError("the paper's twin has no actuator lag, no sensor delay and linear tyres")
        return cls(mu, md, vx, lag, d, pac, model)

    def __len__(self) -> int:
        return len(self.mu)

    def subset(self, index) -> "Plants":
        return Plants(*(getattr(self, f.name)[index] for f in fields(self) if f.name != "model"), model=self.model)

    def family_problem(self) -> str | None:
        """None if every plant lies in the real-car family's ranges, else why the first one does not."""
        lo, hi = SPEED_RANGE
        checks = (((self.speed < lo - 1e-9) | (self.speed > hi + 1e-9), f"speed outside [{lo:g}, {hi:g}] m/s"),
                  (self.actuator_lag > ACTUATOR_LAG_RANGE[1] + 1e-12,
                   f"actuator lag above {ACTUATOR_LAG_RANGE[1] * 1e3:g} ms"),
                  (self.sensor_delay > max(SENSOR_DELAYS), f"sensor delay above {max(SENSOR_DELAYS)} samples"))
        for bad, why in checks:
            if np.any(bad):
                return f"plant {int(np.flatnonzero(bad)[0])}: {why}"
        return None


def _first_bad(a: np.ndarray, good: np.ndarray):
    bad = np.flatnonzero(~(np.isfinite(a) & good))
    return a[bad[0]] if bad.size else a[0]


def sampled_matrices(plants: Plants, params: VehicleParams = NOMINAL) -> tuple[np.ndarray, np.ndarray]:
    """Ad (M, 3, 3), Bd (M, 3) of x_{k+1} = Ad x_k + Bd u_k, x = [β, r, δ], y = r (linear tyres).

    Model "car": exact zero-order-hold discretisation of the continuous car with its actuator; for τ = 0 the
    δ row just records u (δ_{k+1} = u_k) and δ does not act on [β, r]. Model "paper": the forward-Euler twin
    A = I + Ts Ac, B = Ts Bc of the paper, in the same three-state form.
    """
    ts = params.ts_s
    ac, bc = continuous_matrices(plants.mu, plants.mass_delta, params, speed=plants.speed)
    m = len(plants)
    ad, bd = np.zeros((m, 3, 3)), np.zeros((m, 3))
    bd[:, 2] = 1.0
    if plants.model == "paper":
        ad[:, :2, :2] = np.eye(2) + ts * ac
        bd[:, :2] = ts * bc
        return ad, bd
    lag = plants.actuator_lag
    instant = lag == 0                       # exp([[Ac, Bc], [0, 0]] Ts) = [[Ad, Bd], [0, 1]]
    if instant.any():
        aug = np.zeros((int(instant.sum()), 3, 3))
        aug[:, :2, :2], aug[:, :2, 2] = ac[instant], bc[instant]
        e = expm(aug * ts)
        ad[instant, :2, :2], bd[instant, :2] = e[:, :2, :2], e[:, :2, 2]
    lagged = ~instant
    if lagged.any():
        tau = lag[lagged]
        aug = np.zeros((int(lagged.sum()), 4, 4))
        aug[:, :2, :2], aug[:, :2, 2] = ac[lagged], bc[lagged]
        aug[:, 2, 2], aug[:, 2, 3] = -1.0 / tau, 1.0 / tau
        e = expm(aug * ts)
        ad[lagged], bd[lagged] = e[:, :3, :3], e[:, :3, 3]
    return ad, bd


def charpoly3(a: np.ndarray) -> np.ndarray:
    """det(zI − A) of (..., 3, 3) as coefficients (..., 4), descending powers of z."""
    tr = a[..., 0, 0] + a[..., 1, 1] + a[..., 2, 2]
    minors = (a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
              + a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
              + a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
    return np.stack([np.ones_like(tr), -tr, minors, -np.linalg.det(a)], axis=-1)


@dataclass(frozen=True)
class TransferFunctions:
    """M sampled plants y = z^−d N(z)/D(z) u; num, den (M, 4) in descending powers of z, delay (M,)."""

    num: np.ndarray
    den: np.ndarray
    delay: np.ndarray
    ts_s: float

    def __len__(self) -> int:
        return len(self.den)

    def subset(self, index) -> "TransferFunctions":
        return TransferFunctions(self.num[index], self.den[index], self.delay[index], self.ts_s)

    def _pick(self, index):
        if index is None:
            return self.num, self.den, self.delay
        return self.num[index], self.den[index], self.delay[index]

    def rational(self, omega, index=None) -> np.ndarray:
        """N/D at e^{jωTs}, the plant without its latency."""
        num, den, _ = self._pick(index)
        z = np.exp(1j * np.asarray(omega, float) * self.ts_s)
        return _polyval(num, z) / _polyval(den, z)

    def response(self, omega, index=None) -> np.ndarray:
        """P(e^{jωTs}) for each plant (or plants[index]); omega broadcasts against the plants' shape."""
        _, _, d = self._pick(index)
        return self.rational(omega, index) * np.exp(-1j * np.asarray(omega, float) * self.ts_s * d)

    def phase_curve(self, grid: np.ndarray, index=None) -> "PhaseCurve":
        """The continuous phase on an ascending grid of ω [rad/s] (its first point near 0), for look-ups."""
        return PhaseCurve(self, np.asarray(grid, float), index)

    def phase(self, omega, index=None, points: int = 128) -> np.ndarray:
        """∠P(e^{jωTs}) [rad], continuous from ω → 0 (where the car's phase is 0); omega per plant."""
        omega = np.asarray(omega, float)
        _, _, d = self._pick(index)
        shape = np.broadcast_shapes(omega.shape, d.shape)
        w = np.broadcast_to(omega, shape)
        grid = w[..., None] * np.linspace(1e-4, 1.0, points)           # from ≈0 to ω, per plant
        idx = None if index is None else np.asarray(index)[..., None]
        unwrapped = np.unwrap(np.angle(self.rational(grid, idx)), axis=-1)[..., -1]
        return unwrapped - w * self.ts_s * np.broadcast_to(d, shape)


class PhaseCurve:
    """The continuous phase of plants on a shared grid; `at(ω)` takes the branch of ∠P(ω) nearest it.

    One grid evaluation per plant, then one response evaluation per look-up (a bisection needs many).
    Valid where the phase moves by less than π between grid points.
    """

    def __init__(self, tf: TransferFunctions, grid: np.ndarray, index=None) -> None:
        self.tf, self.grid = tf, grid
        self.index = np.arange(len(tf)) if index is None else np.asarray(index)
        self.curve = np.unwrap(np.angle(tf.rational(grid[None, :], self.index[:, None])), axis=-1)   # (R, G)

    def at(self, omega, rows=None) -> np.ndarray:
        """Phase [rad] at omega (R,) — or at omega for the curve's rows `rows` — latency included."""
        rows = np.arange(len(self.index)) if rows is None else np.asarray(rows)
        omega = np.broadcast_to(np.asarray(omega, float), rows.shape)
        plant = self.index[rows]
        j = np.clip(np.searchsorted(self.grid, omega) - 1, 0, self.grid.size - 2)
        g0, g1 = self.grid[j], self.grid[j + 1]
        f = np.clip((omega - g0) / (g1 - g0), 0.0, 1.0)
        ref = (1 - f) * self.curve[rows, j] + f * self.curve[rows, j + 1]
        p = np.angle(self.tf.rational(omega, plant))
        return p + 2 * np.pi * np.round((ref - p) / (2 * np.pi)) - omega * self.tf.ts_s * self.tf.delay[plant]


def _polyval(coef: np.ndarray, z):
    """Σ coef[..., i] z^(n−1−i) (Horner), broadcasting coef's leading shape against z."""
    acc = np.zeros(np.broadcast_shapes(coef.shape[:-1], np.shape(z)), dtype=complex)
    for i in range(coef.shape[-1]):
        acc = acc * z + coef[..., i]
    return acc


def twin_transfer_functions(a: np.ndarray, b: np.ndarray, ts_s: float, delay=None) -> TransferFunctions:
    """Two-state discrete plants (M, 2, 2), (M, 2) with y = x2 — the paper's twin — as `TransferFunctions`:
    `twin_polynomials` times z/z, the degree of the three-state car (delay: (M,) samples, default 0)."""
    a = np.asarray(a, float).reshape(-1, 2, 2)
    b = np.asarray(b, float).reshape(-1, 2)
    num, den = twin_polynomials(a, b)
    pad = np.zeros((len(a), 1))
    delay = np.zeros(len(a), np.int64) if delay is None else np.array(delay, np.int64)
    return TransferFunctions(np.concatenate([num, pad], axis=1), np.concatenate([den, pad], axis=1), delay, ts_s)


def transfer_functions(plants: Plants, params: VehicleParams = NOMINAL) -> TransferFunctions:
    """The sampled plants as z^−d N/D, with N(z) = det(zI − A + B C) − det(zI − A) for C = [0, 1, 0];
    the "paper" model (the twin, δ only recording u) by `twin_polynomials`."""
    ad, bd = sampled_matrices(plants, params)
    if plants.model == "paper":
        return twin_transfer_functions(ad[:, :2, :2], bd[:, :2], params.ts_s, plants.sensor_delay)
    den = charpoly3(ad)
    a_fb = ad.copy()
    a_fb[:, :, 1] -= bd                                           # A − B C
    num = charpoly3(a_fb) - den
    num[:, 0] = 0.0                                               # z³ terms cancel exactly
    return TransferFunctions(num, den, plants.sensor_delay.copy(), params.ts_s)


# -- Pacejka tyres ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TyreConstants:
    """Per plant (M,): α → x = B α for both axles, and the rates' coefficients of sin(C_s atan x)."""

    bf: np.ndarray
    br: np.ndarray
    lf_v: np.ndarray       # lf / vx
    lr_v: np.ndarray       # lr / vx
    pf: np.ndarray         # μ Fz,f / (m vx): β̇ per unit normalised front force
    pr: np.ndarray
    qf: np.ndarray         # lf μ Fz,f / Jz: ṙ per unit normalised front force
    qr: np.ndarray
    shape: float = PACEJKA_SHAPE    # C_s
    steer: float = 1.0              # road-wheel steer per measured steer (1 / steering ratio)


def tyre_constants(plants: Plants, params: VehicleParams) -> TyreConstants:
    m = params.mass_kg + plants.mass_delta
    wheelbase = params.lf_m + params.lr_m
    fzf = m * GRAVITY * params.lr_m / wheelbase
    fzr = m * GRAVITY * params.lf_m / wheelbase
    v = plants.speed
    shape = params.pacejka_shape
    return TyreConstants(bf=params.cf_n_per_rad / (shape * fzf),
                         br=params.cr_n_per_rad / (shape * fzr),
                         lf_v=params.lf_m / v, lr_v=params.lr_m / v,
                         pf=plants.mu * fzf / (m * v), pr=plants.mu * fzr / (m * v),
                         qf=params.lf_m * plants.mu * fzf / params.jz_kgm2,
                         qr=params.lr_m * plants.mu * fzr / params.jz_kgm2,
                         shape=shape, steer=1.0 / params.steering_ratio)


def pacejka_forces(alpha_f, alpha_r, plants: Plants, params: VehicleParams = NOMINAL) -> tuple[np.ndarray, np.ndarray]:
    """Lateral forces [N] of the front and rear axle at slip angles [rad]: μ F_z sin(C_s atan(B α))."""
    m = params.mass_kg + plants.mass_delta
    wheelbase = params.lf_m + params.lr_m
    fzf = m * GRAVITY * params.lr_m / wheelbase
    fzr = m * GRAVITY * params.lf_m / wheelbase
    c = tyre_constants(plants, params)
    return (plants.mu * fzf * np.sin(c.shape * np.arctan(c.bf * alpha_f)),
            plants.mu * fzr * np.sin(c.shape * np.arctan(c.br * alpha_r)))


def pacejka_rates(plants: Plants, beta, r, delta, params: VehicleParams = NOMINAL) -> tuple[np.ndarray, np.ndarray]:
    """(β̇, ṙ) of the Pacejka car in continuous time at side slip β, yaw rate r and road-wheel steer δ."""
    return _pacejka_rates(tyre_constants(plants, params), beta, r, delta)


def slip_angles(c: TyreConstants, beta, r, delta):
    """(α_f, α_r) [rad] of the front and rear axle at side slip β, yaw rate r and steer δ (as measured: the
    road wheel turns δ / steering ratio)."""
    return c.steer * delta - beta - c.lf_v * r, c.lr_v * r - beta


def _pacejka_rates(c: TyreConstants, beta, r, delta):
    """(β̇, ṙ) of plants' arrays (one plant's floats: `_one_plant_rates`, the same expressions)."""
    alpha_f, alpha_r = slip_angles(c, beta, r, delta)
    sf = np.sin(c.shape * np.arctan(c.bf * alpha_f))
    sr = np.sin(c.shape * np.arctan(c.br * alpha_r))
    return c.pf * sf + c.pr * sr - r, c.qf * sf - c.qr * sr


def _one_plant_rates(c: TyreConstants):
    """`_pacejka_rates` of one plant (c's fields floats) as a function of (β, r, δ) on floats: the same expressions
    in the same order, with math's sin and atan and the constants bound once (the plant node's car evaluates it
    16 times a sample; the batch path is the reference, test_car)."""
    steer, lf_v, lr_v, shape = c.steer, c.lf_v, c.lr_v, c.shape
    bf, br, pf, pr, qf, qr = c.bf, c.br, c.pf, c.pr, c.qf, c.qr
    sin, atan = math.sin, math.atan

    def rates(beta: float, r: float, delta: float) -> tuple[float, float]:
        sf = sin(shape * atan(bf * (steer * delta - beta - lf_v * r)))
        sr = sin(shape * atan(br * (lr_v * r - beta)))
        return pf * sf + pr * sr - r, qf * sf - qr * sr
    return rates


class _RK4Group:
    """Pacejka plants integrated over one sample by RK4 with δ(t) = u + (δ_k − u) e^{−t/τ} exact inside.

    Substep boundaries are per plant: `substeps` equal ones, the first split at 1.5 τ and 5 τ for a fast
    actuator (`split`), so that the stages see its transient (measured: without the split, windows with
    τ < 3 ms changed by up to 4e-3 when the substeps were doubled).

    A group of one plant (the plant node's) runs the same stages on Python floats with `math`'s functions:
    NumPy's per-call cost on arrays of one made the demo car's step 180 µs, 40 % of its lock-step graph.
    """

    def __init__(self, plants: Plants, params: VehicleParams, substeps: int, split: bool) -> None:
        self.tyres = tyre_constants(plants, params)
        m, h = len(plants), params.ts_s / substeps
        bounds = np.broadcast_to(np.arange(substeps + 1) * h, (m, substeps + 1))
        if split:
            tau = plants.actuator_lag[:, None]
            inner = np.minimum(np.hstack([1.5 * tau, 5.0 * tau]), h * np.array([1 / 3, 2 / 3]))
            bounds = np.hstack([bounds[:, :1], inner, bounds[:, 1:]])
        h = np.diff(bounds, axis=1).T                                                  # (S', M)
        stage_t = np.stack([bounds[:, :-1], 0.5 * (bounds[:, :-1] + bounds[:, 1:]), bounds[:, 1:]])
        tau = plants.actuator_lag[None, :, None]
        with np.errstate(divide="ignore", over="ignore"):
            decay = np.where(tau > 0, np.exp(-stage_t / np.where(tau > 0, tau, 1.0)), 0.0)   # (3, M, S')
        decay = decay.transpose(0, 2, 1)                             # (3, S', M): substep start, middle, end
        self.one = m == 1
        if self.one:                                                 # floats: (h, decays) per substep
            self.tyres = TyreConstants(**{f.name: _first(getattr(self.tyres, f.name)) for f in fields(TyreConstants)})
            self.stages = [(float(h[j, 0]), *(float(decay[i, j, 0]) for i in range(3))) for j in range(h.shape[0])]
            self._rates_one = _one_plant_rates(self.tyres)
        else:
            self.stages = [(h[j].copy(), decay[0, j].copy(), decay[1, j].copy(), decay[2, j].copy())
                           for j in range(h.shape[0])]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self.one:
            return np.array([self.step_one(*(float(v) for v in x[0]), float(u[0]))])
        c = self.tyres
        return np.stack(self._stages(lambda b, r, d: _pacejka_rates(c, b, r, d), x[:, 0], x[:, 1], x[:, 2], u),
                        axis=-1)

    def step_one(self, beta: float, r: float, delta: float, u: float) -> tuple[float, float, float]:
        """The group of one plant stepped on floats: (β, r, δ) at the sample's end."""
        return self._stages(self._rates_one, beta, r, delta, u)

    def _stages(self, rates, beta, r, delta, u):
        gap = delta - u                                    # δ(t) = u + (δ_k − u) e^{−t/τ}
        for h, e0, em, e1 in self.stages:
            d0, dm, d1 = u + gap * e0, u + gap * em, u + gap * e1
            k1b, k1r = rates(beta, r, d0)
            k2b, k2r = rates(beta + 0.5 * h * k1b, r + 0.5 * h * k1r, dm)
            k3b, k3r = rates(beta + 0.5 * h * k2b, r + 0.5 * h * k2r, dm)
            k4b, k4r = rates(beta + h * k3b, r + h * k3r, d1)
            beta = beta + (h / 6.0) * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
            r = r + (h / 6.0) * (k1r + 2.0 * k2r + 2.0 * k3r + k4r)
        return beta, r, u + gap * self.stages[-1][3]


def _first(value):
    """A per-plant array's only value as a float; constants as they are."""
    return float(value[0]) if isinstance(value, np.ndarray) else value


class Cars:
    """M plants stepped one sample at a time: the batch simulator of the data sets and the plant node's.

    `measured()` is the noise-free sensor reading y_k = r(t_{k−d}) before u_k is applied; `step(u)` holds
    u over the sample and moves to k+1. `set_plants` changes Θ, speed, lag, latency or tyres and keeps the
    state, as a friction drop on a moving car does.
    """

    def __init__(self, plants: Plants, params: VehicleParams = NOMINAL, substeps: int = 4) -> None:
        if not (isinstance(substeps, (int, np.integer)) and 1 <= substeps <= 1000):
            raise ValueError(f"substeps must be an integer in [1, 1000], got {substeps!r}")
        self.params, self.substeps = params, int(substeps)
        m = len(plants)
        self.x = np.zeros((m, 3))                              # β, r, δ
        self.history = np.zeros((m, MAX_SENSOR_DELAY + 1))     # r(t_k), r(t_{k−1}), …
        self.set_plants(plants)

    def set_plants(self, plants: Plants) -> None:
        if self.x.shape[0] != len(plants):
            raise ValueError(f"{len(plants)} plants for a simulator of {self.x.shape[0]}")
        self.plants = plants
        self._rows = np.arange(len(plants))
        self._ad, self._bd = sampled_matrices(plants, self.params)
        pac = plants.pacejka
        self._lin = None if pac.all() else (slice(None) if not pac.any() else np.flatnonzero(~pac))
        self._pac = None if not pac.any() else (slice(None) if pac.all() else np.flatnonzero(pac))
        if self._lin is not None:                                   # contiguous rows of Ad | Bd: (3, 4, Ml)
            self._coef = np.ascontiguousarray(np.concatenate([self._ad[self._lin], self._bd[self._lin][:, :, None]],
                                                             axis=2).transpose(1, 2, 0))
        self._groups = []
        self._one = None if len(plants) != 1 else ("pacejka" if pac[0] else "linear")
        if self._one == "linear":
            self._coef_one = [[float(v) for v in self._coef[i, :, 0]] for i in range(3)]
        if self._pac is not None:
            rows = np.arange(len(plants))[self._pac]
            sub = plants.subset(rows)
            # A fast actuator (0 < τ < 2h) changes δ within one substep faster than RK4's stages sample it:
            # those plants split their first substep into three that resolve the transient.
            fast = (sub.actuator_lag > 0) & (sub.actuator_lag < 2 * self.params.ts_s / self.substeps)
            for sel, split in ((~fast, False), (fast, True)):
                if sel.any():
                    idx = slice(None) if sel.all() and pac.all() else rows[sel]
                    self._groups.append((idx, _RK4Group(sub.subset(sel), self.params, self.substeps, split)))

    @property
    def yaw_rate(self) -> np.ndarray:
        """True yaw rate r(t_k) [rad/s], (M,)."""
        return self.x[:, 1]

    def measured(self) -> np.ndarray:
        """Noise-free sensor reading r(t_{k−d}) [rad/s], (M,)."""
        self.history[:, 0] = self.x[:, 1]
        return self.history[self._rows, self.plants.sensor_delay]

    def step(self, u) -> None:
        """Hold the steer u_k [rad] (M,) or scalar over the sample; advance every plant to t_{k+1}."""
        if self._one is not None and isinstance(u, float):
            return self._step_one(u)
        u = np.broadcast_to(np.asarray(u, float), (self.x.shape[0],))
        self.history[:, 1:] = self.history[:, :-1]
        self.history[:, 1] = self.x[:, 1]
        x_new = np.empty_like(self.x)
        if self._lin is not None:
            c, x, ul = self._coef, self.x[self._lin], u[self._lin]
            x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
            for i in range(3):
                x_new[self._lin, i] = c[i, 0] * x0 + c[i, 1] * x1 + c[i, 2] * x2 + c[i, 3] * ul
        for idx, group in self._groups:
            x_new[idx] = group.step(self.x[idx], u[idx])
        self.x = x_new

    def _step_one(self, u: float) -> None:
        """`step` of a simulator of one plant (the plant node's) on floats: the same operations in the same order,
        the same numbers (test_car), without NumPy's per-call cost on arrays of one."""
        h = self.history[0]
        h[1:] = h[:-1]
        x0, x1, x2 = (float(v) for v in self.x[0])
        h[1] = x1
        if self._one == "linear":
            c = self._coef_one
            new = tuple(c[i][0] * x0 + c[i][1] * x1 + c[i][2] * x2 + c[i][3] * u for i in range(3))
        else:
            new = self._groups[0][1].step_one(x0, x1, x2, u)
        self.x = np.array([new])

    def reset(self) -> None:
        self.x[:] = 0.0
        self.history[:] = 0.0
