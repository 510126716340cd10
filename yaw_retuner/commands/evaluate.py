"""`yaw-retuner evaluate`: the paper's Table II on E1, or the sim-to-real table on the real-car family."""
from __future__ import annotations

import sys
import time

from ..cli_common import CliError, add_scheduler, check_model, ensure_output_dir, nonneg_int, positive_int
from ..core import E1Spec, generate_e1
from ..core.datasets import DatasetError, load_npz
from ..files import prepare_output_dir

NAME = "evaluate"
HELP = "the paper's Table II on E1 (default), the same on E2, or the sim-to-real table (--experiment e3)"
DESCRIPTION = ("e1: GB, BB, VRFT and the given models on the same E1 test windows (the paper's Table II, Figs. 5-7). "
               "e2: GB (initial state estimated), VRFT and the E2 models (default: the shipped WN and CNN) on "
               "closed-loop windows of the twin. "
               'e3: every method on fresh closed-loop windows of each plant group of the real-car family, scored on '
               'the true plant. Writes a results folder (table.md, PNG figures, JSON).')


def add_arguments(ev) -> None:
    ev.add_argument("--experiment", choices=("e1", "e2", "e3"), default="e1")
    ev.add_argument("--out", help="results folder (default results/e1, results/e2 or results/e3)")
    ev.add_argument("--test", help="test set .npz (default: generate --scenarios windows with --seed)")
    ev.add_argument("--scenarios", type=positive_int, default=1000)
    ev.add_argument("--seed", type=nonneg_int, default=2, help="test-set seed (default 2; training uses 1)")
    ev.add_argument("--wavenet", help="WaveNet model file (row WN)")
    ev.add_argument("--wavenet-paper", help="paper-size WaveNet model file (row WN-paper)")
    ev.add_argument("--cnn", help="CNN model file (row CNN)")
    ev.add_argument("--skip", nargs="*", default=[], choices=("gb", "gb-ext", "bb", "vrft", "tuner"),
                    help="baselines to leave out (gb-ext, and tuner, the E3 tuner's refined rows: e3 only)")
    ev.add_argument("--limit", type=positive_int, help="e1, e2: use only the first N test windows")
    ev.add_argument("--windows", type=positive_int, default=240, help="e3: windows per plant group (default 240)")
    ev.add_argument("--bb-windows", type=positive_int, default=60,
                    help="e3: of those, how many the black-box workflow (~0.3 s each) identifies (default 60)")
    ev.add_argument("--groups", nargs="*", help="e3: only these plant groups (default: all)")
    add_scheduler(ev, "the methods on chunks of windows (e3: and each group's windows)")


def cmd_evaluate_e3(args) -> int:
    """The sim-to-real table on the plant groups of the real-car family (yaw_retuner.sim2real)."""
    from ..learning.checkpoint import CheckpointError
    from ..parallel import SchedulerError
    from ..resources import shipped_model
    from ..sim2real import GROUPS, METHODS, run_sim2real, write_sim2real
    if args.test or args.wavenet_paper or args.limit:
        raise CliError("--test, --wavenet-paper and --limit belong to --experiment e1 (--test, --limit: e2 too)")
    models = {}
    given = (("WN", args.wavenet), ("CNN", args.cnn))
    tuners = {}
    if not any(p for _, p in given):                     # the shipped closed-loop models
        try:
            e3 = str(shipped_model("e3_wavenet.pt"))
            given = (("WN-E2", str(shipped_model("e2_wavenet.pt"))), ("CNN-E2", str(shipped_model("e2_cnn.pt"))),
                     ("WN-E3", e3))
        except FileNotFoundError as e:
            raise CliError(str(e)) from None
        if "tuner" not in args.skip:       # the tuner of the family: WN-E3 refined on the window
            tuners = {"tuner-E3": (e3, False), "tuner-E3, actuator known": (e3, True)}
    for name, path in given:
        if path:
            check_model(path, ("e2", "e3"), "the sim-to-real table (closed-loop windows)")
            models[name] = path
    methods = tuple(m for m in METHODS if m.lower() not in args.skip)
    if not models and not methods and not tuners:
        raise CliError("nothing to evaluate: every method skipped and no model given")
    names = [g.name for g in GROUPS]
    groups = GROUPS
    if args.groups:
        unknown = [g for g in args.groups if g not in names]
        if unknown:
            raise CliError(f"--groups: unknown group {unknown[0]!r} (groups: {', '.join(names)})")
        groups = tuple(g for g in GROUPS if g.name in args.groups)
    out = ensure_output_dir(args.out or "results/e3")
    t0 = time.perf_counter()
    try:
        res = run_sim2real(args.windows, args.seed, models, methods, args.bb_windows, groups,
                           progress=lambda name: print(f"  {name}: done ({time.perf_counter() - t0:.0f} s)",
                                                       file=sys.stderr, flush=True), tuners=tuners,
                           scheduler=args.scheduler)
    except (CheckpointError, SchedulerError) as e:
        raise CliError(str(e)) from None
    files = write_sim2real(res, out)
    print((out / "table.md").read_text(), end="")
    print(f"{len(groups)} groups x {args.windows} windows, {time.perf_counter() - t0:.0f} s; wrote {', '.join(files)} "
          f"to {out}")
    return 0


def run(args) -> int:
    if args.experiment == "e3":
        return cmd_evaluate_e3(args)
    from ..core.experiments import spec_from_dict
    from ..evaluation import evaluate, write_results
    from ..learning.checkpoint import CheckpointError
    from ..parallel import SchedulerError
    exp = args.experiment
    if "gb-ext" in args.skip or "tuner" in args.skip or args.groups is not None:
        raise CliError("gb-ext, tuner and --groups belong to --experiment e3")
    if exp == "e2" and args.wavenet_paper:
        raise CliError("--wavenet-paper is a model of E1: --experiment e1")
    models = {}
    for name, path in (("CNN", args.cnn), ("WN", args.wavenet), ("WN-paper", args.wavenet_paper)):
        if path:
            check_model(path, (exp,), "Table II (E1 windows)" if exp == "e1" else "the E2 table (closed-loop windows)")
            models[name] = path
    if exp == "e2" and not models:                       # the shipped models of the twin's closed loop
        from ..resources import shipped_model
        try:
            models = {"WN": str(shipped_model("e2_wavenet.pt")), "CNN": str(shipped_model("e2_cnn.pt"))}
        except FileNotFoundError as e:
            raise CliError(str(e)) from None
    baselines = tuple(b for b in ("GB", "BB", "VRFT") if b.lower() not in args.skip and not (exp == "e2" and b == "BB"))
    if exp == "e2" and "bb" not in args.skip:
        print("yaw-retuner evaluate: BB is left out of the E2 table: its workflow selects the model on a second "
              "experiment of the same plant, which an E2 window does not have", file=sys.stderr)
    if not models and not baselines:
        raise CliError("nothing to evaluate: every baseline skipped and no model given")
    try:
        out = prepare_output_dir(args.out or f"results/{exp}")
    except OSError as e:
        raise CliError(f"--out: {e}") from None
    if args.test:
        try:
            test, meta = load_npz(args.test, required=("u", "y", "kp", "ti", "mu", "mass_delta"))
            spec = spec_from_dict(meta["spec"])
        except (DatasetError, KeyError, ValueError) as e:
            raise CliError(f"--test: {e}") from None
        if spec.experiment != exp:
            raise CliError(f"--test: {args.test} holds {spec.experiment} windows, not {exp}")
        seed = int(meta.get("seed", args.seed))
    elif exp == "e2":
        from ..core.e2 import E2Spec, generate_e2
        spec, seed = E2Spec(), args.seed
        test = generate_e2(args.scenarios, seed, spec)
    else:
        spec, seed = E1Spec(), args.seed
        test = generate_e1(args.scenarios, seed, spec)
    if args.limit:
        test = {k: v[:args.limit] for k, v in test.items()}
    t0 = time.perf_counter()
    try:
        res = evaluate(test, spec, models, baselines, seed, args.scheduler)
    except (CheckpointError, SchedulerError) as e:
        raise CliError(str(e)) from None
    files = write_results(res, out)
    print((out / "table.md").read_text(), end="")
    print(f"{len(test['kp'])} test windows, {time.perf_counter() - t0:.0f} s; wrote {', '.join(files)} to {out}")
    return 0
