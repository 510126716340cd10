"""Virtual Reference Feedback Tuning (Campi, Lecchini, Savaresi 2002) of the Tustin PI.

Reference model M(z) = (1 − p)/(z − p) with p = 1 − ωc Ts: ωc/(s + ωc) discretised by forward Euler like
the twin — unit DC gain, one pole at ωc, one sample of delay like the plant. Its ideal loop M/(1 − M) =
ωcTs/(z − 1) crosses over at 3.52 Hz; with p = exp(−ωc Ts) (zero-order hold) it would cross at 2.84 Hz and
VRFT's kp would sit 17 % below the rule's by construction. From one open-loop window: virtual reference r̄ = M^-1 y
(non-causal by one sample, fine offline), virtual error ē = r̄ − y; the PI is linear in θ = (kp, kp/Ti):
C = θ1 + θ2 β(z), β = (Ts/2)(z + 1)/(z − 1); θ minimises ||L (u − C ē)||² with the prefilter L = M (1 − M).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from ..core.rule import DEFAULT_SPEC, LoopShapingSpec

__all__ = ["VRFTFit", "vrft_pi"]


@dataclass(frozen=True)
class VRFTFit:
    kp: float
    ti: float
    feasible: bool
    ki: float = math.nan          # kp/Ti as identified (may be ≤ 0 where the fit is infeasible)


def vrft_pi(u: np.ndarray, y: np.ndarray, ts_s: float = 0.02, spec: LoopShapingSpec = DEFAULT_SPEC) -> VRFTFit:
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    p = 1.0 - spec.omega_c * ts_s
    if not 0.0 < p < 1.0:
        raise ValueError(f"crossover {spec.crossover_hz} Hz too high for Ts = {ts_s} s (pole {p:.3f})")
    # r̄_k = (y_{k+1} − p y_k)/(1 − p) for k = 0 … N−2
    r_bar = (y[1:] - p * y[:-1]) / (1.0 - p)
    e_bar = r_bar - y[:-1]
    u_k = u[:-1]
    # L = M (1 − M) = (1−p) z^-1 (1 − z^-1) / (1 − p z^-1)^2
    l_num = (1.0 - p) * np.array([0.0, 1.0, -1.0])
    l_den = np.convolve([1.0, -p], [1.0, -p])
    e_l = lfilter(l_num, l_den, e_bar)
    u_l = lfilter(l_num, l_den, u_k)
    beta = lfilter([ts_s / 2.0, ts_s / 2.0], [1.0, -1.0], e_l)
    phi = np.stack([e_l, beta], axis=1)
    theta, *_ = np.linalg.lstsq(phi, u_l, rcond=None)
    kp, ki = float(theta[0]), float(theta[1])
    ok = math.isfinite(kp) and math.isfinite(ki) and kp > 0 and ki > 0
    return VRFTFit(kp=kp, ti=kp / ki if ok else math.nan, feasible=ok, ki=ki)
