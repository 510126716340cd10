"""How often the demo's re-tuning meets the 2 % criterion: the demo scenario over many seeds.

    .venv/bin/python benchmarks/demo_seeds.py [--seeds 16] [--bandwidths 1.0 0.5] [--model FILE]
                                              [--max-lateral-accel 0.4] [--json FILE]

For each seed (driver and sensor noise) and steering bandwidth: the first window fully after the friction
drop and after the load change (their errors against R(Θ true)), and the share of all windows of constant Θ
within 2 % on both gains. The integration test checks one of these runs (seed 0, 1 Hz); this shows the spread.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from yaw_retuner.cli_runtime import default_events  # noqa: E402
from yaw_retuner.demo_report import summarise  # noqa: E402
from yaw_retuner.nodes.graph import Graph, GraphConfig  # noqa: E402


def one(seed: int, bandwidth: float, model: str, tuner: dict | None = None, lateral: float = 0.4) -> dict:
    cfg = GraphConfig(duration_s=60.0, log_level="error", plant={"events": default_events(60.0), "seed": seed},
                      reference={"profile": "random", "seed": seed, "amplitude_deg": 2.0, "frequency_hz": bandwidth,
                                 "max_lateral_accel": lateral},
                      tuner={"model": model, **(tuner or {})})
    with Graph(cfg) as g:
        g.run(wall_timeout_s=300)
        s = summarise(g.nodes["monitor"].arrays(), dict(g.nodes["tuner"].counts))
    firsts = [max(abs(c["first_window"]["kp_error_pct"]), abs(c["first_window"]["ti_error_pct"]))
              if c["first_window"] else None for c in s["changes"]]
    return {"seed": seed, "first_window_max_error_pct": firsts,
            "steady_within": s["windows_theta_constant_within_tolerance"], "steady": s["windows_theta_constant"],
            "rejected": s["tuner"].get("rejected", 0), "windows": s["tuner"].get("windows", 0),
            "peak_lateral_accel_mu_g": s["peak_lateral_accel_mu_g_max"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--bandwidths", type=float, nargs="+", default=[1.0, 0.5])
    ap.add_argument("--model", default="")
    ap.add_argument("--merge-tolerance", type=float, help="the tuner's merge_tolerance (default: the node's)")
    ap.add_argument("--max-lateral-accel", type=float, default=0.4,
                    help="the driver's share of μg, as the demo's flag (default 0.4; 0: the old unlimited driving)")
    ap.add_argument("--json", help="also write the result to this file")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    out = {}
    for bw in args.bandwidths:
        tuner = {} if args.merge_tolerance is None else {"merge_tolerance": args.merge_tolerance}
        runs = [one(s, bw, args.model, tuner, args.max_lateral_accel) for s in range(args.seeds)]
        firsts = np.array([r["first_window_max_error_pct"] for r in runs], dtype=float)   # (seeds, changes)
        out[f"{bw:g} Hz"] = {
            "first_window_within_2pct": {"friction drop": int(np.sum(firsts[:, 0] <= 2)),
                                         "load change": int(np.sum(firsts[:, 1] <= 2)), "of": args.seeds},
            "first_window_max_error_pct_median": np.median(firsts, axis=0).round(2).tolist(),
            "steady_windows_within_2pct": f"{sum(r['steady_within'] for r in runs)}/{sum(r['steady'] for r in runs)}",
            "windows_rejected_by_the_tuner": f"{sum(r['rejected'] for r in runs)}/{sum(r['windows'] for r in runs)}",
            "peak_lateral_accel_mu_g_max": max(r["peak_lateral_accel_mu_g"] for r in runs),
            "max_lateral_accel": args.max_lateral_accel, "runs": runs}
    print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "runs"} for k, v in out.items()}, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
