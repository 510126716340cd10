"""The car's actuator lag τ and yaw-rate latency d, pooled over windows of one car.

τ and d are properties of the hardware: they do not change with the road or the load, so every window of a
drive is evidence about them, while μ and ΔM are the window's own. The pooled estimate is the profile
likelihood of the extended gray-box's output error, with μ and ΔM free per window:

- per window and per candidate latency d, a few Levenberg-Marquardt steps of (μ, ΔM, τ) (`graybox.car_lm`)
  give the window's fit and, from its Jacobian, the profile of its sum of squares in τ with μ and ΔM
  re-fitted (Gauss-Newton, exact for the linearised residual):
  S_i,d(τ) = c + 2 g (τ − τ_i) + h (τ − τ_i)², where h = bᵀPb, g = bᵀPr (b the τ column, P the projection
  off the μ, ΔM columns, r the residual). At the bound τ = 0 the gradient g carries the unconstrained
  extension, so a car without lag is not biased upwards by the bound;
- each window's terms are divided by its noise variance σ_i² (the sensor's σ, or the window's own residual
  variance at its best d where the car model fits worse than the noise: tyres past their linear range);
- over windows, per d: S_d(τ) = Σ S_i,d(τ) / σ_i², minimised in closed form (τ̂_d, clipped to the box); the
  latency's probability is p_d ∝ exp(−S_d(τ̂_d) / 2) (equal prior), and τ̂'s 95 % interval at d̂ is
  ± 1.96 / sqrt(Σ h / σ_i²): the Fisher information of the windows together,
- widened by the windows' scatter (the Birge ratio): χ² = Σ h_i (m_i − τ̂)² / σ_i², m_i each window's own
  minimum, is S_d's minimum less the sum of the windows' minima; where χ² / (n − 1) > 1 the windows disagree
  more than their curvatures say (a misfit that moves each window's τ its own way: Pacejka tyres under the
  linear car's profile), and the half-width is multiplied by sqrt(χ² / (n − 1)). Measured on the family's
  Pacejka cars before it: the pooled τ̂'s error was 1.25 of its stated σ in the first windows after it was
  known (1.07 later). benchmarks/actuator_learning.py measures the interval against the truth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.car import SENSOR_DELAYS
from ..core.vehicle import NOMINAL, VehicleParams
from .graybox import CAR_BOUNDS, car_lm_latencies, choose_tyres

__all__ = ["LagProfile", "lag_profiles", "PooledActuator", "PooledEstimate", "Z95"]

Z95 = 1.959964


@dataclass(frozen=True)
class LagProfile:
    """One window's profile of the sum of squares in τ at latency d (τ in s)."""

    delay: int
    tau: float          # the window's own fit of τ at this d
    cost: float         # its residual sum of squares there [rad²/s²]
    g: float            # ½ dS/dτ at tau (μ, ΔM re-fitted)
    h: float            # ½ d²S/dτ² (Gauss-Newton)
    mu: float
    mass_delta: float
    samples: int


def lag_profiles(u: np.ndarray, y: np.ndarray, speed: float, theta0, delay0: float, delays=SENSOR_DELAYS,
                 iterations: int = 3, params: VehicleParams = NOMINAL, tyres: str = "linear") -> list[LagProfile]:
    """The window's profile in τ at each latency of `delays`, each fit started at Θ0 = (μ, ΔM, τ) (the network's
    or the refinement's) with τ moved by the latency it trades against: τ0 + (delay0 − d)·Ts, `delay0` the
    latency Θ0 was estimated at (a sample of latency and a lag of one sample look alike at low frequency).
    `tyres` other than linear continues each fit as the refinement's (`graybox.choose_tyres`); the tuner's pool
    uses the linear car: on the family's Pacejka cars `either` moved the learned τ's error from 0.22 to
    0.20 ms rms, at two more simulations per latency and window."""
    ts = params.ts_s
    lo, hi = CAR_BOUNDS
    starts = [np.clip(np.array([theta0[0], theta0[1], theta0[2] + (delay0 - d) * ts], float), lo, hi) for d in delays]
    fits = car_lm_latencies(u, y, speed, [int(d) for d in delays], starts, None, iterations, params)
    out = []
    for d, (theta, r, jac, cost, _, _, free, scale) in zip(delays, fits):
        theta, r, cost, *_ = choose_tyres(u, y, speed, int(d), theta, r, cost, jac, free, scale, tyres,
                                          params=params)
        a, b = jac[:, :2], jac[:, 2] / scale[2]                  # b: dr/dτ [per s]
        coef, *_ = np.linalg.lstsq(a, np.column_stack([b, r]), rcond=None)
        pb, pr = b - a @ coef[:, 0], r - a @ coef[:, 1]
        out.append(LagProfile(int(d), float(theta[2]), float(cost), float(pb @ pr), float(pb @ pb),
                              float(theta[0]), float(theta[1]), len(r)))
    return out


@dataclass(frozen=True)
class PooledEstimate:
    windows: int
    delay: int                      # d̂: the most probable latency
    delay_probability: dict         # d → probability
    lag: float                      # τ̂ at d̂ [s]
    lag_halfwidth: float            # its 95 % half-width [s] (inf before any window)
    lag_by_delay: dict              # d → τ̂_d


@dataclass
class PooledActuator:
    """The pooled sums of the windows' profiles per latency: Σ h/σ², Σ (h τ_i − g)/σ², Σ (c − 2 g τ_i + h τ_i²)/σ²
    (the quadratic S_d(τ) = A τ² − 2 B τ + C), and the window count."""

    delays: tuple[int, ...] = SENSOR_DELAYS
    noise_std: float = 0.0011
    sums: dict = field(default_factory=dict)     # d → [A, B, C]
    windows: int = 0
    minima: dict | None = field(default_factory=dict)   # d → Σ of the windows' own minima / σ_i² (None: a pool
    #                                                     kept before they were summed; its scatter is unknown)

    def add(self, profiles: list[LagProfile]) -> None:
        """One window's profiles (one per latency of `delays`)."""
        best = min(p.cost for p in profiles)
        n = profiles[0].samples
        var = max(self.noise_std ** 2, best / max(n - 3, 1))
        for p in profiles:
            s = self.sums.setdefault(p.delay, [0.0, 0.0, 0.0])
            s[0] += p.h / var
            s[1] += (p.h * p.tau - p.g) / var
            s[2] += (p.cost - 2 * p.g * p.tau + p.h * p.tau ** 2) / var
            if self.minima is not None:                  # the window's own minimum of S at this d
                own = p.cost - (p.g * p.g / p.h if p.h > 0 else 0.0)
                self.minima[p.delay] = self.minima.get(p.delay, 0.0) + own / var
        self.windows += 1

    def scatter_factor(self, delay: int) -> float:
        """The Birge ratio at latency `delay`: sqrt(χ² / (n − 1)) of the windows' own minima about the pooled one,
        at least 1 (1 with fewer than two windows, or a pool whose minima were not kept)."""
        if self.windows < 2 or self.minima is None or delay not in self.minima:
            return 1.0
        a, b, c = self.sums[delay]
        chi2 = (c - b * b / a if a > 0 else c) - self.minima[delay]
        return math.sqrt(max(1.0, chi2 / (self.windows - 1)))

    def estimate(self) -> PooledEstimate:
        lo, hi = float(CAR_BOUNDS[0][2]), float(CAR_BOUNDS[1][2])
        if not self.windows:
            p = 1.0 / len(self.delays)
            return PooledEstimate(0, int(self.delays[0]), {int(d): p for d in self.delays}, math.nan, math.inf, {})
        tau, smin = {}, {}
        for d, (a, b, c) in self.sums.items():
            t = min(max(b / a, lo), hi) if a > 0 else lo
            tau[d], smin[d] = t, a * t * t - 2 * b * t + c
        m = min(smin.values())
        w = {d: math.exp(-(s - m) / 2) for d, s in smin.items()}
        total = sum(w.values())
        prob = {int(d): v / total for d, v in w.items()}
        best = max(prob, key=prob.get)
        a = self.sums[best][0]
        half = Z95 * self.scatter_factor(best) / math.sqrt(a) if a > 0 else math.inf
        return PooledEstimate(self.windows, best, prob, tau[best], half, {int(d): t for d, t in tau.items()})

    def to_dict(self) -> dict:
        d = {"delays": list(self.delays), "noise_std": self.noise_std, "windows": self.windows,
             "sums": {str(d): list(v) for d, v in self.sums.items()}}
        if self.minima is not None:
            d["minima"] = {str(k): v for k, v in self.minima.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PooledActuator":
        """ValueError on anything that is not a pooled state of this program."""
        try:
            sums = {int(k): [float(x) for x in v] for k, v in dict(d["sums"]).items()}
            minima = {int(k): float(v) for k, v in dict(d["minima"]).items()} if "minima" in d else None
            p = cls(tuple(int(x) for x in d["delays"]), float(d["noise_std"]), sums, int(d["windows"]), minima)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a pooled actuator state ({type(e).__name__}: {e})") from None
        if p.windows < 0 or not all(len(v) == 3 and all(math.isfinite(x) for x in v) for v in sums.values()) \
                or not set(sums) <= set(p.delays) or (p.windows and set(sums) != set(p.delays)) or \
                (minima is not None and (set(minima) != set(sums) or not all(map(math.isfinite, minima.values())))):
            raise ValueError("not a pooled actuator state (sums of other latencies, or not finite)")
        return p
