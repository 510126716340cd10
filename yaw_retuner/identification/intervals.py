"""95 % intervals on a window's gains and plant estimate, calibrated by split conformal prediction.

Each window gives a scale per quantity: for μ̂ and ΔM̂ the standard deviation that the consistency check's
Gauss-Newton Jacobian implies (σ̂² (JᵀJ)⁻¹, σ̂ the residual's rms); for log kp and log Ti that deviation
carried through the rule's gradient, floored by the network's own typical error c (the median |log error|
on the calibration windows), s = sqrt(s_Θ² + c²). The network's error is mostly its own, not the noise's
(0.6 % rms against a noise-limited 0.15 %), so the scale alone under-covers the well-excited windows and
over-covers the others; the floor makes the coverage even across them (measured in docs/trust.md).

The score of a calibration window is |error| / s; q is its ⌈(n + 1)·0.95⌉-th smallest value, and a fresh
window's interval is estimate · exp(± q·s) for the gains (± q·s for μ and ΔM). On exchangeable windows
(fresh windows of the same family) the coverage is then at least 95 % and at most 95 % + 1/(n + 1).

A calibration of a model of the real-car family also holds one per tyre model the refinement fitted (`by_tyre`:
the windows whose fit was the linear car's, and the Pacejka car's), and a window's interval takes the one of
its own fit: the Pacejka car's output error is a model of the tyre's curve fitted on a few steps from the linear
fit, and its errors are larger for the same scale (measured in docs/trust.md). One calibration for both made the
Pacejka windows' intervals cover 93-94 % and the linear windows' 95-96 %.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..files import read_side_file

__all__ = ["IntervalCalibration", "IntervalError", "calibrate", "conformal_quantile", "sidecar_path",
           "calibration_for", "calibrations_for", "CALIBRATION_VERSION"]

CALIBRATION_VERSION = 1
Q_MIN, Q_MAX, FLOOR_MAX = 0.5, 50.0, 0.5        # what a calibration can produce (IntervalCalibration.implausible)
GAINS = ("kp", "ti")
PLANT = ("mu", "mass_delta")
TYRE_GROUPS = ("linear", "pacejka")     # the tyre models of a refinement's fit (graybox.CarGrayBoxFit.tyre)


class IntervalError(ValueError):
    """A calibration file that cannot be used (missing, malformed, of another model)."""


def conformal_quantile(scores: np.ndarray, level: float) -> float:
    """The ⌈(n + 1)·level⌉-th smallest score (split conformal); inf when n is too small for the level."""
    s = np.sort(np.asarray(scores, float))
    k = math.ceil((len(s) + 1) * level)
    return float(s[k - 1]) if k <= len(s) else math.inf


def sidecar_path(model: str | Path, actuator: str | None = None) -> Path:
    """Where a model's calibration lives by default: models/e2_wavenet.pt → models/e2_wavenet.intervals.json.
    A model of the real-car family has one per actuator setting of the tuner: `actuator` "known" (or None)
    MODEL.intervals.json, "estimated" MODEL.estimated.intervals.json."""
    if actuator not in (None, "known", "estimated"):
        raise ValueError(f"actuator must be None, 'known' or 'estimated', got {actuator!r}")
    p = Path(model)
    return p.with_name(p.stem + (".estimated" if actuator == "estimated" else "") + ".intervals.json")


def calibration_for(model: str | Path, choice: str | None,
                    actuator: str | None = None) -> tuple["IntervalCalibration | None", str]:
    """The calibration a tuner of `model` uses and its path: `choice` '' (or None) the model's own
    (`sidecar_path(model, actuator)`, `actuator` the tuner's setting for a model of the real-car family) if it
    exists, 'none' none, else that file (which must load: IntervalError)."""
    if choice == "none":
        return None, ""
    path = Path(choice) if choice else sidecar_path(model, actuator)
    if not choice and not path.is_file():
        return None, ""
    return IntervalCalibration.load(path, model), str(path)


def calibrations_for(model: str | Path, choice: str | None, settings=(None,)) -> tuple[dict, list[str]]:
    """The calibrations a tuner of `model` may use, by actuator setting, and their paths: `choice` '' (or None)
    the model's own for each of `settings` that exists (("known", "estimated") for a model of the real-car
    family, whose tuner moves from one to the other as it learns its car), 'none' none, a file that one, or
    several files joined by os.pathsep (as /tuner/status records them)."""
    if choice == "none":
        return {}, []
    if choice:
        cals = [(IntervalCalibration.load(p, model), p) for p in str(choice).split(os.pathsep) if p]
        return {c.actuator: c for c, _ in cals}, [p for _, p in cals]
    out, paths = {}, []
    for setting in settings:
        cal, path = calibration_for(model, "", setting)
        if cal is not None:
            out[cal.actuator], paths = cal, paths + [path]
    return out, paths


def _sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class IntervalCalibration:
    level: float
    q: dict            # quantity → conformal quantile of |error| / scale
    floor: dict        # gain → c, the network's median |log error| (0 for μ, ΔM)
    windows: int
    model_sha256: str
    source: str        # the calibration windows (file, or the dataset's spec)
    version: int = CALIBRATION_VERSION
    # models of the real-car family: the tuner's actuator setting the windows were judged with ("known":
    # each car's lag and latency told, "estimated"); the tuner uses the calibration only with the same. None:
    # a twin model's.
    actuator: str | None = None
    # tyre model of the window's fit → {"q": ..., "floor": ..., "windows": n}: the same calibration of those
    # windows alone (models of the real-car family; empty: one calibration for every window)
    by_tyre: dict = field(default_factory=dict)

    def for_tyre(self, tyre: str | None) -> "IntervalCalibration":
        """The calibration of the windows whose fit had this tyre model, where there is one; else this one."""
        part = self.by_tyre.get(tyre) if tyre else None
        if part is None:
            return self
        return replace(self, q=dict(part["q"]), floor=dict(part["floor"]), windows=int(part["windows"]), by_tyre={})

    def implausible(self) -> str | None:
        """Why these values cannot come from `calibrate`, if they cannot. A quantile below Q_MIN would mean the
        windows' 95 % errors stay within half of their own scale, a covariance 4x too pessimistic on every
        window (genuine ones: 1.6-2.7); above Q_MAX, 50 scales; a floor above FLOOR_MAX, a median error of
        the network of 50 %; fewer windows than the level needs."""
        if not 0.5 <= self.level < 1.0:
            return f"level {self.level!r} outside [0.5, 1)"
        if self.windows < min_windows(self.level):
            return f"{self.windows} windows are too few for a {self.level:.0%} interval"
        for name, v in self.q.items():
            if not Q_MIN <= v <= Q_MAX:
                return f"quantile {name} = {v:.3g} outside [{Q_MIN:g}, {Q_MAX:g}]"
        for name, v in self.floor.items():
            if v > FLOOR_MAX:
                return f"floor {name} = {v:.3g} above {FLOOR_MAX:g}"
        for tyre in self.by_tyre:
            problem = self.for_tyre(tyre).implausible()
            if problem:
                return f"tyres {tyre}: {problem}"
        return None

    def describe(self) -> str:
        """One line for the log: the setting it is for, its level, windows and quantiles."""
        q = ", ".join(f"{k} {v:.3g}" for k, v in self.q.items())
        groups = "; ".join(f"{t} tyres ({p['windows']} windows): q kp {p['q']['kp']:.3g}, ti {p['q']['ti']:.3g}"
                           for t, p in self.by_tyre.items())
        return (f"{self.level:.0%} intervals for the actuator {self.actuator or '(twin)'} from {self.windows} "
                f"windows ({self.source}): q {q}" + (f"; {groups}" if groups else ""))

    def gain_halfwidth(self, name: str, log_std: float) -> float:
        """Half-width of the interval of log(gain): q·sqrt(s² + c²)."""
        return self.q[name] * math.sqrt(log_std ** 2 + self.floor[name] ** 2)

    def gain_interval(self, name: str, value: float, log_std: float) -> tuple[float, float, float]:
        """(low, high, relative half-width) of a gain."""
        w = self.gain_halfwidth(name, log_std)
        return value * math.exp(-w), value * math.exp(w), w

    def plant_interval(self, name: str, value: float, std: float) -> tuple[float, float]:
        w = self.q[name] * std
        return value - w, value + w

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        from ..files import atomic_write_text
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path, model: str | Path | None = None) -> "IntervalCalibration":
        """Read a calibration; with `model`, refuse one made for another model file."""
        try:
            d = json.loads(read_side_file(path))
        except OSError as e:
            raise IntervalError(f"cannot read the interval calibration {path}: {e.strerror or e}") from None
        except json.JSONDecodeError as e:
            raise IntervalError(f"{path} is not JSON: {e}") from None
        except UnicodeDecodeError as e:
            raise IntervalError(f"{path} is not text: {e}") from None
        except ValueError as e:                              # too large to be one
            raise IntervalError(str(e)) from None
        try:
            if d.get("version") != CALIBRATION_VERSION:
                raise IntervalError(f"{path}: calibration version {d.get('version')!r}, this program reads "
                                    f"{CALIBRATION_VERSION}")
            cal = cls(level=float(d["level"]), q={k: float(d["q"][k]) for k in GAINS + PLANT},
                      floor={k: float(d["floor"][k]) for k in GAINS}, windows=int(d["windows"]),
                      model_sha256=str(d["model_sha256"]), source=str(d["source"]),
                      actuator=None if d.get("actuator") is None else str(d["actuator"]),
                      by_tyre={str(t): {"q": {k: float(v["q"][k]) for k in GAINS + PLANT},
                                        "floor": {k: float(v["floor"][k]) for k in GAINS},
                                        "windows": int(v["windows"])}
                               for t, v in dict(d.get("by_tyre") or {}).items()})
            if not set(cal.by_tyre) <= set(TYRE_GROUPS):
                raise IntervalError(f"{path}: by_tyre names {sorted(cal.by_tyre)}, this program knows "
                                    f"{', '.join(TYRE_GROUPS)}")
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            if isinstance(e, IntervalError):
                raise
            raise IntervalError(f"{path}: not an interval calibration ({type(e).__name__}: {e})") from None
        parts = [cal] + [cal.for_tyre(t) for t in cal.by_tyre]
        if not all(math.isfinite(v) and v > 0 for c in parts for v in c.q.values()) or \
                not all(math.isfinite(v) and v >= 0 for c in parts for v in c.floor.values()):
            raise IntervalError(f"{path}: quantiles must be finite and > 0, floors finite and >= 0")
        problem = cal.implausible()
        if problem:
            raise IntervalError(f"{path}: {problem}: not what a calibration of this method produces")
        if model is not None and cal.model_sha256 != _sha256(model):
            raise IntervalError(f"{path} was calibrated for another model than {model} (sha256 differs): "
                                "run `yaw-retuner calibrate` for this one")
        return cal


def calibrate(estimates: dict, truth: dict, scales: dict, model: str | Path, source: str,
              level: float = 0.95, actuator: str | None = None, tyres=None) -> IntervalCalibration:
    """The calibration from windows' estimates, true values and scales (dicts of (M,) arrays keyed by
    kp, ti, mu, mass_delta; the gains' scales are the log-gain deviations s_Θ). `tyres` (M,) the tyre model
    of each window's fit (TYRE_GROUPS): also one calibration per tyre model of at least `min_windows(level)`
    windows."""
    if not 0.5 <= level < 1.0:
        raise ValueError(f"level must lie in [0.5, 1), got {level!r}")
    n = len(estimates["kp"])
    if n < min_windows(level):
        raise ValueError(f"{n} windows are too few for a {level:.0%} interval (need at least "
                         f"{min_windows(level)})")
    q, floor = _quantiles(estimates, truth, scales, level)
    by_tyre = {}
    if tyres is not None:
        tyres = np.asarray(tyres)
        if tyres.shape != (n,) or not np.isin(tyres, TYRE_GROUPS).all():
            raise ValueError(f"tyres must be ({n},) of {', '.join(TYRE_GROUPS)}")
        for t in TYRE_GROUPS:
            sel = tyres == t
            if sel.sum() >= min_windows(level):
                part = ({k: np.asarray(v)[sel] for k, v in d.items()} for d in (estimates, truth, scales))
                tq, tf = _quantiles(*part, level)
                by_tyre[t] = {"q": tq, "floor": tf, "windows": int(sel.sum())}
    return IntervalCalibration(level=float(level), q=q, floor=floor, windows=int(n), model_sha256=_sha256(model),
                               source=source, actuator=actuator, by_tyre=by_tyre)


def min_windows(level: float) -> int:
    """The fewest windows a `level` interval can be calibrated on."""
    return math.ceil(1 / (1 - level))


def _quantiles(estimates: dict, truth: dict, scales: dict, level: float) -> tuple[dict, dict]:
    q, floor = {}, {}
    for g in GAINS:
        err = np.abs(np.log(np.asarray(estimates[g], float) / np.asarray(truth[g], float)))
        floor[g] = float(np.median(err))
        q[g] = conformal_quantile(err / np.sqrt(np.asarray(scales[g], float) ** 2 + floor[g] ** 2), level)
    for k in PLANT:
        err = np.abs(np.asarray(estimates[k], float) - np.asarray(truth[k], float))
        q[k] = conformal_quantile(err / np.asarray(scales[k], float), level)
    return q, floor
