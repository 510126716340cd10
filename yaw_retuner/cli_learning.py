"""Commands of the learning issue: train, predict, evaluate, and inspecting model files.

torch is imported inside the commands, so `yaw-retuner rule` and `dataset` start without it.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from .cli_common import CliError, ensure_output_dir
from .core import E1Spec, generate_e1
from .core.datasets import DatasetError, check_writable, load_npz, save_npz

def cmd_train(args) -> int:
    from .learning.checkpoint import CheckpointError
    from .learning.models import CNNConfig, WaveNetConfig
    from .learning.train import TrainConfig, TrainingError, train
    out = Path(args.out)
    try:
        check_writable(out)
    except DatasetError as e:
        raise CliError(f"--out: {e}") from None
    from .learning.checkpoint import resume_path
    if not (args.resume or args.force) and (out.exists() or resume_path(out).exists()):
        raise CliError(f"--out: {out} (or its checkpoint) exists; --resume continues it, --force starts over")
    if args.arch == "wavenet":
        model_cfg = WaveNetConfig(channels=args.channels or 4, interleave=not args.two_channel,
                                  readout=args.readout, separate=args.separate, speed_input=args.speed_input)
    else:
        model_cfg = CNNConfig(readout="mean" if args.readout == "mean" else "flatten", speed_input=args.speed_input)
    if not 0.0 <= args.aux_weight <= 100.0:
        raise CliError(f"--aux-weight must lie in [0, 100], got {args.aux_weight:g}")
    cfg = TrainConfig(epochs=args.epochs, batch=args.batch, lr=args.lr, seed=args.seed,
                      schedule=args.schedule, fresh_windows=args.fresh_windows, threads=args.threads,
                      init_from=args.init, precision=args.precision,
                      low_mass_fraction=args.low_mass_fraction, target=args.target, aux=args.aux,
                      aux_weight=args.aux_weight, device=args.device)
    if args.init and args.resume:
        raise CliError("--init starts a continued run; --resume continues one: use one of them")
    try:
        metrics = train(args.data, str(out), model_cfg, cfg, resume=args.resume, progress=not args.quiet,
                        stop_after=args.stop_after)
    except (DatasetError, TrainingError, CheckpointError) as e:
        raise CliError(str(e)) from None
    print(json.dumps({"model": str(out), **metrics}, indent=2))
    return 0


def cmd_predict(args) -> int:
    from .learning.normalise import NormalisationError
    from .learning.predictor import CheckpointError, Predictor
    try:
        check_writable(args.out)
        arrays, meta = load_npz(args.windows, required=("u", "y"))
        spec = meta.get("spec", {})
        # Windows made by `yaw-retuner dataset` say what they are: the model must match them.
        predictor = Predictor(args.model, experiment=spec.get("experiment"),
                              ts_s=spec.get("vehicle", {}).get("ts_s"), window=spec.get("window"),
                              threads=min(args.threads, os.cpu_count() or 1))
    except (DatasetError, CheckpointError) as e:
        raise CliError(str(e)) from None
    speed = arrays.get("speed")
    if predictor.takes_speed and speed is None:
        raise CliError(f"{args.windows}: {args.model} was trained over speeds: the windows need `speed` (M,) [m/s]")
    t0 = time.perf_counter()
    try:
        out = predictor.predict_plant(arrays["u"], arrays["y"], speed=speed if predictor.takes_speed else None)
    except NormalisationError as e:
        raise CliError(f"{args.windows}: {e}") from None
    dt = time.perf_counter() - t0
    kp, ti = out["kp"], out["ti"]
    save_npz(args.out, out, {"model": str(args.model), "windows": str(args.windows),
                             "experiment": predictor.experiment})
    summary = {"out": str(args.out), "windows": int(len(kp)), "seconds": dt,
               "ms_per_window": dt / len(kp) * 1e3}
    if "kp" in arrays and "ti" in arrays and arrays["kp"].shape == kp.shape:
        from .learning.train import relative_rms_pct
        summary["kp_rms_pct"] = relative_rms_pct(arrays["kp"], kp)
        summary["ti_rms_pct"] = relative_rms_pct(arrays["ti"], ti)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_evaluate_e3(args) -> int:
    """The sim-to-real table on the plant groups of the real-car family (yaw_retuner.sim2real)."""
    from .learning.checkpoint import CheckpointError
    from .resources import shipped_model
    from .sim2real import GROUPS, METHODS, run_sim2real, write_sim2real
    if args.test or args.wavenet_paper or args.limit:
        raise CliError("--test, --wavenet-paper and --limit belong to --experiment e1")
    models = {}
    given = (("WN", args.wavenet), ("CNN", args.cnn))
    if not any(p for _, p in given):                     # the shipped closed-loop models
        try:
            given = (("WN-E2", str(shipped_model("e2_wavenet.pt"))), ("CNN-E2", str(shipped_model("e2_cnn.pt"))))
        except FileNotFoundError as e:
            raise CliError(str(e)) from None
    for name, path in given:
        if path:
            if not Path(path).is_file():
                raise CliError(f"no such model file: {path}")
            models[name] = path
    methods = tuple(m for m in METHODS if m.lower() not in args.skip)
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
                                                       file=sys.stderr, flush=True))
    except CheckpointError as e:
        raise CliError(str(e)) from None
    files = write_sim2real(res, out)
    print((out / "table.md").read_text(), end="")
    print(f"{len(groups)} groups x {args.windows} windows, {time.perf_counter() - t0:.0f} s; wrote {', '.join(files)} "
          f"to {out}")
    return 0


def cmd_evaluate(args) -> int:
    if args.experiment == "e3":
        return cmd_evaluate_e3(args)
    from .core.experiments import spec_from_dict
    from .evaluation import evaluate, write_results
    from .learning.checkpoint import CheckpointError
    if "gb-ext" in args.skip or args.groups is not None:
        raise CliError("gb-ext and --groups belong to --experiment e3")
    out = Path(args.out or "results/e1")
    if out.exists() and not out.is_dir():
        raise CliError(f"--out: {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CliError(f"--out: cannot write to {out}: {e}") from None
    models = {}
    for name, path in (("CNN", args.cnn), ("WN", args.wavenet), ("WN-paper", args.wavenet_paper)):
        if path:
            if not Path(path).is_file():
                raise CliError(f"no such model file: {path}")
            models[name] = path
    baselines = tuple(b for b in ("GB", "BB", "VRFT") if b.lower() not in args.skip)
    if args.test:
        try:
            test, meta = load_npz(args.test, required=("u", "y", "kp", "ti", "mu", "mass_delta"))
            spec = spec_from_dict(meta["spec"])
        except (DatasetError, KeyError, ValueError) as e:
            raise CliError(f"--test: {e}") from None
        seed = int(meta.get("seed", args.seed))
    else:
        spec, seed = E1Spec(), args.seed
        test = generate_e1(args.scenarios, seed, spec)
    if args.limit:
        test = {k: v[:args.limit] for k, v in test.items()}
    t0 = time.perf_counter()
    try:
        res = evaluate(test, spec, models, baselines, seed)
    except CheckpointError as e:
        raise CliError(str(e)) from None
    files = write_results(res, out)
    print((out / "table.md").read_text(), end="")
    print(f"{len(test['kp'])} test windows, {time.perf_counter() - t0:.0f} s; wrote {', '.join(files)} to {out}")
    return 0


def _inspect_model(args) -> int:
    from .learning.checkpoint import CheckpointError, load_checkpoint
    try:
        ck = load_checkpoint(args.file)
    except CheckpointError as e:
        raise CliError(str(e)) from None
    info = {"file": str(args.file), "config": ck["config"], "metrics": ck["metrics"],
            "experiment": ck["experiment"].get("experiment"), "train": ck.get("train"),
            "dataset": ck.get("dataset"), "label_bounds": ck["label_bounds"]}
    if args.json:
        info["log"] = ck.get("log")
        print(json.dumps(info, indent=2))
        return 0
    m, c = ck["metrics"], ck["config"]
    print(f"{args.file}: {c['arch']} ({m['parameters']:,} parameters), trained on {info['experiment']}")
    print("  config: " + ", ".join(f"{k}={v}" for k, v in c.items() if k != "arch"))
    ki = f", ki {m['val_ki_rms_pct']:.3f} %" if m.get("val_ki_rms_pct") is not None else ""
    print(f"  validation rms(1 - k/k^): kp {m['val_kp_rms_pct']:.3f} %, Ti {m['val_ti_rms_pct']:.3f} %{ki} "
          f"(best epoch {m['best_epoch']} of {m['epochs']})")
    plant = [(k[:-4], v) for k, v in m.items() if k.endswith("_rms") and k.startswith("val_")]
    if plant:
        print("  plant estimates, validation rms: " + ", ".join(f"{k[4:]} {v:.4g}" for k, v in plant))
    norm = ck.get("normalisation", {})
    if norm.get("speed_mean") is not None:
        print(f"  takes the window's speed; trained over {ck.get('label_bounds', {}).get('speed')} m/s")
    print(f"  training time {m['train_seconds'] / 60:.1f} min")
    return 0
