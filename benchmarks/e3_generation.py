"""Benchmark: E3 generation, 41,000 closed-loop windows of the real-car family (target ≤ 10 s here).

Half the windows have Pacejka tyres, integrated by RK4 (4 substeps per sample, 16 vectorised tyre
evaluations per sample and axle, 500 samples with the warm-up). Not a test: a measurement, best of
--repeat runs, with the number of worker processes.

    .venv/bin/python benchmarks/e3_generation.py [--workers 2] [--repeat 3] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from yaw_retuner.core.e3 import generate_e3

M = 41_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenarios", type=int, default=M)
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()
    times = []
    for i in range(args.repeat):
        t0 = time.perf_counter()
        d = generate_e3(args.scenarios, 1 + i, workers=args.workers)
        times.append(time.perf_counter() - t0)
    res = {"scenarios": args.scenarios, "workers": args.workers, "seconds_best": min(times),
           "seconds_all": times, "target_seconds": 10.0, "pacejka_share": float(np.mean(d["pacejka"])),
           "per_window_ms": 1e3 * min(times) / args.scenarios, "cpu_count": os.cpu_count(),
           "machine": platform.processor() or platform.machine()}
    print(f"E3: {args.scenarios} windows in {res['seconds_best']:.2f} s (best of {args.repeat}; all "
          + ", ".join(f"{t:.2f}" for t in times) + f" s) with {args.workers} worker(s): "
          f"{res['per_window_ms']:.3f} ms/window, {100 * res['pacejka_share']:.0f} % Pacejka; target ≤ 10 s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
