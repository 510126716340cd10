"""Run-time figures: lock-step steps per second, tuner time per window, CPU use in real time.

    .venv/bin/python benchmarks/bench_runtime.py [--duration 60] [--repeats 3] [--realtime-s 20]

Lock-step: the graph of the paper's twin (plant, reference, controller, E2 tuner on sim time; no
monitor), one process, one
executor; steps/s = samples / wall time of `Graph.run` (target >= 5,000, i.e. 100 x real time).
Tuner: a long lock-step run with hop 25 in log-only mode gives many windows; p50/p99 of the network call and of the
whole window (checks + network + publish), single torch thread. Real time: the same graph at 50 Hz; CPU = process
CPU time / wall time (all threads), in % of one core. Run on an idle machine.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from yaw_retuner.core.scenario import PAPER_TWIN  # noqa: E402
from yaw_retuner.nodes.graph import Graph, GraphConfig  # noqa: E402

EVENTS = ["20 mu 0.4", "40 mass_delta 200"]


def lockstep(duration: float, executor: str, tuner: dict | None) -> float:
    cfg = GraphConfig(duration_s=duration, executor=executor, monitor=False, log_level="warn",
                      **PAPER_TWIN.graph(plant={"events": EVENTS}, tuner=tuner))
    with Graph(cfg) as g:
        wall = g.run(wall_timeout_s=600)
        return g.nodes["plant"].k / wall


def tuner_times(duration: float) -> dict:
    cfg = GraphConfig(duration_s=duration, monitor=False, log_level="warn",   # log only: no swaps, no restarts
                      **PAPER_TWIN.graph(plant={"events": EVENTS}, tuner={"hop": 25, "apply_mode": "log_only"}))
    with Graph(cfg) as g:
        g.run(wall_timeout_s=600)
        t = g.nodes["tuner"]
        inf, win = np.array(t.inference_s) * 1e3, np.array(t.window_s) * 1e3
    pct = lambda a, q: float(np.percentile(a, q))   # noqa: E731
    return {"windows": len(win), "network_ms_p50": pct(inf, 50), "network_ms_p99": pct(inf, 99),
            "window_ms_p50": pct(win, 50), "window_ms_p99": pct(win, 99)}


def realtime(seconds: float) -> dict:
    cfg = GraphConfig(duration_s=seconds, mode="realtime", monitor=False, log_level="warn", **PAPER_TWIN.graph())
    with Graph(cfg) as g:
        c0, t0 = time.process_time(), time.perf_counter()
        g.run(wall_timeout_s=seconds * 3 + 30)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        steps = g.nodes["plant"].k
    return {"seconds": wall, "samples": steps, "rate_hz": steps / wall, "cpu_pct_of_one_core": 100 * cpu / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="lock-step sim time per run [s]")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tuner-duration", type=float, default=300.0)
    ap.add_argument("--realtime-s", type=float, default=20.0)
    ap.add_argument("--domain", type=int, default=94,
                    help="ROS_DOMAIN_ID of the graphs (default 94: apart from a test suite running beside it)")
    args = ap.parse_args()
    os.environ["ROS_DOMAIN_ID"] = str(args.domain)              # before any graph's rclpy context
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core.blas import one_blas_thread
    one_blas_thread()                      # as every process of the project does
    out = {"lockstep_steps_per_s": {}}
    for executor in ("events", "single"):
        for label, tuner in (("with tuner", {}), ("without tuner", None)):
            runs = [lockstep(args.duration, executor, tuner) for _ in range(args.repeats)]
            out["lockstep_steps_per_s"][f"{executor}, {label}"] = {"median": statistics.median(runs),
                                                                   "best": max(runs)}
    out["tuner"] = tuner_times(args.tuner_duration)
    out["realtime"] = realtime(args.realtime_s)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
