"""Normalisation of windows and gains, stored with each model.

Inputs: the twin is linear, so scaling the steer by c scales the yaw rate by c and leaves the right gains
unchanged. Each window is therefore divided by its own steer rms s = rms(u) — u/s and y/(s·G), with G the
median yaw-rate/steer rms ratio of E1 (0.0345 rad/s per 1°) — which makes the estimate invariant to the
excitation amplitude (closed-loop steer at run time is not ±1°) and keeps inputs O(1).

Targets: kp and Ti span a factor of ~6 and the paper's metric is relative, rms(1 − k/k̂); so the network
predicts z = (log k − mean)/std per gain, and |Δ log k| ≈ relative error. The second gain is Ti (E1, E2)
or, for models of the real-car family, optionally the integral gain ki = kp/Ti (`second`), which stays
well conditioned where the rule lowers the crossover and the integral action is weak. Models of the family
also estimate the plant (`aux`: μ, ΔM, actuator lag, latency), each standardised linearly, and take the
window's measured speed, standardised (`speed_mean`, `speed_std`).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Normaliser", "NormalisationError", "AUX_NAMES", "SECOND_TARGETS"]

AUX_NAMES = ("mu", "mass_delta", "actuator_lag", "sensor_delay")      # the plant, as data sets name it
SECOND_TARGETS = ("ti", "ki")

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
    second: str = "ti"                          # the second gain target: log Ti, or log ki = log(kp/Ti)
    log_ki_mean: float = 0.0
    log_ki_std: float = 1.0
    aux: tuple[str, ...] = ()                   # plant estimates after the two gains
    aux_mean: tuple[float, ...] = ()
    aux_std: tuple[float, ...] = ()
    speed_mean: float | None = None             # set: the model takes the window's speed [m/s]
    speed_std: float | None = None

    def __post_init__(self) -> None:
        if self.second not in SECOND_TARGETS:
            raise ValueError(f"second target must be one of {', '.join(SECOND_TARGETS)}, got {self.second!r}")
        unknown = set(self.aux) - set(AUX_NAMES)
        if unknown or not (len(self.aux) == len(self.aux_mean) == len(self.aux_std)):
            raise ValueError(f"aux outputs must be among {', '.join(AUX_NAMES)} with a mean and std each")

    @classmethod
    def fit(cls, kp: np.ndarray, ti: np.ndarray, u: np.ndarray | None = None,
            y: np.ndarray | None = None, second: str = "ti", aux: dict[str, np.ndarray] | None = None,
            speed: np.ndarray | None = None) -> "Normaliser":
        """Target statistics from the labels; with windows, also the yaw-rate/steer rms ratio G (closed-loop
        data have a larger one than E1's PRBS); with `aux` (name → values) the plant's; with `speed`, its."""
        lk, lt = np.log(np.asarray(kp, float)), np.log(np.asarray(ti, float))
        extra = {}
        if u is not None and y is not None:
            su = np.sqrt(np.mean(np.square(u), axis=1))
            sy = np.sqrt(np.mean(np.square(y), axis=1))
            ok = su > MIN_STEER_RMS
            extra["y_per_u"] = float(np.median(sy[ok] / su[ok]))
        li = lk - lt
        extra.update(second=second, log_ki_mean=float(li.mean()), log_ki_std=float(li.std()))
        if aux:
            names = tuple(n for n in AUX_NAMES if n in aux)
            vals = [np.asarray(aux[n], float) for n in names]
            extra.update(aux=names, aux_mean=tuple(float(v.mean()) for v in vals),
                         aux_std=tuple(float(max(v.std(), 1e-12)) for v in vals))
        if speed is not None:
            v = np.asarray(speed, float)
            extra.update(speed_mean=float(v.mean()), speed_std=float(max(v.std(), 1e-6)))
        return cls(float(lk.mean()), float(lk.std()), float(lt.mean()), float(lt.std()), **extra)

    @classmethod
    def from_dict(cls, d: dict) -> "Normaliser":
        d = dict(d)
        for k in ("aux", "aux_mean", "aux_std"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("aux", "aux_mean", "aux_std"):
            d[k] = list(d[k])
        return d

    @property
    def outputs(self) -> int:
        return 2 + len(self.aux)

    @property
    def takes_speed(self) -> bool:
        return self.speed_mean is not None

    def speed(self, speed) -> np.ndarray:
        """(M,) float32 standardised speed; NormalisationError if missing, non-finite or not > 0."""
        if not self.takes_speed:
            raise NormalisationError("this model takes no speed")
        v = np.atleast_1d(np.asarray(speed, dtype=float))
        if v.ndim != 1 or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise NormalisationError(f"speed must be finite and > 0 m/s, one per window; got {v[:3]}…")
        return ((v - self.speed_mean) / self.speed_std).astype(np.float32)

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

    def targets(self, kp: np.ndarray, ti: np.ndarray, aux: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """(M, 2 + aux) float32: standardised log kp, log Ti (or log ki), then the plant's values."""
        lk, lt = np.log(kp), np.log(ti)
        second = ((lt - self.log_ti_mean) / self.log_ti_std if self.second == "ti"
                  else (lk - lt - self.log_ki_mean) / self.log_ki_std)
        cols = [(lk - self.log_kp_mean) / self.log_kp_std, second]
        if self.aux:
            if aux is None or any(n not in aux for n in self.aux):
                raise NormalisationError(f"targets need the plant's {', '.join(self.aux)}")
            cols += [(np.asarray(aux[n], float) - m) / sd for n, m, sd in zip(self.aux, self.aux_mean, self.aux_std)]
        return np.stack(cols, axis=1).astype(np.float32)

    def gains(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = np.asarray(z, dtype=float)
        log_kp = z[:, 0] * self.log_kp_std + self.log_kp_mean
        if self.second == "ti":
            return np.exp(log_kp), np.exp(z[:, 1] * self.log_ti_std + self.log_ti_mean)
        return np.exp(log_kp), np.exp(log_kp - (z[:, 1] * self.log_ki_std + self.log_ki_mean))

    def plant(self, z: np.ndarray) -> dict[str, np.ndarray]:
        """The plant estimates (name → (M,)) of the aux outputs."""
        z = np.asarray(z, dtype=float)
        return {n: z[:, 2 + i] * sd + m for i, (n, m, sd) in enumerate(zip(self.aux, self.aux_mean, self.aux_std))}
