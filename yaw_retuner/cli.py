"""`yaw-retuner`: the command line (docs/design.md §9). Argparse wiring only; the work lives in the library.

Exit codes: 0 success, 1 a well-formed request with no answer (an infeasible tuning target),
2 bad input (arguments, files), 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time

import numpy as np

from . import __version__
from .core import DEFAULT_SPEC, NOMINAL, E1Spec, LoopShapingSpec, generate_e1
from .core.analysis import loop_margins_tf
from .core.car import MODELS, SENSOR_DELAYS, TYRES, transfer_functions
from .core.rule import MIN_CROSSOVER_HZ, tune_transfer_functions
from .cli_common import CliError, finite_number, nonneg_int, positive_int, check_memory, check_output_file, plant_config
from .cli_learning import inspect_model, cmd_calibrate, cmd_evaluate, cmd_predict, cmd_train
from .cli_runtime import add_parsers as add_runtime_parsers
from .core.datasets import DatasetError, load_npz, save_npz
from .commands import identify

COMMANDS = (identify,)      # one module per command (commands/): NAME, HELP, DESCRIPTION, add_arguments, run

PROG = "yaw-retuner"
# Arrays of 8-byte samples per window sample while a data set is generated (u, y, the clean y, the reference,
# the simulator's states and the workers' copies): measured peak ≈ 7 for E3, so 10 leaves room.
BYTES_PER_SAMPLE = 10
EXPERIMENTS = ("e1", "e2", "e3")


def _spec(args) -> LoopShapingSpec:
    try:
        return LoopShapingSpec(crossover_hz=args.crossover_hz, phase_margin_deg=args.phase_margin)
    except ValueError as e:
        raise CliError(str(e)) from None


def _none_if_nan(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def cmd_rule(args) -> int:
    spec = _spec(args)
    cfg = plant_config(args)
    try:
        score_tf = transfer_functions(cfg.plants(), cfg.params())
        res = tune_transfer_functions(score_tf, spec, reduce=cfg.model == "car")
    except ValueError as e:
        raise CliError(str(e)) from None
    feasible = bool(res.feasible[0])
    out = {"plant": cfg.model, "mu": cfg.mu, "mass_delta": cfg.mass_delta, "speed": cfg.speed,
           "actuator_lag": cfg.actuator_lag, "sensor_delay": cfg.sensor_delay, "tyre": cfg.tyre,
           "ts": cfg.ts_s, "target_crossover_hz": spec.crossover_hz,
           "target_phase_margin_deg": spec.phase_margin_deg, "feasible": feasible,
           "kp": _none_if_nan(res.kp[0]), "ti": _none_if_nan(res.ti[0]),
           "ki": _none_if_nan(res.kp[0] / res.ti[0]) if feasible else None,
           "controller_phase_deg": _none_if_nan(res.controller_phase_deg[0]),
           "crossover_reduced": bool(res.crossover_reduced[0]),
           "design_crossover_hz": _none_if_nan(res.crossover_hz[0]),
           "phase_margin_deg": None, "crossover_hz": None, "gain_crossovers": None, "closed_loop_stable": None}
    if args.plant == "paper":
        for key in ("actuator_lag", "sensor_delay", "tyre"):
            del out[key]
    if feasible:
        m = loop_margins_tf(res.kp, res.ti, score_tf)
        out.update(phase_margin_deg=_none_if_nan(m.phase_margin_deg[0]), crossover_hz=_none_if_nan(m.crossover_hz[0]),
                   gain_crossovers=int(m.crossovers[0]), closed_loop_stable=bool(m.stable[0]))
    print(json.dumps(out, indent=None if args.compact else 2))
    if not feasible:
        print(f"{PROG} rule: infeasible: a PI cannot give {spec.phase_margin_deg} deg at {spec.crossover_hz} Hz "
              f"{'(nor at a crossover down to %g Hz) ' % MIN_CROSSOVER_HZ if args.plant == 'car' else ''}for this "
              f"plant (needed controller phase {res.controller_phase_deg[0]:.1f} deg at {spec.crossover_hz} Hz, "
              f"outside (-90, {-5 if args.plant == 'car' else 0}))",
              file=sys.stderr)
        return 1
    return 0


def cmd_envelope(args) -> int:
    from .core.datasets import atomic_write_text
    from .core.envelope import compute_envelope
    if args.points < 3:
        raise CliError(f"--points must be at least 3, got {args.points}")
    out = check_output_file(args.out, force=args.force)
    t0 = time.perf_counter()
    env = compute_envelope(points=args.points)
    atomic_write_text(out, json.dumps(env.to_dict(), indent=1) + "\n")
    print(f"{out}: kp {env.kp_lo.min():.4g}-{env.kp_hi.max():.4g}, Ti {env.ti_lo.min():.4g}-{env.ti_hi.max():.4g} s "
          f"over {env.speed[0]:g}-{env.speed[-1]:g} m/s ({len(env.speed)} speeds, {time.perf_counter() - t0:.1f} s)")
    return 0


def _progress(total: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="scn", unit_scale=True, delay=1.0, file=sys.stderr, leave=False)


def cmd_dataset(args) -> int:
    if args.experiment == "e3" and args.speed is not None:
        raise CliError("--speed: e3 draws each window's speed from the family's range (10-35 m/s)")
    params = plant_config(args).params()            # the vehicle at the data set's speed and Ts
    if not 0.0 <= args.dither_deg <= 5.0:
        raise CliError(f"--dither-deg must lie in [0, 5], got {args.dither_deg}")
    if args.dither_deg and args.experiment == "e1":
        raise CliError("--dither-deg applies to the closed-loop experiments e2 and e3 only")
    out = check_output_file(args.out, force=args.force)
    window = 250
    check_memory(args.scenarios * window * 8 * BYTES_PER_SAMPLE, f"--scenarios {args.scenarios}")
    t0 = time.perf_counter()
    if args.experiment == "e1":
        spec, gen = E1Spec(vehicle=params), generate_e1
    elif args.experiment == "e2":
        from .core.e2 import E2Spec, generate_e2
        spec, gen = E2Spec(vehicle=params, dither_amplitude_rad=math.radians(args.dither_deg)), generate_e2
    else:
        from functools import partial

        from .core.e3 import E3Spec, generate_e3
        spec = E3Spec(dither_amplitude_rad=math.radians(args.dither_deg))
        gen = partial(generate_e3, workers=args.workers)
    with _progress(args.scenarios, f"{args.experiment.upper()} {args.scenarios} scenarios") as bar:
        data = gen(args.scenarios, args.seed, spec, progress=bar.update)
    for derivable in ("y_clean", "reference"):   # from u, Θ and the seed; keeps files at the documented size
        data.pop(derivable, None)
    meta = {"spec": spec.to_dict(), "seed": args.seed, "scenarios": args.scenarios,
            "generator": f"{PROG} {__version__}", "units": {"u": "rad", "y": "rad/s", "ti": "s",
                                                            "mass_delta": "kg"}}
    try:
        save_npz(out, data, meta)
    except (DatasetError, OSError) as e:
        raise CliError(f"--out: cannot write {out}: {e}") from None
    dt = time.perf_counter() - t0
    print(f"wrote {out}: experiment {spec.experiment}, {args.scenarios} windows x {spec.window} samples, "
          f"seed {args.seed}, {out.stat().st_size / 1e6:.1f} MB in {dt:.2f} s")
    print(f"  labels: kp in [{data['kp'].min():.4f}, {data['kp'].max():.4f}], "
          f"Ti in [{data['ti'].min():.4f}, {data['ti'].max():.4f}] s")
    if "crossover_reduced" in data:
        print(f"  {100 * data['crossover_reduced'].mean():.1f} % of the windows with a reduced crossover; peak "
              f"lateral acceleration at most {data['lateral_accel_peak'].max():.3f} μg")
    return 0


def cmd_inspect(args) -> int:
    if str(args.file).endswith((".pt", ".ckpt")):
        return inspect_model(args)
    try:
        arrays, meta = load_npz(args.file)
    except DatasetError as e:
        raise CliError(str(e)) from None
    summary = {"file": str(args.file), "arrays": {k: list(v.shape) for k, v in arrays.items()}}
    not_numbers = [k for k, v in arrays.items() if not (np.issubdtype(v.dtype, np.number) or v.dtype == bool)]
    if not_numbers:
        summary["not_numeric"] = not_numbers
    for key in ("kp", "ti", "mu", "mass_delta"):
        if key in arrays and arrays[key].size and key not in not_numbers:
            v = arrays[key].astype(float)
            summary[key] = {"min": float(np.min(v)), "median": float(np.median(v)), "max": float(np.max(v))}
    if "y" in arrays and arrays["y"].ndim == 2 and "y" not in not_numbers:
        summary["y_rms_median"] = float(np.median(np.sqrt(np.mean(arrays["y"] ** 2, axis=1))))
    summary["meta"] = meta
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{args.file}")
    print("  arrays: " + ", ".join(f"{k} {'x'.join(map(str, v))}" for k, v in summary["arrays"].items()))
    if not_numbers:
        print(f"  not numbers (a data set holds none such): {', '.join(not_numbers)}")
    for key, unit in (("kp", ""), ("ti", " s"), ("mu", ""), ("mass_delta", " kg")):
        if key in summary:
            s = summary[key]
            print(f"  {key:<10} min {s['min']:.4g}  median {s['median']:.4g}  max {s['max']:.4g}{unit}")
    if "y_rms_median" in summary:
        print(f"  median rms of y: {summary['y_rms_median']:.4g} rad/s")
    spec = meta.get("spec") if isinstance(meta.get("spec"), dict) else {}
    if spec:
        noise = f"SNR {spec['snr_db']} dB" if "snr_db" in spec else f"noise σ {spec.get('noise_std')} rad/s"
        print(f"  experiment {spec.get('experiment')} v{spec.get('spec_version')}, seed {meta.get('seed')}, "
              f"N = {spec.get('window')}, {noise}, speed "
              f"{(spec.get('vehicle') if isinstance(spec.get('vehicle'), dict) else {}).get('speed_mps')} m/s")
    return 0


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr (and exit 2), not the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Learned run-time re-tuning of a yaw-rate PI controller.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    r = sub.add_parser("rule", help="PI gains of the loop-shaping rule R for one car (JSON on stdout)",
                       description="Loop-shaping PI (docs/design.md, 'Rule R'): the closed form at the target "
                                   "crossover, or on the real car (--plant car) a lower crossover with the margin "
                                   "kept where the plant lags too much. crossover_hz and phase_margin_deg are what "
                                   "the gains achieve on the plant. Exit 1 if the target is infeasible for a PI, "
                                   "2 on bad input.")
    r.add_argument("--plant", choices=MODELS, default="paper",
                   help="paper: the paper's Euler twin (default); car: the continuous car sampled exactly, with "
                   "actuator, latency and tyres")
    r.add_argument("--mu", type=finite_number, required=True, help="tyre-road friction scale (> 0; E1 range 0.3-1.1)")
    r.add_argument("--mass-delta", type=finite_number, required=True, help="extra mass [kg] (>= 0; E1 range 0-300)")
    r.add_argument("--speed", type=finite_number, default=NOMINAL.speed_mps,
                   help="longitudinal speed [m/s] (default 20)")
    r.add_argument("--actuator-lag", type=finite_number, default=0.0, metavar="S",
                   help="car: steering-actuator time constant [s] (family 0-0.03; default 0)")
    r.add_argument("--sensor-delay", type=nonneg_int, default=0, metavar="SAMPLES",
                   help=f"car: yaw-rate latency in samples of 20 ms (family {SENSOR_DELAYS[0]}-{SENSOR_DELAYS[-1]}; "
                        "default 0)")
    r.add_argument("--tyre", choices=TYRES, default="linear",
                   help="car: tyre model (R designs for the zero-slip linearisation either way; default linear)")
    r.add_argument("--crossover-hz", type=finite_number, default=DEFAULT_SPEC.crossover_hz,
                   help="target crossover [Hz]")
    r.add_argument("--phase-margin", type=finite_number, default=DEFAULT_SPEC.phase_margin_deg,
                   help="target phase margin [deg]")
    r.add_argument("--compact", action="store_true", help="one-line JSON")
    r.set_defaults(func=cmd_rule)

    e = sub.add_parser("envelope", help="the gains rule R gives the plant family at each speed (the controller's "
                                        "check on what it is sent; JSON)",
                       description="R over a grid of the family — the paper's twin (mu, mass) and the real car (mu, "
                                   "mass, actuator lag 0-0.03 s, 0-2 samples of latency) — at 10-35 m/s in steps "
                                   "of 1 m/s: the range of kp and Ti per speed. The controller refuses tuner gains "
                                   "outside it (widened by its envelope_margin). Ships as models/gain_envelope.json.")
    e.add_argument("--out", required=True, help="JSON file to write (e.g. models/gain_envelope.json)")
    e.add_argument("--points", type=positive_int, default=9, help="grid points of mu (default 9; mass: half)")
    e.add_argument("--force", action="store_true", help="overwrite an existing --out")
    e.set_defaults(func=cmd_envelope)

    d = sub.add_parser("dataset", help="generate a dataset of (steer, yaw rate) windows and rule gains",
                       description="E1: open-loop PRBS windows of the perturbed twin; E2: closed-loop windows "
                                   "of the loop the nodes run; E3: closed-loop windows of the real-car family "
                                   "(speed, actuator lag, latency, linear and Pacejka tyres, plausible driving). "
                                   "Labels R on the true plant. Same seed, same file.")
    d.add_argument("--experiment", choices=EXPERIMENTS, required=True, help="experiment (docs/design.md §3)")
    d.add_argument("--scenarios", type=positive_int, required=True, help="number of windows M")
    d.add_argument("--seed", type=nonneg_int, required=True, help="seed of the random generator")
    d.add_argument("--out", required=True, help="output .npz file (written atomically)")
    d.add_argument("--speed", type=finite_number, help="e1, e2: longitudinal speed [m/s] (default 20)")
    d.add_argument("--dither-deg", type=finite_number, default=0.0,
                   help="e2, e3: amplitude of a PRBS dither added to the steer [deg] (default 0: none)")
    d.add_argument("--workers", type=positive_int, default=2,
                   help="e3: processes that simulate (default 2; the file is the same for any number)")
    d.add_argument("--force", action="store_true", help="replace OUT if it exists")
    d.set_defaults(func=cmd_dataset)

    t = sub.add_parser("train", help="train a WaveNet or CNN on an E1, E2 or E3 dataset (90/10 split)",
                       description="Adam, checkpoint every epoch to OUT and OUT.ckpt; --resume continues.")
    t.add_argument("--arch", choices=("wavenet", "cnn"), required=True)
    t.add_argument("--data", required=True, help="dataset .npz from `yaw-retuner dataset`")
    t.add_argument("--out", required=True, help="model file to write (e.g. models/e1_wavenet.pt)")
    t.add_argument("--epochs", type=positive_int, default=50)
    t.add_argument("--batch", type=positive_int, default=128)
    t.add_argument("--lr", type=finite_number, default=1e-3)
    t.add_argument("--schedule", choices=("cosine", "constant"), default="cosine")
    t.add_argument("--seed", type=nonneg_int, default=0)
    t.add_argument("--threads", type=positive_int, default=2)
    t.add_argument("--precision", choices=("fp32", "bf16"),
                   help="arithmetic of the forward/backward pass: fp32 (default) or bf16 autocast (CPUs with "
                   "AVX512-BF16/AMX; ~7x faster for the CNN here); weights and validation stay fp32; "
                   "--resume keeps the run's own unless given")
    t.add_argument("--channels", type=positive_int, help="WaveNet channels (paper: 4)")
    t.add_argument("--two-channel", action="store_true",
                   help="WaveNet input as 2 channels of length N instead of the paper's interleaved 2N")
    t.add_argument("--readout", choices=("last", "mean"), default="last",
                   help="WaveNet: last entry of the output sequence (paper) or its mean; CNN: 'mean' feeds the "
                   "fully connected layer the time average of the last feature map instead of all of it (paper)")
    t.add_argument("--separate", action="store_true",
                   help="two single-output WaveNets, one per gain, as in the paper (default: one net, two outputs)")
    t.add_argument("--fresh-windows", action="store_true",
                   help="draw new training windows from the twin every epoch (validation stays fixed)")
    t.add_argument("--low-mass-fraction", type=finite_number, default=0.0, metavar="F",
                   help="E2 with --fresh-windows: share F of the windows with ΔM from the lowest tenth of its range "
                   "(the unloaded car, an edge of the range; default 0: uniform as the spec)")
    t.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where to train (default cpu); under torchrun each process uses its local GPU (NCCL) or the "
                   "CPU (gloo) and takes its share of every batch")
    t.add_argument("--speed-input", choices=("none", "channel", "film"), default="none",
                   help="models of the real-car family (e3): how the network takes the window's speed — a constant "
                   "input channel, or FiLM scaling of every layer (default none)")
    t.add_argument("--target", choices=("ti", "ki"), default="ti",
                   help="the second gain the network outputs: log Ti (default) or log ki = log(kp/Ti)")
    t.add_argument("--aux", action="store_true",
                   help="also estimate the plant: mu, mass_delta, actuator_lag, sensor_delay (those the data has)")
    t.add_argument("--aux-weight", type=finite_number, default=0.5, help="weight of the plant estimates in the loss")
    t.add_argument("--init", metavar="MODEL", help="continue training from this model file's weights and "
                   "normalisation (same experiment); epochs are numbered after its own")
    t.add_argument("--resume", action="store_true", help="continue from OUT.ckpt")
    t.add_argument("--force", action="store_true", help="start over even if OUT or OUT.ckpt exists")
    t.add_argument("--stop-after", type=positive_int, help="stop after this many epochs of this run (resume later)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    pr = sub.add_parser("predict", help="gains for windows with a trained model",
                        description="Reads u, y (M x N, rad and rad/s) and writes kp, ti (M).")
    pr.add_argument("--model", required=True)
    pr.add_argument("--windows", required=True)
    pr.add_argument("--out", required=True)
    pr.add_argument("--threads", type=positive_int, default=1)
    pr.add_argument("--force", action="store_true", help="replace OUT if it exists")
    pr.add_argument("--checks", action="store_true",
                    help="judge each window with the tuner's own checks (window, bounds, consistency, intervals, "
                         "margins): adds accepted, reason, kind, the plant estimate and the intervals")
    pr.add_argument("--intervals", default="", metavar="FILE",
                    help="with --checks: the interval calibration (default: the model's own, MODEL.intervals.json, "
                         "if it exists; 'none': no intervals)")
    pr.add_argument("--actuator-lag", type=float, default=-1.0, metavar="S",
                    help="with --checks, a model of the real-car family: the car's actuator lag, measured on the "
                         "bench [s] (default -1: estimated from each window)")
    pr.add_argument("--sensor-delay", type=int, default=-1, metavar="SAMPLES",
                    help="with --checks: the car's yaw-rate latency [samples] (default -1: estimated)")
    pr.set_defaults(func=cmd_predict)

    ca = sub.add_parser("calibrate", help="calibrate a model's 95 %% intervals on windows of known plants",
                        description="Split conformal calibration of the intervals the tuner gives kp, Ti, mu and "
                                    "mass_delta (docs/trust.md). WINDOWS: fresh `yaw-retuner dataset --experiment "
                                    "e2|e3` windows, never trained on.")
    ca.add_argument("--model", required=True)
    ca.add_argument("--windows", required=True)
    ca.add_argument("--out", required=True, help="calibration JSON (the tuner's default: MODEL.intervals.json; for "
                    "an E3 model's tuner estimating the actuator: MODEL.estimated.intervals.json)")
    ca.add_argument("--level", type=finite_number, default=0.95, help="coverage level (default 0.95)")
    ca.add_argument("--force", action="store_true", help="replace OUT if it exists")
    ca.add_argument("--actuator", choices=("known", "estimated"), default="known",
                    help="an E3 model: calibrate the tuner told each car's actuator lag and latency (known, "
                         "default) or estimating them; the tuner uses the calibration with that setting only")
    ca.set_defaults(func=cmd_calibrate)

    ev = sub.add_parser("evaluate",
                        help="the paper's Table II on E1 (default), or the sim-to-real table (--experiment e3)",
                        description="e1: GB, BB, VRFT and the given models on the same E1 test windows (the paper's "
                                    "Table II, Figs. 5-7). e3: every method on fresh closed-loop windows of each plant "
                                    "group of the real-car family, scored on the true plant. Writes a results folder "
                                    "(table.md, PNG figures, JSON).")
    ev.add_argument("--experiment", choices=("e1", "e3"), default="e1")
    ev.add_argument("--out", help="results folder (default results/e1 or results/e3)")
    ev.add_argument("--test", help="test set .npz (default: generate --scenarios windows with --seed)")
    ev.add_argument("--scenarios", type=positive_int, default=1000)
    ev.add_argument("--seed", type=nonneg_int, default=2, help="test-set seed (default 2; training uses 1)")
    ev.add_argument("--wavenet", help="WaveNet model file (row WN)")
    ev.add_argument("--wavenet-paper", help="paper-size WaveNet model file (row WN-paper)")
    ev.add_argument("--cnn", help="CNN model file (row CNN)")
    ev.add_argument("--skip", nargs="*", default=[], choices=("gb", "gb-ext", "bb", "vrft", "tuner"),
                    help="baselines to leave out (gb-ext, and tuner, the E3 tuner's refined rows: e3 only)")
    ev.add_argument("--limit", type=positive_int, help="e1: use only the first N test windows")
    ev.add_argument("--windows", type=positive_int, default=240, help="e3: windows per plant group (default 240)")
    ev.add_argument("--bb-windows", type=positive_int, default=60,
                    help="e3: of those, how many the black-box workflow (~0.3 s each) identifies (default 60)")
    ev.add_argument("--groups", nargs="*", help="e3: only these plant groups (default: all)")
    ev.set_defaults(func=cmd_evaluate)

    add_runtime_parsers(sub)

    for command in COMMANDS:
        c = sub.add_parser(command.NAME, help=command.HELP, description=command.DESCRIPTION)
        command.add_arguments(c)
        c.set_defaults(func=command.run)

    i = sub.add_parser("inspect", help="summarise a dataset or prediction .npz file, or a model .pt file")
    i.add_argument("file")
    i.add_argument("--json", action="store_true", help="the full summary, metadata included, as JSON")
    i.set_defaults(func=cmd_inspect)
    return p


def _terminate(signum, frame):
    raise KeyboardInterrupt   # unwind through the same clean-up as Ctrl-C: no partial files


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        return args.func(args)
    except CliError as e:
        print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        note = getattr(args, "interrupt_note", "nothing was written")
        print(f"{PROG} {args.command}: interrupted; {note}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
