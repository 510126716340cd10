"""Run-time configuration of the twin (plant node): noise level, scheduled Θ changes, what Θ is allowed.

Noise (DESIGN.md §6): white, fixed σ; `noise_snr_db` means σ = 0.0345 rad/s · 10^(−SNR/20), 0.0345 rad/s
being the median clean rms of E1 windows.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .vehicle import NOMINAL, discrete_matrices

__all__ = ["NOISE_RMS_REF", "EVENT_NAMES", "PlantEvent", "parse_events", "snr_to_std", "std_to_snr",
           "theta_problem"]

NOISE_RMS_REF = 0.0345          # rad/s
EVENT_NAMES = ("mu", "mass_delta", "speed", "noise_std", "noise_snr_db")


def snr_to_std(snr_db: float) -> float:
    return NOISE_RMS_REF * 10.0 ** (-snr_db / 20.0)


def std_to_snr(std: float) -> float:
    return math.inf if std <= 0 else -20.0 * math.log10(std / NOISE_RMS_REF)


@dataclass(frozen=True, order=True)
class PlantEvent:
    time_s: float
    name: str
    value: float


def parse_events(items: list[str]) -> list[PlantEvent]:
    """["20 mu 0.4", "40 mass_delta 200"] → events sorted by time; ValueError on a malformed entry."""
    events = []
    for text in items:
        parts = str(text).split()
        if len(parts) != 3:
            raise ValueError(f"event {text!r}: expected 'TIME_S NAME VALUE'")
        t, name, v = parts
        if name not in EVENT_NAMES:
            raise ValueError(f"event {text!r}: NAME must be one of {', '.join(EVENT_NAMES)}")
        try:
            tf, vf = float(t), float(v)
        except ValueError:
            raise ValueError(f"event {text!r}: TIME_S and VALUE must be numbers") from None
        if not (math.isfinite(tf) and tf >= 0 and math.isfinite(vf)):
            raise ValueError(f"event {text!r}: TIME_S must be finite and >= 0, VALUE finite")
        events.append(PlantEvent(tf, name, vf))
    return sorted(events, key=lambda e: e.time_s)


def theta_problem(mu: float, mass_delta: float, speed_mps: float) -> str | None:
    """None if the discretised twin is usable for (mu, ΔM, speed), else why not.

    Forward Euler makes the twin unstable for very high friction or low speed; a plant that diverges by
    construction is refused instead of run.
    """
    values = {"mu": mu, "mass_delta": mass_delta, "speed": speed_mps}
    for name, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            return f"{name} must be finite, got {v!r}"
    if mu <= 0 or speed_mps <= 0 or mass_delta < 0:
        return f"need mu > 0, speed > 0, mass_delta >= 0; got {mu}, {speed_mps}, {mass_delta}"
    a, _ = discrete_matrices(float(mu), float(mass_delta), dataclasses.replace(NOMINAL, speed_mps=float(speed_mps)))
    rho = float(np.max(np.abs(np.linalg.eigvals(a))))
    if rho >= 1.0:
        return (f"the discretised twin is unstable for mu = {mu:g}, mass_delta = {mass_delta:g} kg, speed = "
                f"{speed_mps:g} m/s (spectral radius {rho:.4f} >= 1 at Ts = {NOMINAL.ts_s} s)")
    return None
