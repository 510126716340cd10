"""Black-box identification (the paper's §V-C workflow, after Formentin et al. 2014):

1. ARX of orders n = na = nb (delay nk = 1) for n = 1…`max_order`; keep the order with the lowest one-step
   prediction loss on the validation data;
2. ARX, ARMAX, OE and BJ models of that order (all polynomials of degree n), by prediction-error
   minimisation initialised from the ARX estimate;
3. keep the model with the lowest simulation (output-error) loss on the validation data;
4. R is applied to that model's frequency response at ωc.

Polynomials are in q^-1: A(q) = 1 + a1 q^-1 + …, B(q) = b1 q^-1 + … + bn q^-n, and so on.
Model structures:  ARX  A y = B u + e;  ARMAX  A y = B u + C e;  OE  y = B/F u + e;  BJ  y = B/F u + C/D e.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

__all__ = ["PolyModel", "BlackBoxFit", "arx", "pem", "blackbox_fit", "STRUCTURES"]

STRUCTURES = ("arx", "armax", "oe", "bj")


@dataclass(frozen=True)
class PolyModel:
    """y = B/(A F) u + C/(A D) e, polynomials as coefficient arrays starting with the q^0 term."""

    structure: str
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray = field(default_factory=lambda: np.ones(1))
    d: np.ndarray = field(default_factory=lambda: np.ones(1))
    f: np.ndarray = field(default_factory=lambda: np.ones(1))

    def simulate(self, u: np.ndarray) -> np.ndarray:
        return lfilter(self.b, np.convolve(self.a, self.f), u)

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step-ahead predictor ŷ = y − H^-1 (y − G u), H = C/(A D), G = B/(A F)."""
        return y - _innovations(self, u, y)

    def frequency_response(self, omega: float, ts_s: float) -> complex:
        zi = np.exp(-1j * omega * ts_s)             # q^-1 on the unit circle
        pv = lambda p: np.polyval(p[::-1], zi)      # noqa: E731 — coefficients in ascending powers of q^-1
        return complex(pv(self.b) / (pv(self.a) * pv(self.f)))

    @property
    def stable(self) -> bool:
        den = np.convolve(self.a, self.f)
        return bool(np.all(np.abs(np.roots(den)) < 1.0)) if den.size > 1 else True


@dataclass(frozen=True)
class BlackBoxFit:
    model: PolyModel
    order: int
    arx_losses: dict
    validation_losses: dict


def _innovations(m: PolyModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    # e = D/C (A y − B/F u)
    v = lfilter(m.a, [1.0], y) - lfilter(m.b, m.f, u)
    return lfilter(m.d, m.c, v)


def arx(u: np.ndarray, y: np.ndarray, n: int) -> PolyModel:
    """Least-squares ARX with na = nb = n, nk = 1, zero initial conditions."""
    N = len(y)
    cols = [np.concatenate([np.zeros(k), -y[:N - k]]) for k in range(1, n + 1)]
    cols += [np.concatenate([np.zeros(k), u[:N - k]]) for k in range(1, n + 1)]
    phi = np.stack(cols, axis=1)
    theta, *_ = np.linalg.lstsq(phi[n:], y[n:], rcond=None)
    return PolyModel("arx", a=np.concatenate([[1.0], theta[:n]]), b=np.concatenate([[0.0], theta[n:]]))


def _unpack(structure: str, n: int, th: np.ndarray) -> PolyModel:
    one = np.ones(1)
    mono = lambda p: np.concatenate([[1.0], p])    # noqa: E731
    bpoly = np.concatenate([[0.0], th[:n]])
    rest = th[n:]
    if structure == "armax":
        return PolyModel("armax", a=mono(rest[:n]), b=bpoly, c=mono(rest[n:2 * n]))
    if structure == "oe":
        return PolyModel("oe", a=one, b=bpoly, f=mono(rest[:n]))
    if structure == "bj":
        return PolyModel("bj", a=one, b=bpoly, f=mono(rest[:n]), c=mono(rest[n:2 * n]), d=mono(rest[2 * n:3 * n]))
    raise ValueError(f"unknown structure {structure!r}")


def _stable_poly(p: np.ndarray, margin: float = 0.999) -> np.ndarray:
    # Reflect roots outside the unit circle inside (keeps |response| on the circle, makes the filter stable).
    if p.size <= 1:
        return p
    r = np.roots(p)
    out = np.abs(r) >= margin
    if not out.any():
        return p
    r[out] = margin / np.conj(r[out])
    return np.real(np.poly(r))


def pem(u: np.ndarray, y: np.ndarray, structure: str, n: int, init: PolyModel) -> PolyModel:
    """Prediction-error estimate of an ARMAX, OE or BJ model of order n, from the ARX estimate `init`."""
    b0 = init.b[1:n + 1]
    a0 = _stable_poly(init.a)[1:n + 1]
    zeros = np.zeros(n)
    x0 = {"armax": np.concatenate([b0, a0, zeros]), "oe": np.concatenate([b0, a0]),
          "bj": np.concatenate([b0, a0, zeros, zeros])}[structure]

    def residual(th):
        m = _unpack(structure, n, th)
        for p in (m.c, m.f, m.d):                    # unstable predictor filters: penalise, do not explode
            if p.size > 1 and np.max(np.abs(np.roots(p))) >= 1.0:
                return np.full(len(y), 1e3 * (np.std(y) + 1e-12))
        return _innovations(m, u, y)

    sol = least_squares(residual, x0, method="lm", xtol=1e-10, ftol=1e-10, max_nfev=200 * (len(x0) + 1))
    return _unpack(structure, n, sol.x)


def _loss(e: np.ndarray) -> float:
    return float(np.mean(e * e))


def blackbox_fit(u: np.ndarray, y: np.ndarray, u_val: np.ndarray, y_val: np.ndarray,
                 max_order: int = 5) -> BlackBoxFit:
    """The four-step workflow above; estimation on (u, y), order choice and model choice on (u_val, y_val)."""
    u, y, u_val, y_val = (np.asarray(v, dtype=float) for v in (u, y, u_val, y_val))
    arx_models = {n: arx(u, y, n) for n in range(1, max_order + 1)}
    arx_losses = {n: _loss(y_val - m.predict(u_val, y_val)) for n, m in arx_models.items()}
    order = min(arx_losses, key=arx_losses.get)
    candidates = {"arx": arx_models[order]}
    for s in ("armax", "oe", "bj"):
        try:
            candidates[s] = pem(u, y, s, order, arx_models[order])
        except (np.linalg.LinAlgError, ValueError):
            continue
    val = {}
    for s, m in candidates.items():
        e = y_val - m.simulate(u_val)
        val[s] = _loss(e) if m.stable and np.all(np.isfinite(e)) else math.inf
    best = min(val, key=val.get)
    return BlackBoxFit(model=candidates[best], order=order, arx_losses=arx_losses, validation_losses=val)
