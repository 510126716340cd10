"""Run-time configuration of the plant (node): noise level, scheduled changes, what a plant may be, and the
ground truth it publishes — what a run is scored against afterwards (`PlantHistory`).

Noise (docs/design.md, "Noise at run time"): white, fixed σ; `noise_snr_db` means σ = 0.0345 rad/s ·
10^(−SNR/20), 0.0345 rad/s being the median clean rms of E1 windows.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .car import MAX_SENSOR_DELAY, MODELS, SPEED_RANGE, TYRES, Plants
from .vehicle import NOMINAL, discrete_matrices

__all__ = ["NOISE_RMS_REF", "PLANT_RANGES", "range_problem", "EVENT_NAMES", "TRUTH_NAMES", "PlantEvent", "parse_events", "snr_to_std", "std_to_snr",
           "theta_problem", "truth_vector", "PlantHistory"]

NOISE_RMS_REF = 0.0345          # rad/s
EVENT_NAMES = ("mu", "mass_delta", "speed", "noise_std", "noise_snr_db", "actuator_lag", "sensor_delay", "tyre")
# /plant/theta: the whole ground truth, as numbers (tyre: index in TYRES; model: index in MODELS).
TRUTH_NAMES = ("mu", "mass_delta", "speed", "noise_std", "actuator_lag", "sensor_delay", "tyre", "model")
# What a plant may be: the plant node's parameter ranges, and the ranges the commands and events accept.
PLANT_RANGES = {"mu": (0.05, 3.0), "mass_delta": (0.0, 2000.0), "speed": SPEED_RANGE, "actuator_lag": (0.0, 0.1),
                "sensor_delay": (0, MAX_SENSOR_DELAY), "noise_std": (0.0, 1.0), "noise_snr_db": (-20.0, 200.0)}
UNITS = {"mass_delta": " kg", "speed": " m/s", "actuator_lag": " s", "noise_std": " rad/s", "noise_snr_db": " dB"}


def range_problem(name: str, value) -> str | None:
    """None if `value` lies in the plant's range for `name` (PLANT_RANGES), else why not."""
    lo, hi = PLANT_RANGES[name]
    if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
        return f"{name} must lie in [{lo:g}, {hi:g}]{UNITS.get(name, '')}, got {value!r}"
    return None


def snr_to_std(snr_db: float) -> float:
    return NOISE_RMS_REF * 10.0 ** (-snr_db / 20.0)


def std_to_snr(std: float) -> float:
    return math.inf if std <= 0 else -20.0 * math.log10(std / NOISE_RMS_REF)


@dataclass(frozen=True)
class PlantEvent:
    time_s: float
    name: str
    value: float | str            # str for the tyre model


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
            tf = float(t)
            vf = v if name == "tyre" else float(v)
        except ValueError:
            raise ValueError(f"event {text!r}: TIME_S and VALUE must be numbers") from None
        if name == "tyre" and vf not in TYRES:
            raise ValueError(f"event {text!r}: the tyre must be one of {', '.join(TYRES)}")
        if name == "sensor_delay" and vf != int(vf):
            raise ValueError(f"event {text!r}: the sensor delay is a whole number of samples")
        if not (math.isfinite(tf) and tf >= 0 and (name == "tyre" or math.isfinite(vf))):
            raise ValueError(f"event {text!r}: TIME_S must be finite and >= 0, VALUE finite")
        problem = None if name == "tyre" else range_problem(name, vf)
        if problem:
            raise ValueError(f"event {text!r}: {problem}")
        events.append(PlantEvent(tf, name, int(vf) if name == "sensor_delay" else vf))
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


def truth_vector(plants: Plants, noise_std: float) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """Names and values of /plant/theta for a single plant."""
    return TRUTH_NAMES, (float(plants.mu[0]), float(plants.mass_delta[0]), float(plants.speed[0]), float(noise_std),
                         float(plants.actuator_lag[0]), float(plants.sensor_delay[0]),
                         float(TYRES.index("pacejka" if plants.pacejka[0] else "linear")),
                         float(MODELS.index(plants.model)))


class PlantHistory:
    """The ground truth of a run: /plant/theta messages by stamp → the plant in force at any stamp.

    `columns` maps TRUTH_NAMES to arrays (one entry per message) and has `stamp_ns`; a recording made
    before the real-car family (only mu, mass_delta, speed, noise_std, or NaN for the rest) is the
    paper's twin with no lag and no latency.
    """

    def __init__(self, columns: dict[str, np.ndarray]) -> None:
        self.stamp_ns = np.asarray(columns["stamp_ns"], dtype=np.int64)
        n = self.stamp_ns.size
        if n == 0:
            raise ValueError("no /plant/theta message: the plant that ran is unknown")
        if np.any(np.diff(self.stamp_ns) < 0):
            raise ValueError("/plant/theta stamps go backwards")

        def col(name, default):
            v = np.asarray(columns.get(name, np.full(n, np.nan)), dtype=float)
            return np.where(np.isfinite(v), v, default)
        self.values = {name: col(name, default) for name, default in (
            ("mu", np.nan), ("mass_delta", np.nan), ("speed", NOMINAL.speed_mps), ("noise_std", np.nan),
            ("actuator_lag", 0.0), ("sensor_delay", 0.0), ("tyre", 0.0), ("model", 0.0))}
        if len(set(self.values["model"].tolist())) > 1:
            raise ValueError("the plant model changed during the run")
        self.model = MODELS[int(self.values["model"][0])]

    def index(self, stamp_ns) -> np.ndarray:
        """Index of the message in force at each stamp (the last at or before it)."""
        i = np.searchsorted(self.stamp_ns, np.asarray(stamp_ns), side="right") - 1
        if np.any(i < 0):
            raise ValueError("a stamp precedes the first /plant/theta message")
        return i

    def plants(self, index) -> Plants:
        v = {k: a[np.asarray(index)] for k, a in self.values.items()}
        return Plants.make(v["mu"], v["mass_delta"], v["speed"], v["actuator_lag"], v["sensor_delay"].astype(int),
                           v["tyre"] == TYRES.index("pacejka"), model=self.model)

    def at(self, stamp_ns) -> Plants:
        return self.plants(self.index(stamp_ns))

    def constant(self, start_ns, end_ns) -> np.ndarray:
        """Whether nothing changed over each [start, end] (no /plant/theta message after start up to end)."""
        return self.index(start_ns) == self.index(end_ns)
