"""Tuning rule R: closed-form loop-shaping PI — the project's `pidtune` (docs/design.md, "Rule R").

With P = P(e^{j ωc Ts}) and the Tustin PI C = kp (1 − j/(ω'c Ti)), |C P| = 1 and ∠(C P) = −180° + φm give
φC = −180° + φm − ∠P, Ti = 1/(ω'c tan(−φC)), kp = cos(φC)/|P|. A PI can only lag by (−90°, 0°); outside
that the target is infeasible and R returns NaN gains with `feasible` False — never silent gains.

On a plant of the real-car family (`tune_plants`) ∠P is the continuous phase from ω → 0, and where the
plant lags too much for a PI with real integral action at ωc (φC > −5°) the margin is kept and the
crossover lowered to the largest ω ≥ 2π·0.5 rad/s with φC(ω) ≤ −5° — MATLAB's pidtune keeps the
crossover and gives up margin; we keep the margin.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .car import Plants, TransferFunctions, transfer_functions
from .vehicle import NOMINAL, VehicleParams, discrete_matrices, frequency_response

__all__ = ["LoopShapingSpec", "DEFAULT_SPEC", "RuleResult", "tune_from_response", "tune", "tune_plants",
           "tune_transfer_functions", "MIN_CONTROLLER_LAG_DEG", "MIN_CROSSOVER_HZ"]

MIN_CONTROLLER_LAG_DEG = 5.0      # φC ≤ −5°: the least integral action R accepts at the crossover
MIN_CROSSOVER_HZ = 0.5            # R never lowers the crossover below this


@dataclass(frozen=True)
class LoopShapingSpec:
    crossover_hz: float = 3.5
    phase_margin_deg: float = 80.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.crossover_hz) and self.crossover_hz > 0):
            raise ValueError(f"crossover must be finite and > 0 Hz, got {self.crossover_hz!r}")
        if not (math.isfinite(self.phase_margin_deg) and 0 < self.phase_margin_deg < 180):
            raise ValueError(f"phase margin must lie in (0, 180) deg, got {self.phase_margin_deg!r}")

    @property
    def omega_c(self) -> float:
        return 2.0 * math.pi * self.crossover_hz


DEFAULT_SPEC = LoopShapingSpec()


@dataclass(frozen=True)
class RuleResult:
    """Gains and the controller phase the rule asked for; scalars for a scalar Θ, else arrays."""

    kp: np.ndarray
    ti: np.ndarray
    feasible: np.ndarray
    controller_phase_deg: np.ndarray
    crossover_hz: np.ndarray | float | None = None     # the design crossover (NaN where infeasible)
    crossover_reduced: np.ndarray | bool = False


def tune_from_response(p_at_wc, ts_s: float, spec: LoopShapingSpec = DEFAULT_SPEC) -> RuleResult:
    """R applied to the plant's discrete frequency response at ωc (any model: twin, ARX, OE, …)."""
    if spec.omega_c * ts_s >= math.pi:
        raise ValueError(f"crossover {spec.crossover_hz} Hz is at or above Nyquist for Ts = {ts_s} s")
    p = np.asarray(p_at_wc, dtype=complex)
    phi_c = math.radians(-180.0 + spec.phase_margin_deg) - np.angle(p)
    phi_c = (phi_c + np.pi) % (2 * np.pi) - np.pi          # principal value in [−π, π)
    feasible = np.isfinite(phi_c) & (phi_c > -np.pi / 2) & (phi_c < 0) & (np.abs(p) > 0)
    w_prime = (2.0 / ts_s) * math.tan(spec.omega_c * ts_s / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ti = np.where(feasible, 1.0 / (w_prime * np.tan(-phi_c)), np.nan)
        kp = np.where(feasible, np.cos(phi_c) / np.abs(p), np.nan)
    return RuleResult(kp=kp[()], ti=ti[()], feasible=feasible[()], controller_phase_deg=np.degrees(phi_c)[()],
                      crossover_hz=np.where(feasible, spec.crossover_hz, np.nan)[()],
                      crossover_reduced=np.zeros(np.shape(feasible), bool)[()])


def tune(mu, mass_delta, params: VehicleParams = NOMINAL, spec: LoopShapingSpec = DEFAULT_SPEC) -> RuleResult:
    """R(Θ) for the twin with friction scale mu and extra mass mass_delta [kg]; broadcasts."""
    a, b = discrete_matrices(mu, mass_delta, params)
    return tune_from_response(frequency_response(a, b, spec.omega_c, params.ts_s), params.ts_s, spec)


def _closed_form(tf: TransferFunctions, omega: np.ndarray, phi_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w_prime = (2.0 / tf.ts_s) * np.tan(omega * tf.ts_s / 2.0)
    return np.cos(phi_c) / np.abs(tf.response(omega)), 1.0 / (w_prime * np.tan(-phi_c))


NEWTON_STEPS = 40           # the reduced crossover's safeguarded Newton steps at most (5-7 are taken)


def _reduced_crossover(tf: TransferFunctions, lo: np.ndarray, hi: np.ndarray, phase_lo: np.ndarray,
                       phase_hi: np.ndarray, goal: float) -> np.ndarray:
    """The ω in [lo, hi] (R,) where the continuous phase of z^−d N/D falls through `goal` (≥ goal at lo, below at
    hi; phase_lo, phase_hi the curve's values there, which fix its branch): Newton on the phase with its exact
    slope T·Re(z (N'/N − D'/D)) − T d, a step leaving the bracket replaced by its midpoint, to 1e-13 relative."""
    ts, d = tf.ts_s, tf.delay
    cell_lo, cell_width = lo, hi - lo                         # the curve's cell, for the branch (the bracket shrinks)
    w = lo + (hi - lo) * np.clip((phase_lo - goal) / (phase_lo - phase_hi), 0.0, 1.0)     # the chord's root
    for _ in range(NEWTON_STEPS):
        z = np.exp(1j * ts * w)
        n, dn = _polyval_and_slope(tf.num, z)
        den, dden = _polyval_and_slope(tf.den, z)
        p = np.angle(n / den) - w * ts * d
        ref = phase_lo + (phase_hi - phase_lo) * (w - cell_lo) / cell_width
        f = p + 2 * np.pi * np.round((ref - p) / (2 * np.pi)) - goal
        slope = ts * np.real(z * (dn / n - dden / den)) - ts * d
        good = f >= 0
        lo, hi = np.where(good, w, lo), np.where(good, hi, w)
        with np.errstate(divide="ignore", invalid="ignore"):
            nxt = w - f / slope
        nxt = np.where(np.isfinite(nxt) & (nxt > lo) & (nxt < hi), nxt, 0.5 * (lo + hi))
        done = np.abs(nxt - w) <= 1e-13 * w
        w = nxt
        if done.all():
            break
    return w


def _polyval_and_slope(coef: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p(z), p'(z)) of the polynomials coef (R, n) in descending powers, at z (R,), by Horner."""
    p = np.zeros(z.shape, complex)
    dp = np.zeros(z.shape, complex)
    for i in range(coef.shape[-1]):
        dp = dp * z + p
        p = p * z + coef[:, i]
    return p, dp


@functools.lru_cache(maxsize=16)
def _grids(w_min: float, omega_c: float, grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rule's frequency grids (read-only): from ≈0 up to w_min (the phase's origin), then `grid` + 1 points
    on a log scale from w_min to ωc (ascending, the last ωc), and both in one."""
    ws = np.geomspace(w_min, omega_c, grid + 1)
    below = np.linspace(1e-3 * w_min, w_min, 17)[:-1]
    both = np.concatenate([below, ws])
    for a in (below, ws, both):
        a.flags.writeable = False
    return below, ws, both


def tune_transfer_functions(tf: TransferFunctions, spec: LoopShapingSpec = DEFAULT_SPEC, reduce: bool = True,
                            min_crossover_hz: float = MIN_CROSSOVER_HZ, grid: int = 64) -> RuleResult:
    """R on sampled plants z^−d N/D, with the reduced crossover where the plant lags too much at ωc.

    `reduce` False is the rule of the paper's twin: the closed form where −90° < φC < 0, else infeasible.
    """
    if spec.omega_c * tf.ts_s >= math.pi:
        raise ValueError(f"crossover {spec.crossover_hz} Hz is at or above Nyquist for Ts = {tf.ts_s} s")
    target = math.radians(-180.0 + spec.phase_margin_deg)
    limit = -math.radians(MIN_CONTROLLER_LAG_DEG)
    m = len(tf)
    below, ws, both = _grids(2.0 * math.pi * min(min_crossover_hz, spec.crossover_hz), spec.omega_c, grid)
    curve = tf.phase_curve(both)
    omega = np.full(m, spec.omega_c)
    phi = target - curve.at(omega)
    closed = (phi > -np.pi / 2) & ((phi <= limit) if reduce else (phi < 0))
    rows = np.flatnonzero(phi > limit) if reduce else np.zeros(0, np.int64)
    found = np.zeros(m, bool)
    if rows.size:
        # The largest ω in [w_min, ωc] with φC(ω) ≤ −5°: scan the grid down from ωc, then Newton in its cell.
        on_grid = curve.curve[rows][:, below.size:] - ws * tf.ts_s * tf.delay[rows, None]
        ok = target - on_grid <= limit
        has = ok.any(axis=1)
        j = ws.size - 1 - np.argmax(ok[:, ::-1], axis=1)                      # last grid point that is ok
        rows, j = rows[has], j[has]
        omega[rows] = _reduced_crossover(tf.subset(rows), ws[j], ws[np.minimum(j + 1, ws.size - 1)],
                                         on_grid[has, j], on_grid[has, np.minimum(j + 1, ws.size - 1)],
                                         target - limit)
        phi[rows] = target - curve.at(omega[rows], rows)
        found[rows] = True
    feasible = closed | found
    kp, ti = np.full(m, np.nan), np.full(m, np.nan)
    if feasible.any():
        idx = np.flatnonzero(feasible)
        kp[idx], ti[idx] = _closed_form(tf.subset(idx), omega[idx], phi[idx])
    feasible &= np.isfinite(kp) & np.isfinite(ti) & (kp > 0) & (ti > 0)
    kp[~feasible], ti[~feasible] = np.nan, np.nan
    return RuleResult(kp=kp, ti=ti, feasible=feasible, controller_phase_deg=np.degrees(phi),
                      crossover_hz=np.where(feasible, omega / (2 * math.pi), np.nan),
                      crossover_reduced=feasible & found)


def tune_plants(plants: Plants, params: VehicleParams = NOMINAL, spec: LoopShapingSpec = DEFAULT_SPEC) -> RuleResult:
    """R on plants of the family (arrays (M,)): the linear car at each plant's μ, ΔM, speed, actuator and
    latency — for Pacejka tyres their zero-slip linearisation, the car a control engineer designs for.

    On the paper's twin ("paper" plants) this is `tune`, the closed form without a reduced crossover.
    """
    return tune_transfer_functions(transfer_functions(plants, params), spec, reduce=plants.model == "car")
