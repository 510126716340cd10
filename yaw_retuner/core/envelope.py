"""The gains rule R can produce for the plant family, per speed: the controller's own check on what it is sent.

Whatever a tuner proposes, gains the rule would never give any plant of the family at the measured speed are
not a re-tuning but a fault (or an attack): one message of kp = 10, Ti = 0.001 makes the steer swing between
its limits every sample. The envelope is R over a grid of the family — the paper's twin (μ, ΔM) and the real
car (μ, ΔM, actuator lag, latency), each over the ranges its data sets draw from — at speeds 10 to 35 m/s.
It takes ~1 min to compute, so it is computed once (`yaw-retuner envelope`) and shipped as
models/gain_envelope.json; a test recomputes rows of it. At run time the controller takes the rows that
bracket the measured speed (the lower bounds' minimum, the upper bounds' maximum) and widens them by a
stated margin; before any speed is measured, the envelope over all speeds.

The envelope bounds kp and Ti one by one; `PairCheck` judges the pair, by the margin it gives the family's
plants at the measured speed. A third, independent limit: the swaps within a window of time move each gain by
at most a factor (`StepBudget`, `limit_step`), so that even gains inside the envelope cannot jump from one
corner of it to the other at once; a larger change takes several windows.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files import read_side_file
from .analysis import loop_margins_tf
from .car import ACTUATOR_LAG_RANGE, SENSOR_DELAYS, SPEED_RANGE, Plants, transfer_functions
from .control_loop import KP_RANGE, TI_RANGE
from .rule import tune_plants
from .vehicle import MASS_DELTA_RANGE, MU_RANGE, NOMINAL, VehicleParams

__all__ = ["ENVELOPE_FILE", "ENVELOPE_SPEEDS", "GainEnvelope", "compute_envelope", "limit_step", "PairCheck",
           "PAIR_MIN_MARGIN_DEG", "StepBudget"]

ENVELOPE_FILE = "gain_envelope.json"
ENVELOPE_SPEEDS = tuple(float(v) for v in np.arange(SPEED_RANGE[0], SPEED_RANGE[1] + 0.5, 1.0))
FORMAT = "yaw_retuner.gain_envelope"


def _grid(model: str, speed: float, points: int, lags: int = 4) -> Plants:
    """The family's grid at one speed: `points` values of μ, about half as many of ΔM (at least 3); the car's
    also `lags` actuator lags and every latency."""
    mu = np.linspace(*MU_RANGE, points)
    dm = np.linspace(*MASS_DELTA_RANGE, max(3, points // 2))
    if model == "paper":
        m, d = np.meshgrid(mu, dm, indexing="ij")
        return Plants.make(m.ravel(), d.ravel(), np.full(m.size, speed), model="paper")
    lag = np.linspace(*ACTUATOR_LAG_RANGE, lags)
    m, d, a, s = np.meshgrid(mu, dm, lag, np.array(SENSOR_DELAYS), indexing="ij")
    return Plants.make(m.ravel(), d.ravel(), np.full(m.size, speed), a.ravel(), s.ravel().astype(int), model="car")


@dataclass(frozen=True)
class GainEnvelope:
    """Per speed (ascending), the range of kp and of Ti [s] that R gives over the family."""

    speed: np.ndarray
    kp_lo: np.ndarray
    kp_hi: np.ndarray
    ti_lo: np.ndarray
    ti_hi: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.speed)
        if n == 0 or any(len(a) != n for a in (self.kp_lo, self.kp_hi, self.ti_lo, self.ti_hi)):
            raise ValueError("an envelope needs one kp and Ti range per speed, and at least one speed")
        arrays = np.array([self.speed, self.kp_lo, self.kp_hi, self.ti_lo, self.ti_hi], dtype=float)
        if not np.all(np.isfinite(arrays)) or np.any(arrays <= 0):
            raise ValueError("an envelope's speeds and bounds must be finite and > 0")
        if np.any(np.diff(self.speed) <= 0):
            raise ValueError("an envelope's speeds must increase")
        if np.any(self.kp_lo >= self.kp_hi) or np.any(self.ti_lo >= self.ti_hi):
            raise ValueError("an envelope's lower bounds must lie below its upper bounds (a zero-width row would "
                             "refuse every gain)")
        for name, lo, hi, (a, b) in (("kp", self.kp_lo, self.kp_hi, KP_RANGE),
                                     ("Ti", self.ti_lo, self.ti_hi, TI_RANGE)):
            if np.any(lo < a) or np.any(hi > b):
                raise ValueError(f"an envelope's {name} bounds must lie in the controller's range [{a:g}, {b:g}] "
                                 f"(got [{lo.min():.3g}, {hi.max():.3g}]): a wider one bounds nothing")

    def bounds(self, speed: float | None, margin: float) -> tuple[float, float, float, float]:
        """(kp_lo, kp_hi, ti_lo, ti_hi) at `speed` (None: over all speeds), each widened by the factor
        (1 + margin). Between two rows, the wider of the two; outside the table, the nearest rows'."""
        last = len(self.speed) - 1
        if speed is None or not math.isfinite(speed):
            rows = slice(None)
        else:                                    # the rows at or just below and at or just above the speed
            below = min(max(int(np.searchsorted(self.speed, speed, side="right")) - 1, 0), last)
            above = min(int(np.searchsorted(self.speed, speed, side="left")), last)
            rows = slice(min(below, above), max(below, above) + 1)
        f = 1.0 + margin
        return (float(self.kp_lo[rows].min()) / f, float(self.kp_hi[rows].max()) * f,
                float(self.ti_lo[rows].min()) / f, float(self.ti_hi[rows].max()) * f)

    def problem(self, kp: float, ti: float, speed: float | None, margin: float) -> str | None:
        """None if (kp, Ti) lies in the envelope at `speed` widened by `margin`, else why not."""
        kp_lo, kp_hi, ti_lo, ti_hi = self.bounds(speed, margin)
        where = "at any speed" if speed is None else f"at {speed:.3g} m/s"
        if not kp_lo <= kp <= kp_hi:
            return (f"kp = {kp:.4g} outside [{kp_lo:.4g}, {kp_hi:.4g}], what the rule gives the family {where} "
                    f"(margin {margin:.0%})")
        if not ti_lo <= ti <= ti_hi:
            return (f"Ti = {ti:.4g} s outside [{ti_lo:.4g}, {ti_hi:.4g}] s, what the rule gives the family "
                    f"{where} (margin {margin:.0%})")
        return None

    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": 1, "speed": self.speed.tolist(), "kp_lo": self.kp_lo.tolist(),
                "kp_hi": self.kp_hi.tolist(), "ti_lo": self.ti_lo.tolist(), "ti_hi": self.ti_hi.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> GainEnvelope:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"not a gain envelope (format {d.get('format') if isinstance(d, dict) else d!r})")
        try:
            return cls(*(np.asarray(d[k], dtype=float) for k in ("speed", "kp_lo", "kp_hi", "ti_lo", "ti_hi")))
        except (KeyError, TypeError) as e:
            raise ValueError(f"gain envelope lacks or garbles {e}") from None

    @classmethod
    def load(cls, path: str | Path) -> GainEnvelope:
        """From a JSON file; ValueError (with the file's name) if it is unreadable or not an envelope."""
        try:
            return cls.from_dict(json.loads(read_side_file(path)))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None


def compute_envelope(speeds=ENVELOPE_SPEEDS, points: int = 9, params: VehicleParams = NOMINAL) -> GainEnvelope:
    """R over the family's grid (`points` values of μ, about half as many of ΔM) at each speed; of the paper's
    twin and the car family on the paper's car, of the car family alone on another car (`params`)."""
    rows = []
    models = ("paper", "car") if params == NOMINAL else ("car",)
    for v in speeds:
        kp, ti = [], []
        for model in models:
            g = tune_plants(_grid(model, float(v), points), params)
            ok = g.feasible & np.isfinite(g.kp) & np.isfinite(g.ti)
            kp.append(g.kp[ok])
            ti.append(g.ti[ok])
        kp_all, ti_all = np.concatenate(kp), np.concatenate(ti)
        rows.append((float(v), kp_all.min(), kp_all.max(), ti_all.min(), ti_all.max()))
    a = np.array(rows)
    return GainEnvelope(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])


def limit_step(current: tuple[float, float], proposed: tuple[float, float],
               max_ratio: float) -> tuple[float, float, bool]:
    """(kp, Ti) moved from `current` towards `proposed` by at most the factor `max_ratio` per gain (0: no
    limit), and whether a gain was limited. A proposal beyond the limit is reached over several swaps: the
    tuner proposes it again from the gains then in force."""
    if max_ratio <= 0:
        return proposed[0], proposed[1], False
    out = []
    for old, new in zip(current, proposed):
        out.append(min(max(new, old / max_ratio), old * max_ratio))
    return out[0], out[1], (out[0], out[1]) != (proposed[0], proposed[1])


PAIR_MIN_MARGIN_DEG = 70.0     # the least phase margin a pair must give on some plant of the family


class PairCheck:
    """The gains judged as a pair: (kp, Ti) is admitted at a measured speed only if, on some plant of a grid of
    the family at that speed (the twin and the car: μ, ΔM, lag, latency over their ranges), the loop is stable
    with a phase margin of at least `min_margin_deg` at every gain crossover. Every pair R gives has 80° on its
    own plant and at least 80° on some plant of the grid (measured: 80.3° at worst over 600 plants of the
    family); a pair that is inside the kp and Ti ranges separately but that R never gives (kp 1.04, Ti 0.050 at
    20 m/s: 25° at 17.5 Hz on its plant, 48° at best on the grid) is refused. The grid's transfer functions
    are kept per speed (to 0.1 m/s)."""

    def __init__(self, min_margin_deg: float = PAIR_MIN_MARGIN_DEG, points: int = 5,
                 grid_points: int = 400, params: VehicleParams = NOMINAL) -> None:
        self.min_margin_deg, self.points, self.grid_points = float(min_margin_deg), int(points), int(grid_points)
        self.params = params                  # another car than the paper's: its car family's grid alone
        self._tf: dict[float, object] = {}
        self._last: tuple[float, int, int] | None = None     # (speed key, grid, row) of the last best margin

    def _grids(self, key: float) -> list:
        """The grids at a speed key, each with the vehicle it is sampled for: the car's family, and for the paper's
        car also the twin's."""
        grids = [(_grid("car", key, self.points, lags=3), self.params)]
        if self.params == NOMINAL:
            grids.append((_grid("paper", key, self.points), NOMINAL))
        return grids

    def _plants(self, speed: float):
        key = round(speed, 1)
        if key not in self._tf:
            if len(self._tf) > 64:
                self._tf.clear()
            self._tf[key] = tuple(transfer_functions(plants, params) for plants, params in self._grids(key))
        return self._tf[key]

    def _plant(self, speed: float, grid: int, row: int):
        """One plant of a grid at `speed` (its transfer function): the kept grid's where it is kept, else that
        plant alone, sampled without the rest of its grid."""
        key = round(speed, 1)
        if key in self._tf:
            return self._tf[key][grid].subset([row])
        plants, params = self._grids(key)[grid]
        return transfer_functions(plants.subset([row]), params)

    def _margins(self, kp: float, ti: float, tf) -> np.ndarray:
        """The pair's phase margin [deg] on each plant of `tf`, −inf where the loop is unstable or has none."""
        lm = loop_margins_tf(kp, ti, tf, grid_points=self.grid_points)
        ok = np.asarray(lm.stable) & np.isfinite(lm.phase_margin_deg)
        return np.where(ok, np.asarray(lm.phase_margin_deg, float), -math.inf)

    def best_margin(self, kp: float, ti: float, speed: float) -> float:
        """The largest phase margin [deg] the pair gives a plant of the grid at `speed` with a stable loop."""
        best = -math.inf
        for i, tf in enumerate(self._plants(speed)):
            margins = self._margins(kp, ti, tf)
            row = int(np.argmax(margins))
            if margins[row] > best:
                best, self._last = float(margins[row]), (round(speed, 1), i, row)
        return best

    def problem(self, kp: float, ti: float, speed: float | None) -> str | None:
        """None where the pair is admitted, else why not. The plant of the grid that gave the last judged pair its
        best margin is tried first, at this speed (the same μ, ΔM, lag and latency; at another speed sampled
        alone): a tuner's next pair is admitted on it nearly always (one plant instead of the grid's 150, and at
        a new speed without sampling the grid there: 20 against 4 ms, 2026-12-25); only a pair it does not admit
        is judged on the whole grid, so the verdict is the grid's."""
        if speed is None or not math.isfinite(speed) or speed <= 0:
            return "no measured speed to judge the gains at: the gains in force are held"
        last = self._last
        if last is not None and self._margins(kp, ti, self._plant(speed, last[1], last[2]))[0] >= self.min_margin_deg:
            self._last = (round(speed, 1), last[1], last[2])
            return None
        best = self.best_margin(kp, ti, speed)
        if best < self.min_margin_deg:
            what = "no plant of the family gives a stable loop" if best == -math.inf else \
                f"the best phase margin they give a plant of the family is {best:.1f} deg"
            return (f"kp = {kp:.4g}, Ti = {ti:.4g} s at {speed:.3g} m/s: {what} (at least "
                    f"{self.min_margin_deg:g} deg; R gives 80 deg on its own plant)")
        return None


class StepBudget:
    """The step limit over a window of time, not per message: the gains put in force within `window_ns` stay
    within the factor `max_ratio` of the gains in force at the window's start (the oldest swap's predecessor
    in it), however many swaps come."""

    def __init__(self, max_ratio: float, window_ns: int) -> None:
        self.max_ratio, self.window_ns = float(max_ratio), int(window_ns)
        self._swaps: list[tuple[int, tuple[float, float]]] = []   # (stamp, the gains before that swap)

    def limit(self, stamp: int, current: tuple[float, float],
              proposed: tuple[float, float]) -> tuple[float, float, bool]:
        """`proposed` limited against the reference gains of the window ending at `stamp`."""
        self._swaps = [s for s in self._swaps if s[0] > stamp - self.window_ns]
        return limit_step(self._swaps[0][1] if self._swaps else current, proposed, self.max_ratio)

    def applied(self, stamp: int, before: tuple[float, float]) -> None:
        """A swap at `stamp` from the gains `before`."""
        self._swaps.append((stamp, before))
