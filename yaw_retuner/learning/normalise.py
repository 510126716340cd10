"""Normalisation of windows and gains, stored with each model.

Inputs: the twin is linear, so scaling the steer by c scales the yaw rate by c and leaves the right gains
unchanged. Each window is therefore divided by its own steer rms s = rms(u) — u/s and y/(s·G), with G the
median yaw-rate/steer rms ratio of E1 (0.0345 rad/s per 1°) — which makes the estimate invariant to the
excitation amplitude (closed-loop steer at run time is not ±1°) and keeps inputs O(1).

Targets: kp and Ti span a factor of ~6 and the paper's metric is relative, rms(1 − k/k̂); so the network
predicts z = (log k − mean)/std per gain, and |Δ log k| ≈ relative error.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Normaliser", "NormalisationError"]

Y_PER_U = 0.0345 / math.radians(1.0)       # rad/s of yaw rate per rad of steer, E1 median rms ratio
MIN_STEER_RMS = 1e-5                          # rad; below this a window carries no information


class NormalisationError(ValueError):
    """A window that cannot be normalised (wrong shape, not finite, no excitation)."""


@dataclass(frozen=True)
class Normaliser:
    log_kp_mean: float
    log_kp_std: float
    log_ti_mean: float
    log_ti_std: float
    y_per_u: float = Y_PER_U
    min_steer_rms: float = MIN_STEER_RMS
    mode: str = "per-window-steer-rms"

    @classmethod
    def fit(cls, kp: np.ndarray, ti: np.ndarray, u: np.ndarray | None = None,
            y: np.ndarray | None = None) -> "Normaliser":
        """Target statistics from the labels; with windows, also the yaw-rate/steer rms ratio G (closed-loop
        data have a larger one than E1's PRBS)."""
        lk, lt = np.log(np.asarray(kp, float)), np.log(np.asarray(ti, float))
        extra = {}
        if u is not None and y is not None:
            su = np.sqrt(np.mean(np.square(u), axis=1))
            sy = np.sqrt(np.mean(np.square(y), axis=1))
            ok = su > MIN_STEER_RMS
            extra["y_per_u"] = float(np.median(sy[ok] / su[ok]))
        return cls(float(lk.mean()), float(lk.std()), float(lt.mean()), float(lt.std()), **extra)

    @classmethod
    def from_dict(cls, d: dict) -> "Normaliser":
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    def inputs(self, u: np.ndarray, y: np.ndarray, window: int) -> np.ndarray:
        """(M, 2, N) float32 from u, y of shape (M, N) in SI units; raises NormalisationError."""
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.ndim == 1:
            u, y = u[None], y[None]
        if u.shape != y.shape or u.ndim != 2:
            raise NormalisationError(f"u and y must both be (M, {window}), got {u.shape} and {y.shape}")
        if u.shape[1] != window:
            raise NormalisationError(f"windows must have {window} samples, got {u.shape[1]}")
        bad = ~(np.isfinite(u).all(axis=1) & np.isfinite(y).all(axis=1))
        if bad.any():
            raise NormalisationError(f"{bad.sum()} window(s) contain NaN or inf (first: #{np.flatnonzero(bad)[0]})")
        s = np.sqrt(np.mean(u * u, axis=1))
        low = s < self.min_steer_rms
        if low.any():
            raise NormalisationError(f"{low.sum()} window(s) have steer rms below {self.min_steer_rms} rad "
                                     f"(first: #{np.flatnonzero(low)[0]}): no excitation")
        x = np.stack([u / s[:, None], y / (s[:, None] * self.y_per_u)], axis=1)
        return x.astype(np.float32)

    def targets(self, kp: np.ndarray, ti: np.ndarray) -> np.ndarray:
        """(M, 2) float32 standardised log-gains."""
        return np.stack([(np.log(kp) - self.log_kp_mean) / self.log_kp_std,
                         (np.log(ti) - self.log_ti_mean) / self.log_ti_std], axis=1).astype(np.float32)

    def gains(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = np.asarray(z, dtype=float)
        return (np.exp(z[:, 0] * self.log_kp_std + self.log_kp_mean),
                np.exp(z[:, 1] * self.log_ti_std + self.log_ti_mean))
