"""The tuner learns its car's hardware: the actuator lag τ and latency d pooled over its windows
(identification.actuator), used as if told once they are known well enough, checked against told values,
kept across restarts, and learned again when the hardware changes; and the tyre model, from the accepted
windows' log-likelihood ratios of the Pacejka car's fit against the linear car's.

States: `learning` (the windows are judged with τ fitted per window and the network's d, the estimated path),
`learned` (τ̂, d̂ used as if told), `told` (the told values, confirmed by the windows or not yet contradicted).
The tyres: undecided (each window fits both and keeps the better), then `linear` or `pacejka`.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..core.datasets import atomic_write_text
from ..files import read_side_file
from ..identification.actuator import Z95, PooledActuator, PooledEstimate, lag_profiles
from ..identification.graybox import friction_start
from .families import Actuator
from .settings import TunerSettings

__all__ = ["ActuatorLearner", "ActuatorStore", "TyreEvidence", "STATES", "TYRE_STATES", "STATE_VERSION",
           "RELEARN_AFTER"]

STATES = ("learning", "learned", "told")
STATE_VERSION = 1
RELEARN_AFTER = 3      # consecutive windows the learned actuator cannot explain but a free one can
TYRE_STATES = (None, "linear", "pacejka")


class TyreEvidence:
    """The car's tyre model from its accepted windows: their summed log-likelihood ratios of the Pacejka car's
    fit against the linear car's (`CarGrayBoxFit.tyre_log_ratio`), equal prior odds."""

    def __init__(self, log_ratio: float = 0.0, windows: int = 0) -> None:
        if not (math.isfinite(log_ratio) and isinstance(windows, int) and not isinstance(windows, bool)
                and windows >= 0):
            raise ValueError("tyre evidence: the log ratio must be finite and the windows a count")
        self.log_ratio, self.windows = float(log_ratio), windows

    def add(self, log_ratio: float) -> None:
        if math.isfinite(log_ratio):
            self.log_ratio += float(log_ratio)
            self.windows += 1

    def probability(self) -> float:
        """P(Pacejka tyres | the windows)."""
        z = self.log_ratio
        return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))

    def decided(self, settings: TunerSettings) -> str | None:
        if self.windows < settings.learn_min_windows:
            return None
        p = self.probability()
        if p >= settings.learned_tyre_probability:
            return "pacejka"
        return "linear" if 1.0 - p >= settings.learned_tyre_probability else None


class ActuatorLearner:
    def __init__(self, vehicle, noise_std: float, warn=None, described: bool = False) -> None:
        self.vehicle, self.noise_std = vehicle, float(noise_std)
        self.described = described          # not the network's car: each profile starts at the friction scan
        self.pool = PooledActuator(noise_std=self.noise_std)
        self.learned: PooledEstimate | None = None        # the estimate in use once learned
        self.verdict: str | None = None                   # on told values: "agrees" or "disagrees"
        self.misfits = 0                                  # consecutive windows the learned actuator misfits
        self.warn = warn or (lambda text: None)           # one line, at WARN, for what the user must know
        self.changes = 0                                  # counts changes of the pool (the node keeps it then)
        self.tyres = TyreEvidence()

    def _say(self, text: str) -> None:
        self.warn(text)

    def state(self, settings: TunerSettings) -> str:
        told = settings.actuator_lag >= 0 and settings.sensor_delay >= 0
        if told and (settings.trust_told or self.verdict != "disagrees"):
            return "told"
        return "learned" if self.learned is not None else "learning"

    def actuator_known(self, settings: TunerSettings) -> bool:
        """Whether the windows are judged with a lag and latency the tuner can rely on: learned, or told and
        confirmed (or taken as they are: `learn_actuator` off, `trust_told`). Only then is a window's evidence
        on the tyres the tyres': with the lag fitted per window, a misfit lag also moves the tyres' likelihoods
        (measured: +3.7 for a linear car whose window took 6 ms for its 30)."""
        state = self.state(settings)
        return state == "learned" or (state == "told" and (self.verdict == "agrees" or not settings.learn_actuator
                                                           or settings.trust_told))

    def tyre_model(self, settings: TunerSettings) -> str | None:
        """The tyre model the windows named, where the settings leave it to them."""
        return self.tyres.decided(settings) if settings.tyres == "learn" else None

    def actuator(self, settings: TunerSettings) -> Actuator:
        """The lag, latency and tyre model the refinement uses now."""
        tyres = self.tyre_model(settings)
        if self.state(settings) == "learned":          # the lag with its uncertainty (95 % half-width / 1.96)
            std = max(self.learned.lag_halfwidth / Z95, 1e-5) if settings.learned_lag_prior else None
            return Actuator(self.learned.lag, self.learned.delay, tyres, std)
        told = Actuator.told(settings)          # told, or while learning the told part only (if any)
        return Actuator(told.lag, told.delay, tyres)

    def learn_from(self, u, y, speed: float | None, plant: dict | None, settings: TunerSettings,
                   kind: str | None) -> None:
        """A judged window (`kind` of its refusal, None if accepted): its evidence on the actuator where it is
        worth its cost, or, once learned, a check of the learned actuator; an accepted window's evidence on the
        tyres; the state into `plant`."""
        if not plant or "actuator_lag" not in plant or speed is None:
            return
        if kind is None and "tyre_log_ratio" in plant and settings.tyres == "learn" and \
                self.tyres.decided(settings) is None and self.actuator_known(settings):
            self.tyres.add(plant["tyre_log_ratio"])
            self.changes += 1
            tyres = self.tyres.decided(settings)
            if tyres is not None:
                self._say(f"learned the car's tyres from {self.tyres.windows} windows: {tyres} (p "
                          f"{max(self.tyres.probability(), 1 - self.tyres.probability()):.3f})")
        if not settings.learn_actuator:
            plant.update(self.status(settings))
            return
        if self.state(settings) == "learned":
            self.check(u, y, speed, plant, settings, refused=kind == "consistency")
        if self.wants(settings):
            self.observe(u, y, speed, plant, settings)
        plant.update(self.status(settings))

    def wants(self, settings: TunerSettings) -> bool:
        """Whether the next window's evidence is worth its cost: while learning, once learned until the lag's
        interval has settled (`learned_lag_settle`), and while told values are not yet confirmed."""
        if not settings.learn_actuator:
            return False
        state = self.state(settings)
        if state == "learned":
            return self.learned.lag_halfwidth > settings.learned_lag_settle
        return state == "learning" or (state == "told" and self.verdict is None)

    def observe(self, u, y, speed: float, plant: dict, settings: TunerSettings) -> None:
        """One window the network estimated, at its speed: its profile joins the pool if some car of the family
        explains it (the best latency's fit within the consistency limit)."""
        profiles = self._profiles(u, y, speed, plant)
        if not self._explained(profiles, settings):
            return
        self.pool.add(profiles)
        self.changes += 1
        est = self.pool.estimate()
        if not self.known(est, settings):
            return
        if settings.actuator_lag >= 0 and settings.sensor_delay >= 0 and self.verdict is None:
            self._check_told(est, settings)
        if self.state(settings) in ("learning", "learned") or \
                (self.verdict == "disagrees" and not settings.trust_told):
            if self.learned is None:
                self._say(f"learned the car's actuator from {est.windows} windows: lag {_ms(est.lag)} +- "
                          f"{_ms(est.lag_halfwidth)} ms, latency {est.delay} samples "
                          f"(p {est.delay_probability[est.delay]:.2f})")
            self.learned = est

    def _profiles(self, u, y, speed: float, plant: dict) -> list:
        """The window's profiles in τ per latency, started at the network's own estimate (which does not depend on
        the actuator the tuner judged the window with)."""
        start = {k: plant.get(f"{k}_network", plant[k]) for k in ("mu", "mass_delta", "actuator_lag", "sensor_delay")}
        theta0 = (start["mu"], start["mass_delta"], start["actuator_lag"])
        if self.described:
            delay = int(np.clip(round(start["sensor_delay"]), 0, 2))
            theta0 = friction_start(u, y, speed, delay, theta0, self.vehicle)
        return lag_profiles(u, y, speed, theta0, float(start["sensor_delay"]), params=self.vehicle)

    def _explained(self, profiles: list, settings: TunerSettings) -> bool:
        """Some car of the family (the best latency's fit) explains the window within the consistency limit."""
        best = min(profiles, key=lambda p: p.cost)
        ratio = math.sqrt(best.cost / best.samples) / self.noise_std
        return settings.consistency_limit <= 0 or ratio <= settings.consistency_limit

    @staticmethod
    def known(est: PooledEstimate, settings: TunerSettings) -> bool:
        return (est.windows >= settings.learn_min_windows and est.lag_halfwidth <= settings.learned_lag_halfwidth
                and est.delay_probability[est.delay] >= settings.learned_delay_probability)

    def _check_told(self, est: PooledEstimate, settings: TunerSettings) -> None:
        lag_off = abs(settings.actuator_lag - est.lag) > max(est.lag_halfwidth, settings.learned_lag_halfwidth)
        if lag_off or settings.sensor_delay != est.delay:
            self.verdict = "disagrees"
            use = "keeps the told values (trust_told)" if settings.trust_told else "uses what it learned"
            self._say(f"the told actuator (actuator_lag {settings.actuator_lag:g} s, sensor_delay "
                      f"{settings.sensor_delay}) disagrees with {est.windows} windows (lag {_ms(est.lag)} +- "
                      f"{_ms(est.lag_halfwidth)} ms, latency {est.delay} samples, p "
                      f"{est.delay_probability[est.delay]:.2f}): the tuner {use}")
        else:
            self.verdict = "agrees"

    def check(self, u, y, speed: float, plant: dict, settings: TunerSettings, refused: bool) -> None:
        """Once learned, a window judged with the learned actuator: one refused as inconsistent that a car with
        another lag or latency explains is a misfit; RELEARN_AFTER in a row mean the hardware changed."""
        if not refused:
            self.misfits = 0
            return
        explained = self._explained(self._profiles(u, y, speed, plant), settings)
        self.misfits = self.misfits + 1 if explained else 0
        if self.misfits >= RELEARN_AFTER:
            old = self.learned
            self._say(f"{self.misfits} windows in a row fit no car with the learned actuator (lag {_ms(old.lag)} "
                      f"ms, latency {old.delay}) but fit one with another: the hardware changed, learning again")
            self.reset()

    def reset(self) -> None:
        self.pool, self.learned, self.verdict, self.misfits = PooledActuator(noise_std=self.noise_std), None, None, 0
        self.changes += 1

    def status(self, settings: TunerSettings) -> dict[str, float]:
        """What /tuner/plant and /tuner/status carry: the state (0 learning, 1 learned, 2 told) and the pool."""
        est = self.learned if self.learned is not None else self.pool.estimate()
        return {"actuator_state": float(STATES.index(self.state(settings))), "actuator_windows": float(est.windows),
                "actuator_lag_pooled": est.lag, "actuator_lag_halfwidth": est.lag_halfwidth,
                "sensor_delay_pooled": float(est.delay),
                "sensor_delay_probability": float(est.delay_probability[est.delay]),
                "tyres_state": float(TYRE_STATES.index(self.tyres.decided(settings))),
                "tyres_windows": float(self.tyres.windows), "tyres_pacejka_probability": self.tyres.probability()}

    def to_dict(self) -> dict:
        return {"version": STATE_VERSION, "pool": self.pool.to_dict(), "learned": self.learned is not None,
                "tyres": {"log_ratio": self.tyres.log_ratio, "windows": self.tyres.windows}}

    def restore(self, d: dict, settings: TunerSettings) -> None:
        """A state from `to_dict` (ValueError if it is not one)."""
        if not isinstance(d, dict) or d.get("version") != STATE_VERSION:
            raise ValueError(f"not an actuator state of version {STATE_VERSION}")
        pool = PooledActuator.from_dict(d["pool"])
        kept = d.get("tyres", {"log_ratio": 0.0, "windows": 0})     # a state kept before the tyres were learned
        try:
            tyres = TyreEvidence(float(kept["log_ratio"]), kept["windows"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not an actuator state: tyres {kept!r} ({e})") from None
        self.pool, self.tyres = pool, tyres
        self.pool.noise_std = self.noise_std
        est = self.pool.estimate()
        self.learned = est if d.get("learned") and self.known(est, settings) else None


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f}"


class ActuatorStore:
    """What the tuner learned of its car, kept in `<directory>/tuner_actuator.json` (written atomically)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.path = Path(directory) / "tuner_actuator.json"

    def load(self) -> dict | None:
        """The kept state; None if there is none; ValueError if the file is unusable."""
        if not self.path.exists() and not self.path.is_symlink():
            return None
        if self.path.is_symlink() or not self.path.is_file():
            raise ValueError(f"{self.path} is not a regular file")
        try:
            d = json.loads(read_side_file(self.path))
        except (OSError, ValueError) as e:                # unreadable, not text, not JSON, too large
            raise ValueError(f"{self.path}: not an actuator state ({type(e).__name__}: {str(e)[:120]})") from e
        if not isinstance(d, dict):
            raise ValueError(f"{self.path}: not an actuator state")
        return d

    def save(self, state: dict) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_text(self.path, json.dumps(state, indent=1) + "\n")

    def set_aside(self) -> Path | None:
        """Move an unusable file out of the way (kept as .unreadable), so nothing recorded is lost."""
        aside = self.path.with_name(self.path.name + ".unreadable")
        try:
            os.replace(self.path, aside)
        except OSError:
            return None
        return aside
