"""The car's actuator from a drive: every window judged as the tuner judges it while learning (the actuator
estimated on the window), and the windows' evidence pooled by the same `ActuatorLearner` the tuner node runs
(`yaw-retuner identify`). Unlike the node, which stops pooling once it knows the actuator, this pools every
window it is given and reports after how many windows the node would have known it."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .families import Actuator
from .settings import TunerSettings
from .tuner import WindowTuner

__all__ = ["identify_actuator"]


def identify_actuator(predictor, windows, intervals=None, settings: TunerSettings | None = None) -> dict:
    """`windows`: (stamps [ns], u, y, speeds per sample) of one car. Returns the pooled estimate with its
    interval, the windows used and refused (by the kind of refusal), and the tuner parameters to paste."""
    settings = replace(settings or TunerSettings(), apply_mode="log_only", actuator_lag=-1.0, sensor_delay=-1)
    tuner = WindowTuner(predictor, settings, intervals)
    learner = tuner.learner
    if learner is None:
        raise ValueError(f"{predictor.path} is a model of {predictor.experiment}: only a model of the real-car "
                         "family (e3) estimates a car's actuator")
    total, refused, known_after = 0, {}, None
    for stamps, u, y, speeds in windows:
        total += 1
        v = tuner.judge(stamps, u, y, speeds, Actuator())
        if not v.plant or "actuator_lag" not in v.plant or v.speed is None:
            refused[v.kind or "refused"] = refused.get(v.kind or "refused", 0) + 1
            continue
        before = learner.pool.windows
        learner.observe(u, y, v.speed, v.plant, settings)
        if learner.pool.windows == before:
            refused["no car of the family"] = refused.get("no car of the family", 0) + 1
        if known_after is None and learner.learned is not None:
            known_after = total
    est = learner.pool.estimate()
    out = {"windows": total, "used": est.windows, "refused": refused,
           "actuator_lag_s": None if not est.windows else float(est.lag),
           "actuator_lag_halfwidth_s": None if not est.windows else float(est.lag_halfwidth),
           "sensor_delay": int(est.delay) if est.windows else None,
           "sensor_delay_probability": {str(d): float(p) for d, p in est.delay_probability.items()},
           "lag_by_delay_s": {str(d): float(t) for d, t in est.lag_by_delay.items()},
           "known": bool(est.windows and learner.known(est, settings)), "known_after_windows": known_after,
           "state": learner.to_dict()}
    if est.windows:
        out["ros_args"] = f"-p actuator_lag:={np.round(est.lag, 4):g} -p sensor_delay:={est.delay}" + \
            (f" -p vehicle:={settings.vehicle}" if settings.vehicle else "")
    return out
