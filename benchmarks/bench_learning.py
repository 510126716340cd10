"""Benchmark of the learned tuner: inference time per window, single thread, against the
gray-box identification it replaces. Not a test: a measurement.

Prints, for each model: median and p99 latency of one window (what the tuner node does every hop),
the batched cost per window, and the speed-up over the gray-box median measured in the same run.
Targets: ≤ 0.3 ms per window and ≥ 30 x faster than the gray-box median.

    .venv/bin/python benchmarks/bench_learning.py [--models models/e1_wavenet.pt ...] [--windows 300]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from yaw_retuner.core import generate_e1, tune
from yaw_retuner.identification.graybox import graybox_fit
from yaw_retuner.learning.predictor import Predictor


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["models/e1_wavenet.pt", "models/e1_wavenet_paper.pt",
                                                   "models/e1_cnn.pt"])
    p.add_argument("--windows", type=int, default=300)
    args = p.parse_args()
    torch.set_num_threads(1)
    d = generate_e1(args.windows, seed=99)
    gb = []
    for i in range(min(args.windows, 100)):
        t0 = time.perf_counter()
        f = graybox_fit(d["u"][i], d["y"][i])
        tune(f.mu, f.mass_delta)
        gb.append(time.perf_counter() - t0)
    gb_med = float(np.median(gb))
    print(f"gray-box + rule: median {gb_med * 1e3:.2f} ms per window (single thread)")
    rows = []
    for path in args.models:
        pr = Predictor(path)
        for _ in range(20):
            pr.predict(d["u"][:1], d["y"][:1])
        lat = []
        for i in range(args.windows):
            t0 = time.perf_counter()
            pr.predict(d["u"][i:i + 1], d["y"][i:i + 1])
            lat.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pr.predict(d["u"], d["y"])
        batched = (time.perf_counter() - t0) / args.windows
        med, p99 = float(np.median(lat)), float(np.percentile(lat, 99))
        rows.append({"model": path, "p50_ms": med * 1e3, "p99_ms": p99 * 1e3, "batched_ms": batched * 1e3,
                     "speedup_vs_gb_median": gb_med / med})
        print(f"{path}: one window p50 {med * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms; batched {batched * 1e3:.3f} ms"
              f"/window; {gb_med / med:.0f}x faster than GB  [target ≤ 0.3 ms: "
              f"{'OK' if med <= 3e-4 else 'MISSED'}; ≥ 30x: {'OK' if gb_med / med >= 30 else 'MISSED'}]")
    print(json.dumps({"gb_median_ms": gb_med * 1e3, "models": rows}))


if __name__ == "__main__":
    main()
