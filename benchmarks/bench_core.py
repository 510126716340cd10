"""Benchmark of the numerical core: not a test, a measurement.

Prints the time of the tuning rule R over 41,000 Θ and of E1 generation for 41,000 scenarios, best of
--repeat runs, with the number of threads NumPy may use. Targets on the 2-core machine: ≤ 0.1 s and ≤ 2 s.

    .venv/bin/python benchmarks/bench_core.py [--repeat 5] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from yaw_retuner.core import generate_e1, tune

M = 41_000


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    mu, dm = rng.uniform(0.3, 1.1, M), rng.uniform(0, 300, M)
    rule_s = best_of(lambda: tune(mu, dm), args.repeat)
    e1_s = best_of(lambda: generate_e1(M, seed=1), max(1, args.repeat // 2))
    res = {"rule_41000_theta_s": rule_s, "rule_target_s": 0.1, "e1_41000_scenarios_s": e1_s, "e1_target_s": 2.0,
           "cpu_count": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__}
    if args.json:
        print(json.dumps(res))
        return
    print(f"rule R over {M:,} Θ:            {rule_s * 1e3:8.1f} ms   (target ≤ 100 ms) "
          f"{'OK' if rule_s <= 0.1 else 'MISSED'}")
    print(f"E1 generation, {M:,} scenarios: {e1_s:8.2f} s    (target ≤ 2 s)    "
          f"{'OK' if e1_s <= 2.0 else 'MISSED'}")
    print(f"({os.cpu_count()} CPUs, Python {res['python']}, NumPy {res['numpy']}, best of {args.repeat})")


if __name__ == "__main__":
    main()
