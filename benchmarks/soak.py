"""Soak: the lock-step loop of the paper's twin for 1 hour of sim time with random μ and ΔM changes,
recording a bag.

    .venv/bin/python benchmarks/soak.py [--hours 1] [--change-every 60] [--seed 7] [--out /tmp/soak]

Reports steps/s, windows, rejected windows, gains applied, resident memory after the first 5 % of the run
and at the end (growth would show a leak: the nodes keep no per-sample history; the recorder streams to
disk), the bag size, and the replay of the bag (online gains reproduced, errors against R(Θ true)).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from yaw_retuner.core.scenario import PAPER_TWIN  # noqa: E402
from yaw_retuner.nodes.graph import Graph, GraphConfig  # noqa: E402


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def events(hours: float, every_s: float, seed: int) -> list[str]:
    rng = np.random.default_rng(seed)
    out = []
    for t in np.arange(every_s, hours * 3600, every_s):
        out += [f"{t:g} mu {rng.uniform(0.3, 1.1):.4f}", f"{t:g} mass_delta {rng.uniform(0, 300):.1f}"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--change-every", type=float, default=60.0, help="seconds of sim time between Θ changes")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default="/tmp/yaw_retuner_soak")
    ap.add_argument("--domain", type=int, default=95,
                    help="ROS_DOMAIN_ID of the graphs (default 95: apart from a test suite running beside it)")
    args = ap.parse_args()
    os.environ["ROS_DOMAIN_ID"] = str(args.domain)              # before any graph's rclpy context
    import torch
    torch.set_num_threads(1)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    bag = out / "bag"
    duration = args.hours * 3600
    cfg = GraphConfig(duration_s=duration, monitor=False, log_level="error", record=str(bag),
                      reference={"seed": args.seed},
                      **PAPER_TWIN.graph(plant={"events": events(args.hours, args.change_every, args.seed),
                                                "seed": args.seed}))
    with Graph(cfg) as g:
        plant = g.nodes["plant"]
        t0 = time.perf_counter()
        rss_start = None
        while not plant.finished:
            g.executor.spin_once(timeout_sec=0.05)
            if rss_start is None and plant.k * 0.02 >= 0.05 * duration:
                rss_start = rss_mb()
        wall = time.perf_counter() - t0
        g.spin_for(0.2)
        rss_end = rss_mb()
        tuner, rec = g.nodes["tuner"], g.nodes["recorder"]
        counts = dict(tuner.counts)
        recorded = dict(rec.counts)
        rejected_gains = g.nodes["controller"].rejected
        steps = plant.k
    size = sum(f.stat().st_size for f in bag.iterdir())
    report = {"sim_hours": args.hours, "steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
              "tuner": counts, "controller_rejected_gains": rejected_gains, "recorded_messages": recorded,
              "rss_mb_at_5pct": rss_start, "rss_mb_at_end": rss_end, "bag_mb": size / 2**20}
    from yaw_retuner.cli import main as cli
    t1 = time.perf_counter()
    rc = cli(["replay", str(bag), "--out", str(out / "replay")])
    report["replay_exit"] = rc
    report["replay_s"] = time.perf_counter() - t1
    summary = json.loads((out / "replay" / "replay.json").read_text())["summary"]
    report["replay"] = {k: summary[k] for k in ("windows", "matched_online", "identical_to_online",
                                                "rms_kp_error_pct", "rms_ti_error_pct")}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
