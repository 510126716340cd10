"""Benchmark: the time a model of the real-car family takes per window, on its own. Not a test: a measurement.

    taskset -c 0 .venv/bin/python benchmarks/e3_timing.py [--model models/e3_wavenet.pt] [--windows 300]
                                                          [--json FILE]

Run it on an idle machine, pinned to one core: `benchmarks/e3_accuracy.py` times the same calls but beside
its own work, and figures taken beside other runs were 3-6x these. Reports, one torch thread:
- the network, one window at a time (what the tuner node does each hop): p50 and p99 of `Predictor.predict`
  with the window's speed, and batched (all windows in one call) per window;
- the tuner's whole judgement of one window (`WindowTuner.judge`: the signal checks, the network, the
  refinement of its plant estimate on the window, the rule on the refined car and its gradient, the
  intervals), p50 and p99, with the car's actuator estimated and known.
Target: inference ≤ 0.5 ms p50.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from yaw_retuner.core.e3 import generate_e3
from yaw_retuner.identification.intervals import calibration_for
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.retuner import Actuator, TunerSettings, WindowTuner

TARGET_P50_MS = 0.5


def _pct(seconds: list[float]) -> dict:
    a = np.asarray(seconds) * 1e3
    return {"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/e3_wavenet.pt")
    ap.add_argument("--windows", type=int, default=300)
    ap.add_argument("--seed", type=int, default=37)
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.windows < 10:
        raise SystemExit("--windows must be at least 10")
    torch.set_num_threads(1)
    from yaw_retuner.core.blas import one_blas_thread
    one_blas_thread()                      # as every process of the project does
    p = Predictor(args.model, experiment="e3", threads=1)
    d = generate_e3(args.windows, args.seed)
    u, y, v = d["u"], d["y"], d["speed"]
    for i in range(20):                                   # warm: buffers, caches
        p.predict(u[i:i + 1], y[i:i + 1], speed=v[i:i + 1])
    single = []
    for i in range(args.windows):
        t0 = time.perf_counter()
        p.predict(u[i:i + 1], y[i:i + 1], speed=v[i:i + 1])
        single.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    p.predict(u, y, speed=v)
    batched = (time.perf_counter() - t0) / args.windows
    out = {"model": args.model, "windows": args.windows, "cpus": len(os.sched_getaffinity(0)),
           "network": {**_pct(single), "batched_ms": batched * 1e3}, "tuner": {}}
    stamps = np.arange(u.shape[1], dtype=np.int64) * 20_000_000
    for setting in ("estimated", "known"):
        cal, _ = calibration_for(args.model, "", setting)
        tuner = WindowTuner(p, TunerSettings(min_steer_frequency_hz=0.0, apply_mode="log_only"), intervals=cal)
        secs, refused = [], 0
        for i in range(args.windows):
            actuator = Actuator(float(d["actuator_lag"][i]), int(d["sensor_delay"][i])) if setting == "known" else None
            t0 = time.perf_counter()
            verdict = tuner.judge(stamps, u[i], y[i], np.full(u.shape[1], v[i]), actuator)
            secs.append(time.perf_counter() - t0)
            refused += verdict.reason is not None
        out["tuner"][setting] = {**_pct(secs), "refused": refused}
    n = out["network"]
    print(f"{args.model} on {args.windows} windows, one thread, {out['cpus']} CPU(s) allowed")
    print(f"network: one window p50 {n['p50_ms']:.3f} ms, p99 {n['p99_ms']:.3f} ms; batched {n['batched_ms']:.3f} "
          f"ms/window  [target p50 <= {TARGET_P50_MS} ms: {'met' if n['p50_ms'] <= TARGET_P50_MS else 'MISSED'}]")
    for setting, t in out["tuner"].items():
        print(f"tuner's judgement, actuator {setting}: p50 {t['p50_ms']:.1f} ms, p99 {t['p99_ms']:.1f} ms "
              f"({t['refused']} refused)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
