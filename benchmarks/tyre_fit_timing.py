"""Benchmark: what fitting the tyres' curve costs the tuner's decision. Not a test: a measurement.

    .venv/bin/python benchmarks/tyre_fit_timing.py [--windows 60] [--repeats 2]

The same fresh E3 windows through three tuners that differ only in `tyres` (linear: the linear car alone;
either: both fits, the better kept, what a tuner does until it has named its car's tyres; pacejka: the
Pacejka fit, once named), one torch thread, the actuator told, interleaved window by window so that the three
share the machine's state. Reports each p50 of `WindowTuner.judge` and its ratio to linear's (only ratios
compare across days).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=77)
    a = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core.blas import one_blas_thread
    one_blas_thread()                      # as every process of the project does
    from yaw_retuner.core.e3 import generate_e3
    from yaw_retuner.identification.intervals import calibrations_for
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import Actuator, TunerSettings, WindowTuner
    model = str(shipped_model("e3_wavenet.pt"))
    p = Predictor(model, experiment="e3", threads=1)
    cals, _ = calibrations_for(model, "", ("known", "estimated"))
    w = generate_e3(a.windows, a.seed)
    n = w["u"].shape[1]
    stamps = np.arange(n, dtype=np.int64) * 20_000_000
    tuners = {t: WindowTuner(p, TunerSettings(apply_mode="log_only", tyres=t, min_steer_rms_deg=0.0,
                                              min_steer_frequency_hz=0.0, oscillation_limit=0.0), cals)
              for t in ("linear", "either", "pacejka")}
    times = {t: [] for t in tuners}
    for _ in range(a.repeats):
        for i in range(a.windows):
            actuator = Actuator(float(w["actuator_lag"][i]), int(w["sensor_delay"][i]))
            for t, tuner in tuners.items():
                t0 = time.perf_counter()
                tuner.judge(stamps, w["u"][i], w["y"][i], np.full(n, float(w["speed"][i])), actuator)
                times[t].append(time.perf_counter() - t0)
    base = float(np.median(times["linear"]))
    out = {"date": time.strftime("%Y-%m-%d"), "windows": a.windows * a.repeats,
           **{t: {"p50_ms": 1e3 * float(np.median(v)), "ratio_to_linear": float(np.median(v)) / base}
              for t, v in times.items()}}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
