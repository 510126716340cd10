"""The tuner's judgement of many windows offline, as independent tasks (`parallel.Tasks`): chunks of windows, each
judged by a tuner built in the task's process from the model file, so the same code serves one process or a
cluster, with the same figures whatever ran the chunks.

- `judge_all`: a model of the real-car family, `judge_windows` on each window alone (the network on that
  window, then the refinement and the trust checks): no window's result depends on another's.
- `consistency_all`: a model of the paper's twin, the consistency check of each window with the network's
  estimate, which the caller computes for all windows at once (the network's batch is the serial run's).
"""
from __future__ import annotations

import numpy as np

from .tuner import judge_windows, offline_tuner

__all__ = ["CHUNK", "judge_all", "consistency_all"]

CHUNK = 40                 # windows per task (the E3 tuner: ~1-2 s of work on this machine)


def _judge_task(path: str, experiment: str | None, u, y, speed, actuator_lag, sensor_delay, pacejka) -> dict:
    from ..learning.predictor import cached_predictor
    return judge_windows(cached_predictor(path, experiment), u, y, speed, actuator_lag, sensor_delay, pacejka=pacejka)


def _cut(x, sl):
    return None if x is None else x[sl]


def judge_all(path: str, experiment: str | None, u: np.ndarray, y: np.ndarray, speed: np.ndarray,
              actuator_lag=None, sensor_delay=None, pacejka=None, scheduler: str | None = None) -> dict:
    """`judge_windows` of the model file `path` over windows (M, N) in chunks of CHUNK, in this process or on
    `scheduler`; the chunks' results joined in window order."""
    from ..parallel import Tasks, chunks
    with Tasks(scheduler) as tasks:
        parts = tasks.map(_judge_task, [(path, experiment, u[sl], y[sl], speed[sl], _cut(actuator_lag, sl),
                                         _cut(sensor_delay, sl), _cut(pacejka, sl)) for sl in chunks(len(u), CHUNK)],
                          desc="windows judged", unit="chunk")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _consistency_task(path: str, experiment: str | None, u, y, kp, ti) -> dict:
    from ..identification.consistency import check_consistency
    from ..learning.predictor import cached_predictor
    tuner = offline_tuner(cached_predictor(path, experiment), path, "none")
    inverse, limit, steps = tuner.family.inverse, tuner.settings.consistency_limit, tuner.settings.refine_steps
    sigma = float(tuner.predictor.spec["noise_std"])
    keys = ("keep", "mu", "mass_delta", "kp_scale", "ti_scale", "mu_scale", "mass_delta_scale")
    out = {k: np.empty(len(u), bool if k == "keep" else float) for k in keys}
    for i in range(len(u)):
        c = check_consistency(u[i], y[i], kp[i], ti[i], sigma, inverse, steps)
        out["keep"][i] = c.ratio <= limit                          # the windows the tuner would accept
        out["mu"][i], out["mass_delta"][i] = c.mu, c.mass_delta
        out["kp_scale"][i], out["ti_scale"][i] = c.log_gain_std(inverse)
        out["mu_scale"][i], out["mass_delta_scale"][i] = np.sqrt(np.maximum(np.diag(c.cov), 0.0))
    return out


def consistency_all(path: str, experiment: str | None, u: np.ndarray, y: np.ndarray, kp: np.ndarray,
                    ti: np.ndarray, scheduler: str | None = None) -> dict:
    """The twin tuner's consistency check of each window (M, N) with the network's kp, Ti (M,), in chunks of
    CHUNK, in this process or on `scheduler`: keep (the tuner would accept), μ̂, ΔM̂ and the four scales."""
    from ..parallel import Tasks, chunks
    with Tasks(scheduler) as tasks:
        parts = tasks.map(_consistency_task, [(path, experiment, u[sl], y[sl], kp[sl], ti[sl])
                                              for sl in chunks(len(u), CHUNK)], desc="windows checked", unit="chunk")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
