"""Gains scored on the plant that really ran: R on that plant, the errors against it, the margins achieved.

One helper for every place that scores: the `rule` command, the demo's summary, the bag replay and the
evaluations. The true plant is a `Plants` batch (the paper's twin or a car of the family, with its speed,
actuator, latency and tyres); for Pacejka tyres R and the margins are those of the zero-slip linearisation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analysis import loop_margins_tf
from .car import Plants, transfer_functions
from .rule import DEFAULT_SPEC, LoopShapingSpec, tune_transfer_functions
from .vehicle import NOMINAL, VehicleParams

__all__ = ["Score", "score_gains", "SPEC_TOLERANCE_DEG", "MIN_ANY_MARGIN_DEG"]

SPEC_TOLERANCE_DEG = 3.0      # a gain crossover within 80 ± 3° ...
MIN_ANY_MARGIN_DEG = 70.0     # ... and none below 70°


@dataclass(frozen=True)
class Score:
    """Per window (M,): the rule on the true plant, relative errors k̂/k − 1 and what the gains achieve."""

    kp_rule: np.ndarray
    ti_rule: np.ndarray
    crossover_rule_hz: np.ndarray
    crossover_reduced: np.ndarray
    kp_error: np.ndarray
    ti_error: np.ndarray
    ki_error: np.ndarray                 # ki = kp/Ti, well conditioned where the integral action is weak
    phase_margin_deg: np.ndarray         # at the gain crossover with the smallest margin
    crossover_hz: np.ndarray
    crossovers: np.ndarray
    stable: np.ndarray
    meets_spec: np.ndarray | None = None  # a crossover within 80 ± 3° and none below 70° (and a stable loop)

    @property
    def ki_rule(self) -> np.ndarray:
        return self.kp_rule / self.ti_rule

    def row(self, i: int) -> dict:
        """Window i as plain floats and bools (JSON), NaN as None."""
        out = {}
        for name in ("kp_rule", "ti_rule", "crossover_rule_hz", "kp_error", "ti_error", "ki_error",
                     "phase_margin_deg", "crossover_hz"):
            v = float(getattr(self, name)[i])
            out[name] = v if np.isfinite(v) else None
        out.update(crossover_reduced=bool(self.crossover_reduced[i]), crossovers=int(self.crossovers[i]),
                   stable=bool(self.stable[i]))
        return out


def score_gains(kp, ti, plants: Plants, params: VehicleParams = NOMINAL,
                spec: LoopShapingSpec = DEFAULT_SPEC) -> Score:
    """Score gains (M,) against R on `plants`; NaN or non-positive gains score NaN (and count as unstable)."""
    m = len(plants)
    kp = np.broadcast_to(np.asarray(kp, float), (m,))
    ti = np.broadcast_to(np.asarray(ti, float), (m,))
    tf = transfer_functions(plants, params)
    rule = tune_transfer_functions(tf, spec, reduce=plants.model == "car")
    ok = np.isfinite(kp) & np.isfinite(ti) & (kp > 0) & (ti > 0)
    pm, fc = np.full(m, np.nan), np.full(m, np.nan)
    count, stable, meets = np.zeros(m, np.int64), np.zeros(m, bool), np.zeros(m, bool)
    if ok.any():
        idx = np.flatnonzero(ok)
        lm = loop_margins_tf(kp[idx], ti[idx], tf.subset(idx))
        pm[idx], fc[idx], count[idx], stable[idx] = lm.phase_margin_deg, lm.crossover_hz, lm.crossovers, lm.stable
        rows, _, pms = lm.crossings
        near = np.bincount(rows, weights=np.abs(pms - spec.phase_margin_deg) <= SPEC_TOLERANCE_DEG, minlength=idx.size)
        low = np.bincount(rows, weights=pms < MIN_ANY_MARGIN_DEG, minlength=idx.size)
        meets[idx] = (near > 0) & (low == 0) & lm.stable
    with np.errstate(invalid="ignore", divide="ignore"):
        kp_err = np.where(ok, kp / rule.kp - 1.0, np.nan)
        ti_err = np.where(ok, ti / rule.ti - 1.0, np.nan)
        ki_err = np.where(ok, (kp / ti) / (rule.kp / rule.ti) - 1.0, np.nan)
    return Score(kp_rule=rule.kp, ti_rule=rule.ti, crossover_rule_hz=rule.crossover_hz,
                 crossover_reduced=np.asarray(rule.crossover_reduced), kp_error=kp_err, ti_error=ti_err,
                 ki_error=ki_err, phase_margin_deg=pm, crossover_hz=fc, crossovers=count, stable=stable,
                 meets_spec=meets)
