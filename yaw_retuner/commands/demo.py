"""`yaw-retuner demo`: all nodes in one process and one executor, a drive with changes (rclpy and torch imported
inside)."""
from __future__ import annotations

import json
import os

from ..cli_common import CliError, add_vehicle, check_hop, ensure_output_dir, finite_number, nonneg_int, plant_config, \
    positive_int
from ..core.scenario import ACTUATOR_SETTINGS, SCENARIOS, controller_start, tuner_actuator
from ..files import atomic_write_text
from ..resources import shipped_model

NAME = "demo"
HELP = "the closed loop with the learned re-tuner on a real car's drive: friction drop, extra load, speed change"
DESCRIPTION = ('Runs plant, reference, controller and tuner in one process and one executor (lock-step by default), '
               'with random steering. The changes, unless --event gives others: --scenario car (default), mu -> 0.4 at'
               ' a quarter of the duration, mass_delta -> 200 kg at half and speed -> 28 m/s at three quarters; '
               '--scenario paper, mu -> 0.4 at a third and mass_delta -> 200 kg at two thirds. The plant starts from '
               '--mu, --mass-delta and --speed. Writes DIR/summary.json and DIR/demo.png and prints a short summary.')


def add_arguments(d) -> None:
    d.add_argument("--out", required=True, help="output directory (created if needed)")
    d.add_argument("--duration", type=finite_number, default=60.0, help="sim time [s] (default 60)")
    d.add_argument("--seed", type=nonneg_int, default=0, help="seed of the steering and the sensor noise")
    d.add_argument("--steer-deg", type=finite_number, default=2.0, help="rms of the random steering [deg] (default 2)")
    d.add_argument("--bandwidth-hz", type=finite_number, default=BANDWIDTH_HZ,
                   help=f"bandwidth of the random steering [Hz] (default {BANDWIDTH_HZ:g})")
    d.add_argument("--model", default="", help="tuner model file (default: the scenario's shipped WaveNet, E3 for "
                   "the car, E2 for the paper's twin)")
    d.add_argument("--apply-mode", choices=("live", "log_only"), default="live")
    d.add_argument("--hop", type=positive_int, default=250, help="samples between tuner windows (default 250)")
    d.add_argument("--event", action="append", metavar="'T NAME VALUE'",
                   help="a plant change instead of the scenario's (repeatable), e.g. --event '20 mu 0.4'; NAME is "
                   "mu, mass_delta, speed, actuator_lag, sensor_delay, tyre, noise_std or noise_snr_db")
    d.add_argument("--scenario", choices=tuple(SCENARIOS), default="car",
                   help="car (default): a real car's drive — Pacejka tyres, 20 ms actuator lag, 1 sample of latency, "
                   "a friction drop, a load change and 20 -> 28 m/s, the E3 model; paper: the paper's twin, a "
                   "friction drop then a load change, the E2 model (flags below override a scenario's plant)")
    d.add_argument("--plant", choices=("paper", "car"), default=None,
                   help="paper: the paper's Euler twin; car: the continuous car with actuator, latency, tyres")
    d.add_argument("--mu", type=finite_number, default=1.0, help="road friction at the start (default 1.0, dry)")
    d.add_argument("--mass-delta", type=finite_number, default=0.0, help="extra mass at the start [kg] (default 0)")
    d.add_argument("--speed", type=finite_number, default=20.0, help="speed at the start [m/s] (10-35; default 20)")
    d.add_argument("--actuator-lag", type=finite_number, default=None, metavar="S",
                   help="car: steering-actuator time constant [s] (the scenario's)")
    d.add_argument("--sensor-delay", type=nonneg_int, default=None, metavar="SAMPLES",
                   help="car: yaw-rate latency [samples] (the scenario's)")
    d.add_argument("--tyre", choices=("linear", "pacejka"), default=None, help="car: tyre model (the scenario's)")
    add_vehicle(d)
    d.add_argument("--actuator", choices=ACTUATOR_SETTINGS, default="learned",
                   help="car: the tuner starts knowing nothing of the car's actuator lag and latency and learns them "
                   "over its windows (learned, default), is told them as measured on the bench (known), or "
                   "estimates them on each window and never pools (estimated)")
    d.add_argument("--max-lateral-accel", type=finite_number, default=0.4, metavar="F",
                   help="plausible driving: the driver's request peaks near F·μg and never passes it (0: off; "
                   "default 0.4, so that windows stay within 0.5 μg)")
    d.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    d.add_argument("--executor", choices=("events", "single"), default="events")
    d.add_argument("--verbose", action="store_true", help="show the nodes' info messages (default: warnings)")
    d.add_argument("--no-record", action="store_true", help="do not record the session as a bag in DIR")


BANDWIDTH_HZ = 1.0


def resolve_scenario(args) -> None:
    """Fill the plant flags left out with the scenario's values, in place."""
    sc = SCENARIOS[args.scenario]
    values = {"plant": sc.plant.model, "tyre": sc.plant.tyre, "actuator_lag": sc.plant.actuator_lag,
              "sensor_delay": sc.plant.sensor_delay}
    for key, value in values.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if not args.model:
        try:
            args.model = str(shipped_model(sc.tuner_model))
        except FileNotFoundError as e:
            raise CliError(str(e)) from None


def _demo_inputs(args) -> tuple[list, object, dict, str]:
    """The demo's flags checked before anything is written: the events, the plant, the controller's start and
    the model's experiment."""
    check_hop(args.hop)
    resolve_scenario(args)
    if not 0 < args.steer_deg <= 30:
        raise CliError(f"--steer-deg must lie in (0, 30] deg, got {args.steer_deg:g}")
    if not 0 < args.bandwidth_hz <= 10:
        raise CliError(f"--bandwidth-hz must lie in (0, 10] Hz, got {args.bandwidth_hz:g}")
    if not 0 < args.duration <= 86400:
        raise CliError(f"--duration must lie in (0, 86400] s, got {args.duration:g}")
    from ..core.plant_config import parse_events
    events = args.event if args.event else SCENARIOS[args.scenario].event_lines(args.duration)
    if not 0 <= args.max_lateral_accel <= 0.5:
        raise CliError(f"--max-lateral-accel must lie in [0, 0.5], got {args.max_lateral_accel:g}")
    plant = plant_config(args)              # the one carrier: each range under its flag, the twin's limits
    try:
        parse_events(events)
    except ValueError as e:
        raise CliError(f"--event: {e}") from None
    controller = controller_start(plant)
    if args.model and not os.path.isfile(args.model):
        raise CliError(f"model file {args.model} does not exist")
    # The scenario's shipped model or the one given: it says its experiment.
    from ..learning.checkpoint import CheckpointError, load_checkpoint
    try:
        experiment = str(load_checkpoint(args.model)["experiment"]["experiment"])
    except (CheckpointError, KeyError, TypeError) as e:
        raise CliError(f"--model: {e}") from None
    if experiment not in ("e2", "e3"):
        raise CliError(f"--model: {args.model} was trained on {experiment}, open-loop windows; the tuner in the "
                       "loop needs a model of closed-loop windows (e2 or e3)")
    return events, plant, controller, experiment


def run(args) -> int:
    events, plant, controller, experiment = _demo_inputs(args)
    out = ensure_output_dir(args.out)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    from ..demo_report import decision_row, human_summary, plot_run, summarise
    from ..nodes.graph import Graph, GraphConfig
    from ..nodes.runner import StartupError

    car = {"vehicle": plant.vehicle} if plant.vehicle else {}     # the same car for the controller and the tuner
    bag = None
    if not args.no_record:
        from ..nodes.recorder import default_bag_name
        bag = out / default_bag_name()
    cfg = GraphConfig(duration_s=args.duration, mode=args.mode, executor=args.executor, record=bag,
                      log_level="info" if args.verbose else "warn",
                      plant={"events": events, "seed": args.seed, **plant.node_parameters()},
                      reference={"profile": "random", "seed": args.seed, "amplitude_deg": args.steer_deg,
                                 "frequency_hz": args.bandwidth_hz, "max_lateral_accel": args.max_lateral_accel},
                      controller={**controller, **car},
                      tuner={"model": args.model, "apply_mode": args.apply_mode, "hop": args.hop,
                             "experiment": experiment, **tuner_actuator(plant, args.actuator), **car})
    try:
        with Graph(cfg) as g:
            wall = g.run(wall_timeout_s=max(120.0, 10 * args.duration))
            arrays = g.nodes["monitor"].arrays()
            tuner = g.nodes["tuner"]
            steps = g.nodes["plant"].k
            extra = {"config": {"scenario": args.scenario, "duration_s": args.duration, "seed": args.seed,
                                "events": events, **plant.node_parameters(),
                                "max_lateral_accel": args.max_lateral_accel,
                                "steer_deg": args.steer_deg, "bandwidth_hz": args.bandwidth_hz,
                                "model": tuner.predictor.path, "apply_mode": args.apply_mode, "hop": args.hop,
                                "actuator": args.actuator if plant.model == "car" else None,
                                "mode": args.mode, "executor": args.executor},
                     "wall_s": wall, "steps": steps, "steps_per_s": steps / wall if wall > 0 else None,
                     "controller_rejected_gains": g.nodes["controller"].rejected,
                     "decisions": [decision_row(r) for r in tuner.decisions],
                     "bag": str(bag) if bag is not None else None}
            counts = dict(tuner.counts)
    except (StartupError, ValueError, TimeoutError) as e:
        raise CliError(str(e)) from None
    except KeyboardInterrupt:
        import sys
        where = (f"; the bag {bag} holds the session so far (closed properly)" if bag is not None and bag.exists()
                 else "")
        print(f"yaw-retuner demo: interrupted: no summary written{where}", file=sys.stderr)
        return 130
    try:
        summary = summarise(arrays, counts, params=plant.params(), **extra)
    except ValueError as e:
        raise CliError(f"the run cannot be scored: {e} (another graph on this ROS_DOMAIN_ID? give each its own)") \
            from None
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, allow_nan=True) + "\n", perm=0o666)
    plot_run(arrays, summary, out / "demo.png", plant.params())
    print(human_summary(summary))
    print(f"{steps} samples ({args.duration:g} s sim time) in {wall:.2f} s wall; wrote {out / 'summary.json'} "
          f"and {out / 'demo.png'}" + (f"; recorded {bag}" if bag is not None else ""))
    return 0
