"""The plant's configuration, one carrier from the command line and the node parameters to the simulator and
the scoring: `PlantConfig` (model, μ, ΔM, speed, actuator lag, latency, tyres, sensor noise σ, Ts), what a
plant may be (`PLANT_RANGES`), the changes scheduled during a run (`PlantEvent`, `PlantChanges`), and the
ground truth published — what a run is scored against afterwards (`PlantHistory`).

Noise (docs/design.md, "Noise at run time"): white, fixed σ (`noise_std`, the one quantity). An SNR is only
a way to give it: `noise_snr_db` means σ = 0.0345 rad/s · 10^(−SNR/20), 0.0345 rad/s being the median clean
rms of E1 windows, and becomes σ where it is read.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from .car import MAX_SENSOR_DELAY, MODELS, SPEED_RANGE, TYRES, Plants
from .vehicle import NOMINAL, NOMINAL_MASS_DELTA, NOMINAL_MU, VehicleParams, discrete_matrices

__all__ = ["SENSOR_NOISE_STREAM", "sensor_noise_rng",
           "NOISE_RMS_REF", "DEFAULT_NOISE_STD", "PLANT_RANGES", "range_problem", "EVENT_NAMES",
           "TRUTH_NAMES", "PlantConfig", "PlantEvent", "PlantChanges", "parse_events", "snr_to_std", "std_to_snr",
           "theta_problem", "truth_vector", "PlantHistory", "plant_vehicle"]

NOISE_RMS_REF = 0.0345          # rad/s
DEFAULT_NOISE_STD = 0.0011      # rad/s: median σ of E1 windows, a realistic yaw-rate sensor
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


SENSOR_NOISE_STREAM = 0x5E750      # the sensor noise's own stream of a seed (see sensor_noise_rng)


def sensor_noise_rng(seed: int) -> np.random.Generator:
    """The plant's sensor-noise generator of `seed`: a stream of its own. The driver's random profile draws
    from `default_rng(seed)`; with the same seed on both nodes (their defaults, the demo's one --seed) the
    noise was the driver's own sequence, so the steer correlated with the noise of later samples, which no
    causal loop does, and biased every fit of the windows (the lag 18.8 ms for 20, d = 1 taken for a lag)."""
    return np.random.default_rng([int(seed), SENSOR_NOISE_STREAM])


def snr_to_std(snr_db: float) -> float:
    return NOISE_RMS_REF * 10.0 ** (-snr_db / 20.0)


def std_to_snr(std: float) -> float:
    return math.inf if std <= 0 else -20.0 * math.log10(std / NOISE_RMS_REF)


@functools.lru_cache(maxsize=16)
def _vehicle(spec: str):
    """The vehicle a plant names, read once per name (a file is read at start-up, not on every change)."""
    from .vehicle_file import vehicle_of
    return vehicle_of(spec)


def plant_vehicle(config: "PlantConfig"):
    """The `Vehicle` (core.vehicle_file) a plant configuration names."""
    return _vehicle(config.vehicle)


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
        if name == "noise_snr_db":                  # one quantity: the SNR is a way to give σ
            name, vf = "noise_std", snr_to_std(float(vf))
        events.append(PlantEvent(tf, name, int(vf) if name == "sensor_delay" else vf))
    return sorted(events, key=lambda e: e.time_s)


@dataclass(frozen=True)
class PlantConfig:
    """What the plant is: the one carrier of its configuration.

    The demo's and the rule's flags, the plant node's parameters (declared from these defaults), the other
    nodes' sample time, the simulator (`plants()`, `params()`), /plant/theta (`truth()`) and the scoring all
    read it. `model` "paper" is the paper's Euler twin (no actuator, no latency, linear tyres); "car" the
    continuous car of the real-car family.
    """

    model: str = "paper"
    mu: float = NOMINAL_MU
    mass_delta: float = NOMINAL_MASS_DELTA
    speed: float = NOMINAL.speed_mps
    actuator_lag: float = 0.0
    sensor_delay: int = 0
    tyre: str = "linear"
    noise_std: float = DEFAULT_NOISE_STD
    ts_s: float = NOMINAL.ts_s
    vehicle: str = ""             # a vehicle file or a shipped car's name (core.vehicle_file); "": the paper's car

    CHANGEABLE = ("mu", "mass_delta", "speed", "actuator_lag", "sensor_delay", "tyre", "noise_std")

    def problem(self) -> str | None:
        """None if this plant can be run, else why not."""
        if self.model not in MODELS:
            return f"plant model must be one of {', '.join(MODELS)}, got {self.model!r}"
        if self.tyre not in TYRES:
            return f"tyre must be one of {', '.join(TYRES)}, got {self.tyre!r}"
        if not (isinstance(self.ts_s, (int, float)) and math.isfinite(self.ts_s) and 0 < self.ts_s <= 0.1):
            return f"ts_s must lie in (0, 0.1] s, got {self.ts_s!r}"
        if isinstance(self.sensor_delay, bool) or not isinstance(self.sensor_delay, int):
            return f"sensor_delay must be a whole number of samples, got {self.sensor_delay!r}"
        for name in ("mu", "mass_delta", "speed", "actuator_lag", "sensor_delay", "noise_std"):
            problem = range_problem(name, getattr(self, name))
            if problem:
                return problem
        if not isinstance(self.vehicle, str):
            return f"vehicle must be a vehicle file or a shipped car's name, got {self.vehicle!r}"
        try:
            described = not _vehicle(self.vehicle).is_default
        except ValueError as e:                          # VehicleFileError: the file's own message
            return str(e)
        if self.model == "paper":
            if described:
                return ("the paper's twin is the paper's car: another vehicle needs the car model (plant:=car, "
                        "--plant car)")
            if self.actuator_lag or self.sensor_delay or self.tyre != "linear":
                return ("actuator_lag, sensor_delay and tyre describe the real car: use the car model "
                        "(plant:=car, --plant car)")
            return theta_problem(self.mu, self.mass_delta, self.speed, self.ts_s)
        return None

    def checked(self) -> PlantConfig:
        """self, or ValueError with the reason it cannot be run."""
        problem = self.problem()
        if problem:
            raise ValueError(problem)
        return self

    def changed(self, **values) -> PlantConfig:
        """A checked copy with `values` (names of CHANGEABLE; `noise_snr_db` gives σ) over these."""
        if "noise_snr_db" in values:
            values["noise_std"] = snr_to_std(float(values.pop("noise_snr_db")))
        unknown = sorted(set(values) - set(self.CHANGEABLE))
        if unknown:
            raise ValueError(f"cannot change {', '.join(unknown)} during a run (changeable: "
                             f"{', '.join(self.CHANGEABLE)})")
        if "sensor_delay" in values and float(values["sensor_delay"]) == int(values["sensor_delay"]):
            values["sensor_delay"] = int(values["sensor_delay"])
        return dataclasses.replace(self, **values).checked()

    def params(self) -> VehicleParams:
        """The vehicle's constants (the paper's car, or the vehicle file's) at this speed and sample time."""
        return dataclasses.replace(_vehicle(self.vehicle).params, speed_mps=float(self.speed), ts_s=float(self.ts_s))

    def plants(self) -> Plants:
        """This plant as a one-plant `Plants` for the simulator and the rule."""
        return Plants.make(self.mu, self.mass_delta, self.speed, self.actuator_lag, self.sensor_delay, self.tyre,
                           model=self.model)

    def dry_road_gains(self) -> tuple[float, float]:
        """(kp, Ti): R of this plant on a dry, unloaded road (μ 1, no extra mass) — where a controller starts.
        On the paper's twin the rule's closed form (`rule.tune`), on the car with its reduced crossover."""
        from .rule import tune_plants
        start = dataclasses.replace(self, mu=1.0, mass_delta=0.0)
        g = tune_plants(start.plants(), start.params())
        return float(g.kp[0]), float(g.ti[0])

    def node_parameters(self) -> dict:
        """The plant node's parameters for this plant (`plant` is the model's name there)."""
        return {"plant": self.model, "ts_s": float(self.ts_s), **{k: getattr(self, k) for k in self.CHANGEABLE},
                **({"vehicle": self.vehicle} if self.vehicle else {})}

    def truth(self) -> tuple[tuple[str, ...], tuple[float, ...]]:
        """Names and values of /plant/theta."""
        return truth_vector(self.plants(), self.noise_std)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PlantConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown plant settings {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return cls(**d).checked()


class PlantChanges:
    """The changes a running plant has been asked for: scheduled events, and values set but not yet in force.

    A change takes effect at the next sample (`take(t)`), so a sample never mixes two plants.
    """

    def __init__(self, events: list[PlantEvent] | None = None) -> None:
        self.events: list[PlantEvent] = sorted(events or [], key=lambda e: e.time_s)
        self.pending: dict[str, float | str] = {}

    def schedule(self, events: list[PlantEvent]) -> None:
        """Replace the events still to come."""
        self.events = sorted(events, key=lambda e: e.time_s)

    def set(self, name: str, value: float | str) -> None:
        """A value for the next sample (`noise_snr_db` is kept as σ)."""
        if name == "noise_snr_db":
            name, value = "noise_std", snr_to_std(float(value))
        self.pending[name] = value

    def due(self, t_s: float) -> list[PlantEvent]:
        """The events whose time has come at t_s, removed from the schedule."""
        n = 0
        while n < len(self.events) and self.events[n].time_s <= t_s + 1e-12:
            n += 1
        due, self.events = self.events[:n], self.events[n:]
        return due

    def take(self) -> dict[str, float | str]:
        """The values set since the last take (empty: nothing changes)."""
        pending, self.pending = self.pending, {}
        return pending


def theta_problem(mu: float, mass_delta: float, speed_mps: float, ts_s: float = NOMINAL.ts_s) -> str | None:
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
    a, _ = discrete_matrices(float(mu), float(mass_delta), dataclasses.replace(
        NOMINAL, speed_mps=float(speed_mps), ts_s=float(ts_s)))
    rho = float(np.max(np.abs(np.linalg.eigvals(a))))
    if rho >= 1.0:
        return (f"the discretised twin is unstable for mu = {mu:g}, mass_delta = {mass_delta:g} kg, speed = "
                f"{speed_mps:g} m/s (spectral radius {rho:.4f} >= 1 at Ts = {ts_s} s)")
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
