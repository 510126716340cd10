"""Commands of the run-time issue: `demo` (all nodes in one process, one executor).

rclpy and torch are imported inside the command, so the other commands start without them.
"""
from __future__ import annotations

import json
import os
import time

from .cli_common import CliError, _finite, _nonneg_int, _positive_int, ensure_output_dir


def add_parsers(sub) -> None:
    d = sub.add_parser("demo", help="the closed loop with the learned re-tuner: friction drop, then extra load",
                       description="Runs plant, reference, controller and tuner in one process and one executor "
                                   "(lock-step by default): mu 1.0 -> 0.4 at a third of the duration, mass_delta "
                                   "0 -> 200 kg at two thirds, random steering. Writes DIR/summary.json and "
                                   "DIR/demo.png and prints a short summary.")
    d.add_argument("--out", required=True, help="output directory (created if needed)")
    d.add_argument("--duration", type=_finite, default=60.0, help="sim time [s] (default 60)")
    d.add_argument("--seed", type=_nonneg_int, default=0, help="seed of the steering and the sensor noise")
    d.add_argument("--model", default="", help="tuner model file (default: the shipped closed-loop WaveNet)")
    d.add_argument("--apply-mode", choices=("live", "log_only"), default="live")
    d.add_argument("--hop", type=_positive_int, default=250, help="samples between tuner windows (default 250)")
    d.add_argument("--event", action="append", metavar="'T NAME VALUE'",
                   help="a plant change instead of the default two (repeatable), e.g. --event '20 mu 0.4'")
    d.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    d.add_argument("--executor", choices=("events", "single"), default="events")
    d.add_argument("--verbose", action="store_true", help="show the nodes' info messages (default: warnings)")
    d.set_defaults(func=cmd_demo)


def default_events(duration_s: float) -> list[str]:
    return [f"{duration_s / 3:g} mu 0.4", f"{2 * duration_s / 3:g} mass_delta 200"]


def cmd_demo(args) -> int:
    if not 0 < args.duration <= 86400:
        raise CliError(f"--duration must lie in (0, 86400] s, got {args.duration:g}")
    from .core.plant_config import parse_events
    events = args.event if args.event else default_events(args.duration)
    try:
        parse_events(events)
    except ValueError as e:
        raise CliError(str(e)) from None
    if args.model and not os.path.isfile(args.model):
        raise CliError(f"model file {args.model} does not exist")
    out = ensure_output_dir(args.out)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    from .demo_report import human_summary, plot_run, summarise
    from .nodes.graph import Graph, GraphConfig
    from .nodes.runner import StartupError

    cfg = GraphConfig(duration_s=args.duration, mode=args.mode, executor=args.executor,
                      log_level="info" if args.verbose else "warn",
                      plant={"events": events, "seed": args.seed},
                      reference={"profile": "random", "seed": args.seed},
                      tuner={"model": args.model, "apply_mode": args.apply_mode, "hop": args.hop})
    try:
        with Graph(cfg) as g:
            wall = g.run(wall_timeout_s=max(120.0, 10 * args.duration))
            arrays = g.nodes["monitor"].arrays()
            tuner = g.nodes["tuner"]
            steps = g.nodes["plant"].k
            extra = {"config": {"duration_s": args.duration, "seed": args.seed, "events": events,
                                "model": tuner.predictor.path, "apply_mode": args.apply_mode, "hop": args.hop,
                                "mode": args.mode, "executor": args.executor},
                     "wall_s": wall, "steps": steps, "steps_per_s": steps / wall if wall > 0 else None,
                     "controller_rejected_gains": g.nodes["controller"].rejected}
            counts = dict(tuner.counts)
    except (StartupError, ValueError) as e:
        raise CliError(str(e)) from None
    summary = summarise(arrays, counts, **extra)
    tmp = out / ".summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1, allow_nan=True) + "\n")
    os.replace(tmp, out / "summary.json")
    plot_run(arrays, summary, out / "demo.png")
    print(human_summary(summary))
    print(f"{steps} samples ({args.duration:g} s sim time) in {wall:.2f} s wall; wrote {out / 'summary.json'} "
          f"and {out / 'demo.png'}")
    return 0
