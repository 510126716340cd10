"""How often the demo's re-tuning meets the 2 % criterion: the demo scenario over many seeds.

    .venv/bin/python benchmarks/demo_seeds.py [--scenario paper|car] [--seeds 16] [--bandwidths 1.0 0.5]
                                              [--model FILE] [--max-lateral-accel 0.4] [--json FILE]
                                              [--scheduler local[:N]|tcp://HOST:PORT]

For each seed (driver and sensor noise) and steering bandwidth: the first window fully after each change
(the friction drop, the load change, and on the car the speed change; their errors against R(Θ true), and
the phase margin the gains achieve there), and the share of all windows of constant Θ within 2 % on both
gains. The criterion of a change: kp and Ti within 2 %, and on the car a phase margin within 80 ± 2°. The
integration test checks one of these runs (seed 0, 1 Hz); this shows the spread.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from yaw_retuner.core.scenario import ACTUATOR_SETTINGS, SCENARIOS, tuner_actuator  # noqa: E402
from yaw_retuner.demo_report import summarise  # noqa: E402
from yaw_retuner.cli_common import scheduler  # noqa: E402
from yaw_retuner.nodes.graph import Graph, GraphConfig  # noqa: E402
from yaw_retuner.parallel import Tasks  # noqa: E402

DOMAINS = 32               # ROS domains the drives cycle through (more than any one host runs at once)


def one(seed: int, bandwidth: float, model: str, tuner: dict | None = None, lateral: float = 0.4,
        scenario: str = "paper", actuator: str = "learned", domain_id: int | None = None) -> dict:
    """One demo drive (a task: its own graph, context and ROS domain; seeded by `seed` alone)."""
    import torch
    torch.set_num_threads(1)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")   # a worker started elsewhere too
    sc = SCENARIOS[scenario]
    tuner = {**tuner_actuator(sc.plant, actuator), **(tuner or {}), **({"model": model} if model else {})}
    cfg = GraphConfig(duration_s=60.0, log_level="error", domain_id=domain_id,
                      reference={"profile": "random", "seed": seed, "amplitude_deg": 2.0, "frequency_hz": bandwidth,
                                 "max_lateral_accel": lateral},
                      **sc.graph(plant={"events": sc.event_lines(60.0), "seed": seed}, tuner=tuner))
    with Graph(cfg) as g:
        g.run(wall_timeout_s=300)
        s = summarise(g.nodes["monitor"].arrays(), dict(g.nodes["tuner"].counts))
        decisions = {r.end_ns: r for r in g.nodes["tuner"].decisions}
    covered = {"kp": 0, "ti": 0, "of": 0}          # R(Θ true) inside the published 95 % intervals, constant Θ
    for w in s["windows"]:
        r = decisions.get(round(w["stamp_s"] * 1e9))
        if w["theta_constant"] and r is not None and r.plant and "kp_low" in r.plant:
            covered["of"] += 1
            for k in ("kp", "ti"):
                covered[k] += int(r.plant[f"{k}_low"] <= w[f"{k}_rule"] <= r.plant[f"{k}_high"])
    # (kp half-width, Ti half-width, |kp error|, |Ti error|) [%] of every estimate of constant Θ
    widths = [(100 * r.plant["kp_halfwidth"], 100 * r.plant["ti_halfwidth"], abs(w["kp_error_pct"]),
               abs(w["ti_error_pct"])) for w in s["windows"]
              if w["theta_constant"] and (r := decisions.get(round(w["stamp_s"] * 1e9))) is not None
              and r.plant and "kp_halfwidth" in r.plant]
    firsts = [max(abs(c["first_window"]["kp_error_pct"]), abs(c["first_window"]["ti_error_pct"]))
              if c["first_window"] else None for c in s["changes"]]
    margins = [c["first_window"]["phase_margin_deg"] if c["first_window"] else None for c in s["changes"]]
    return {"seed": seed, "first_window_max_error_pct": firsts, "first_window_phase_margin_deg": margins,
            "steady_within": s["windows_theta_constant_within_tolerance"], "steady": s["windows_theta_constant"],
            "rejected": s["tuner"].get("rejected", 0), "windows": s["tuner"].get("windows", 0),
            "reverted": s["tuner"].get("reverted", 0), "warm": s["tuner"].get("warm", 0), "covered": covered,
            "widths_and_errors_pct": widths,
            "peak_lateral_accel_mu_g": s["peak_lateral_accel_mu_g_max"]}


def _setting(name: str, value: str):
    """A tuner parameter's value in its type (rclpy refuses an int for a float parameter and the reverse)."""
    from yaw_retuner.retuner import TunerSettings
    default = getattr(TunerSettings(), name, 0.0)
    if isinstance(default, bool):
        return value.lower() in ("1", "true", "yes")
    if isinstance(default, str):
        return value
    return int(value) if isinstance(default, int) else float(value)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=tuple(SCENARIOS), default="paper")
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--bandwidths", type=float, nargs="+", default=[1.0, 0.5])
    ap.add_argument("--model", default="")
    ap.add_argument("--merge-tolerance", type=float, help="the tuner's merge_tolerance (default: the node's)")
    ap.add_argument("--max-lateral-accel", type=float, default=0.4,
                    help="the driver's share of μg, as the demo's flag (default 0.4; 0: the old unlimited driving)")
    ap.add_argument("--tuner", nargs="*", default=[], metavar="NAME=VALUE",
                    help="tuner parameters, e.g. max_interval=0 actuator_lag=0.02 sensor_delay=1")
    ap.add_argument("--actuator", choices=ACTUATOR_SETTINGS, default="learned",
                    help="car: the tuner learns the car's actuator, is told it, or estimates it per window (the "
                    "demo's --actuator)")
    ap.add_argument("--json", help="also write the result to this file")
    ap.add_argument("--domain", type=int, default=93,
                    help="first ROS_DOMAIN_ID of the graphs (default 93: apart from a test suite running beside it); "
                         f"drive i runs on domain + i mod {DOMAINS}, so graphs running at once never share one")
    ap.add_argument("--scheduler", type=scheduler, metavar="local[:N]|tcp://HOST:PORT",
                    help="run the drives as tasks on Dask (yaw_retuner.parallel); the figures are the serial run's")
    args = ap.parse_args()
    if not 0 <= args.domain <= 232 - DOMAINS:
        ap.error(f"--domain must lie in [0, {232 - DOMAINS}]")
    tuner = {} if args.merge_tolerance is None else {"merge_tolerance": args.merge_tolerance}
    tuner.update({k: _setting(k, v) for k, v in (a.split("=", 1) for a in args.tuner)})
    drives = [(s, bw, args.model, tuner, args.max_lateral_accel, args.scenario, args.actuator)
              for bw in args.bandwidths for s in range(args.seeds)]
    with Tasks(args.scheduler) as tasks:
        done = tasks.map(one, [(*d, args.domain + i % DOMAINS) for i, d in enumerate(drives)], desc="drives",
                         unit="drive")
    out = {}
    for bw in args.bandwidths:
        runs = [r for d, r in zip(drives, done) if d[1] == bw]
        firsts = np.array([r["first_window_max_error_pct"] for r in runs], dtype=float)   # (seeds, changes)
        margins = np.array([r["first_window_phase_margin_deg"] for r in runs], dtype=float)
        names = ["friction drop", "load change", "speed change"][:firsts.shape[1]]
        ok = firsts <= 2
        if args.scenario != "paper":
            ok &= np.abs(margins - 80.0) <= 2.0
        out[f"{bw:g} Hz"] = {
            "scenario": args.scenario, "actuator": args.actuator if args.scenario == "car" else None,
            "first_window_within_2pct": {**{n: int(np.sum(firsts[:, i] <= 2)) for i, n in enumerate(names)},
                                         "of": args.seeds},
            "first_window_meets_the_criterion": {**{n: int(np.sum(ok[:, i])) for i, n in enumerate(names)},
                                                 "all changes": int(np.sum(ok.all(axis=1))), "of": args.seeds},
            "first_window_phase_margin_deg_median": np.nanmedian(margins, axis=0).round(2).tolist(),
            "first_window_max_error_pct_median": np.median(firsts, axis=0).round(2).tolist(),
            "steady_windows_within_2pct": f"{sum(r['steady_within'] for r in runs)}/{sum(r['steady'] for r in runs)}",
            "windows_rejected_by_the_tuner": f"{sum(r['rejected'] for r in runs)}/{sum(r['windows'] for r in runs)}",
            "reverts": sum(r["reverted"] for r in runs),
            "windows_decided_warm": f"{sum(r['warm'] for r in runs)}/{sum(r['windows'] for r in runs)}",
            "steady_windows_rule_inside_interval": {
                k: f"{sum(r['covered'][k] for r in runs)}/{sum(r['covered']['of'] for r in runs)}"
                for k in ("kp", "ti")},
            "peak_lateral_accel_mu_g_max": max(r["peak_lateral_accel_mu_g"] for r in runs),
            "max_lateral_accel": args.max_lateral_accel, "runs": runs}
    print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "runs"} for k, v in out.items()}, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
