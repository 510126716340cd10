"""Tuning rule R: closed-form loop-shaping PI (DESIGN.md §4) — the project's `pidtune`.

With P = P(e^{j ωc Ts}) and the Tustin PI C = kp (1 − j/(ω'c Ti)), |C P| = 1 and ∠(C P) = −180° + φm give
φC = −180° + φm − ∠P, Ti = 1/(ω'c tan(−φC)), kp = cos(φC)/|P|. A PI can only lag by (−90°, 0°); outside
that the target is infeasible and R returns NaN gains with `feasible` False — never silent gains.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .vehicle import NOMINAL, VehicleParams, discrete_matrices, frequency_response

__all__ = ["LoopShapingSpec", "DEFAULT_SPEC", "RuleResult", "tune_from_response", "tune"]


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
    return RuleResult(kp=kp[()], ti=ti[()], feasible=feasible[()], controller_phase_deg=np.degrees(phi_c)[()])


def tune(mu, mass_delta, params: VehicleParams = NOMINAL, spec: LoopShapingSpec = DEFAULT_SPEC) -> RuleResult:
    """R(Θ) for the twin with friction scale mu and extra mass mass_delta [kg]; broadcasts."""
    a, b = discrete_matrices(mu, mass_delta, params)
    return tune_from_response(frequency_response(a, b, spec.omega_c, params.ts_s), params.ts_s, spec)
