"""The learning commands: train, predict, evaluate, and inspecting model files.

torch is imported inside the commands, so `yaw-retuner rule` and `dataset` start without it.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from .cli_common import CliError, check_output_file, check_threads, ensure_output_dir
from .core import E1Spec, generate_e1
from .core.datasets import DatasetError, load_npz, save_npz
from .files import prepare_output_dir


def cmd_train(args) -> int:
    from .learning.checkpoint import CheckpointError
    from .learning.models import CNNConfig, WaveNetConfig
    from .learning.train import TrainConfig, TrainingError, train
    from .learning.checkpoint import resume_path
    inputs = {"--data": args.data, "--init": args.init}
    out = check_output_file(args.out, inputs)
    check_output_file(resume_path(out), inputs, flag="--out's checkpoint")
    if not (args.resume or args.force) and (out.exists() or resume_path(out).exists()):
        raise CliError(f"--out: {out} (or its checkpoint) exists; --resume continues it, --force starts over")
    check_threads(args.threads)
    for flag, value, lo, hi in (("--lr", args.lr, 1e-7, 1.0), ("--epochs", args.epochs, 1, 100_000),
                                ("--batch", args.batch, 1, 65_536), ("--channels", args.channels or 4, 1, 256)):
        if not lo <= value <= hi:
            raise CliError(f"{flag} must lie in [{lo:g}, {hi:g}], got {value:g}")
    # Ctrl-C from here on: the files hold the last finished epoch (see the message in cli.main).
    args.interrupt_note = (f"{out} and {resume_path(out)} hold the last finished epoch, if any (--resume continues)")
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


MAX_STEER_RAD = 1.6          # |u| beyond this is no steering angle (π/2 and more)
MAX_YAW_RATE = 10.0          # rad/s; a car never turns at more than ~3 rad/s


def _real_array(arrays: dict, key: str, path, shape: tuple | None = None, ndim: int | None = None):
    """arrays[key] as float64, refused with one line unless real numbers (not bool, complex, strings), finite,
    of the shape asked for."""
    import numpy as np
    v = arrays[key]
    if v.dtype == bool or not (np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)):
        raise CliError(f"{path}: {key} must hold real numbers, holds {v.dtype}")
    if ndim is not None and v.ndim != ndim or shape is not None and v.shape != shape:
        raise CliError(f"{path}: {key} has shape {v.shape}, expected {shape or f'{ndim} dimensions'}")
    v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise CliError(f"{path}: {key} holds {int(np.count_nonzero(~np.isfinite(v)))} values that are not finite "
                       "(NaN or inf)")
    return v


def cmd_predict(args) -> int:
    import numpy as np
    from .learning.normalise import NormalisationError
    from .learning.predictor import CheckpointError, Predictor
    check_threads(args.threads)
    out_path = check_output_file(args.out, {"--windows": args.windows, "--model": args.model}, force=args.force)
    try:
        arrays, meta = load_npz(args.windows, required=("u", "y"))
    except DatasetError as e:
        raise CliError(str(e)) from None
    spec = meta.get("spec") if isinstance(meta.get("spec"), dict) else {}
    vehicle = spec.get("vehicle") if isinstance(spec.get("vehicle"), dict) else {}
    try:
        # Windows made by `yaw-retuner dataset` say what they are: the model must match them.
        predictor = Predictor(args.model, experiment=spec.get("experiment"), ts_s=vehicle.get("ts_s"),
                              window=spec.get("window"), threads=min(args.threads, os.cpu_count() or 1))
    except (CheckpointError, ValueError) as e:
        raise CliError(str(e)) from None
    u = _real_array(arrays, "u", args.windows, ndim=2)
    y = _real_array(arrays, "y", args.windows, shape=u.shape)
    if u.shape[0] == 0:
        raise CliError(f"{args.windows}: no windows (u has shape {u.shape})")
    for key, v, limit, unit in (("u", u, MAX_STEER_RAD, "rad"), ("y", y, MAX_YAW_RATE, "rad/s")):
        if np.max(np.abs(v)) > limit:
            raise CliError(f"{args.windows}: |{key}| reaches {np.max(np.abs(v)):.3g} {unit}, beyond any car's "
                           f"({limit:g} {unit}): not steer / yaw-rate windows in SI units")
    m = u.shape[0]
    labels = {k: _real_array(arrays, k, args.windows, shape=(m,)) for k in ("kp", "ti") if k in arrays}
    speed = _real_array(arrays, "speed", args.windows, shape=(m,)) if "speed" in arrays else None
    if predictor.takes_speed and speed is None:
        raise CliError(f"{args.windows}: {args.model} was trained over speeds: the windows need `speed` (M,) [m/s]")
    t0 = time.perf_counter()
    try:
        out = predictor.predict_plant(u, y, speed=speed if predictor.takes_speed else None)
        if args.checks:
            out = _checked(predictor, args.model, args.intervals, u, y, speed, out,
                           actuator=(args.actuator_lag, args.sensor_delay))
    except (NormalisationError, ValueError) as e:
        raise CliError(f"{args.windows}: {e}") from None
    dt = time.perf_counter() - t0
    kp, ti = out["kp"], out["ti"]
    summary = {"out": str(out_path), "windows": int(len(kp)), "seconds": dt, "ms_per_window": dt / len(kp) * 1e3}
    if args.checks:
        summary["accepted"] = int(out["accepted"].sum())
        kinds, counts = np.unique(out["kind"][~out["accepted"]], return_counts=True)
        summary["refused_by"] = {str(k): int(c) for k, c in zip(kinds, counts)}
    if len(labels) == 2:
        from .learning.train import relative_rms_pct
        summary["kp_rms_pct"] = relative_rms_pct(labels["kp"], kp)
        summary["ti_rms_pct"] = relative_rms_pct(labels["ti"], ti)
    try:
        save_npz(out_path, out, {"model": str(args.model), "windows": str(args.windows),
                                 "experiment": predictor.experiment})
    except (DatasetError, OSError) as e:
        raise CliError(f"--out: cannot write {out_path}: {e}") from None
    print(json.dumps(summary, indent=2))
    return 0


def trust_tuner(predictor, model: str, intervals: str | None, actuator: tuple[float, int] = (-1.0, -1)):
    """The tuner's decision code with its default settings, for commands that judge windows offline; the
    model's interval calibration (`intervals`: a file, '' for the model's own next to it, 'none' for none);
    the car's actuator lag [s] and latency [samples] where known (-1: estimated)."""
    from .identification.intervals import IntervalError, calibration_for
    from .retuner import TunerSettings, WindowTuner, actuator_setting
    try:
        cal, _ = calibration_for(model, intervals, actuator_setting(predictor.experiment, *actuator))
    except IntervalError as e:
        raise CliError(str(e)) from None
    try:
        settings = TunerSettings(apply_mode="log_only", actuator_lag=float(actuator[0]), sensor_delay=int(actuator[1]))
        return WindowTuner(predictor, settings, intervals=cal)
    except ValueError as e:
        raise CliError(f"--actuator-lag / --sensor-delay: {e}") from None


PLANT_OUT = ("mu", "mass_delta", "residual_ratio", "kp_low", "kp_high", "ti_low", "ti_high", "mu_low", "mu_high",
             "mass_delta_low", "mass_delta_high", "lateral_fraction", "phase_margin_deg", "crossover_hz",
             "actuator_lag", "sensor_delay", "kp_network", "ti_network")


def _checked(predictor, model: str, intervals: str | None, u, y, speed, out: dict,
             actuator: tuple[float, int] = (-1.0, -1)) -> dict:
    """`predict --checks`: each window through the tuner's `judge` (the same code as the node, every check
    that needs no history), its decision, reason and plant estimate with intervals."""
    import numpy as np
    tuner = trust_tuner(predictor, model, intervals, actuator)
    m, n = u.shape
    stamps = np.arange(n, dtype=np.int64) * round(predictor.ts_s * 1e9)
    accepted = np.zeros(m, bool)
    reason, kind = np.empty(m, dtype=object), np.empty(m, dtype=object)
    plant = {k: np.full(m, np.nan) for k in PLANT_OUT}
    kp, ti = np.array(out["kp"], float), np.array(out["ti"], float)
    for i in range(m):
        v = tuner.judge(stamps, u[i], y[i], None if speed is None else np.full(n, speed[i]))
        accepted[i], reason[i], kind[i] = v.reason is None, v.reason or "", v.kind or ""
        if np.isfinite(v.kp):
            kp[i], ti[i] = v.kp, v.ti
        for k, val in (v.plant or {}).items():
            if k in plant:
                plant[k][i] = val
    res = {**out, "kp": kp, "ti": ti, "accepted": accepted, "reason": reason.astype(str), "kind": kind.astype(str)}
    res.update({k: v for k, v in plant.items() if np.any(np.isfinite(v))})
    return res


def cmd_calibrate(args) -> int:
    """Calibrate a twin model's 95 % intervals on windows with known plants (identification/intervals.py)."""
    import numpy as np
    from .identification.consistency import check_consistency
    from .learning.predictor import CheckpointError, Predictor
    out_path = check_output_file(args.out, {"--windows": args.windows, "--model": args.model}, force=args.force)
    if not 0.5 <= args.level < 1:
        raise CliError(f"--level must lie in [0.5, 1), got {args.level}")
    try:
        arrays, meta = load_npz(args.windows, required=("u", "y", "kp", "ti", "mu", "mass_delta"))
    except DatasetError as e:
        raise CliError(str(e)) from None
    spec = meta.get("spec") if isinstance(meta.get("spec"), dict) else {}
    try:
        predictor = Predictor(args.model, experiment=spec.get("experiment"), threads=1)
    except (CheckpointError, ValueError) as e:
        raise CliError(str(e)) from None
    if predictor.experiment == "e3":
        return _calibrate_e3(args, predictor, arrays, meta, spec, out_path)
    from .retuner.families import TwinFamily
    tuner = trust_tuner(predictor, args.model, "none")
    if not isinstance(tuner.family, TwinFamily):
        raise CliError(f"{args.model} is a model of {predictor.experiment}: intervals are calibrated for models of "
                       "closed-loop windows (e2, e3), whose consistency check gives each window its scale")
    u = _real_array(arrays, "u", args.windows, ndim=2)
    y = _real_array(arrays, "y", args.windows, shape=u.shape)
    m = u.shape[0]
    truth = {k: _real_array(arrays, k, args.windows, shape=(m,)) for k in ("kp", "ti", "mu", "mass_delta")}
    kp, ti = predictor.predict(u, y)
    sigma = float(predictor.spec["noise_std"])
    est = {k: np.empty(m) for k in truth}
    scales = {k: np.empty(m) for k in truth}
    keep = np.zeros(m, bool)
    for i in range(m):
        c = check_consistency(u[i], y[i], kp[i], ti[i], sigma, tuner.family.inverse, tuner.settings.refine_steps)
        keep[i] = c.ratio <= tuner.settings.consistency_limit          # the windows the tuner would accept
        est["kp"][i], est["ti"][i], est["mu"][i], est["mass_delta"][i] = kp[i], ti[i], c.mu, c.mass_delta
        scales["kp"][i], scales["ti"][i] = c.log_gain_std(tuner.family.inverse)
        scales["mu"][i], scales["mass_delta"][i] = np.sqrt(np.maximum(np.diag(c.cov), 0.0))
    return _write_calibration(args, out_path, est, truth, scales, keep,
                              f"{Path(args.windows).name}: {spec.get('experiment')} windows, seed {meta.get('seed')}")


def _write_calibration(args, out_path, est: dict, truth: dict, scales: dict, keep, source: str,
                       actuator: str | None = None, tyres=None) -> int:
    """`calibrate`'s end: the calibration of the kept windows (and of each tyre model of their fits, `tyres`),
    written to OUT, and its summary printed."""
    from .identification.intervals import calibrate
    try:
        cal = calibrate({k: v[keep] for k, v in est.items()}, {k: truth[k][keep] for k in est},
                        {k: v[keep] for k, v in scales.items()}, args.model, source, args.level, actuator=actuator,
                        tyres=None if tyres is None else tyres[keep])
        cal.save(out_path)
    except ValueError as e:
        raise CliError(f"{args.windows}: {e}") from None
    except OSError as e:
        raise CliError(f"--out: cannot write {out_path}: {e}") from None
    print(json.dumps({"out": str(out_path), "windows": len(keep), "used": int(keep.sum()), **cal.to_dict()},
                     indent=1))
    return 0


def _calibrate_e3(args, predictor, arrays: dict, meta: dict, spec: dict, out_path) -> int:
    """`calibrate` for a model of the real-car family: each window judged by the tuner's own code
    (`retuner.judge_windows`: the network refined on the window, its scales from the refinement's covariance),
    told each car's actuator lag and latency or not (`--actuator`); with `known` also its tyre model where the
    file has it (`pacejka`): the calibration of a tuner that knows its car's hardware."""
    import numpy as np
    from .retuner import judge_windows
    need = ("speed", "actuator_lag", "sensor_delay") if args.actuator == "known" else ("speed",)
    missing = [k for k in need if k not in arrays]
    if missing:
        raise CliError(f"{args.windows}: an E3 calibration needs {', '.join(missing)} (M,) besides u, y and the labels")
    u = _real_array(arrays, "u", args.windows, ndim=2)
    y = _real_array(arrays, "y", args.windows, shape=u.shape)
    m = u.shape[0]
    col = {k: _real_array(arrays, k, args.windows, shape=(m,)) for k in ("kp", "ti", "mu", "mass_delta", *need)}
    known = args.actuator == "known"
    pacejka = None
    if known and "pacejka" in arrays:
        pacejka = np.asarray(arrays["pacejka"])
        if pacejka.shape != (m,) or pacejka.dtype.kind not in "biu" or not np.isin(pacejka, (0, 1)).all():
            raise CliError(f"{args.windows}: pacejka must be (M,) booleans, got {pacejka.dtype} {pacejka.shape}")
        pacejka = pacejka.astype(bool)
    r = judge_windows(predictor, u, y, col["speed"], col["actuator_lag"] if known else None,
                      col["sensor_delay"].astype(int) if known else None, pacejka=pacejka)
    keep = r["kind"] == ""                                     # the windows the tuner would accept
    est = {"kp": r["kp"], "ti": r["ti"], "mu": r["mu"], "mass_delta": r["mass_delta"]}
    scales = {"kp": r["log_kp_std"], "ti": r["log_ti_std"], "mu": r["mu_std"], "mass_delta": r["mass_delta_std"]}
    source = f"{Path(args.windows).name}: e3 windows, seed {meta.get('seed')}, actuator {args.actuator}"
    fit_tyres = np.where(r["pacejka"] == 1.0, "pacejka", "linear")     # the tyre model of each window's fit
    return _write_calibration(args, out_path, est, col, scales, keep, source, actuator=args.actuator,
                              tyres=fit_tyres)


def check_model(path: str, experiments: tuple[str, ...], use: str) -> None:
    """Before any output exists: the file is a model trained on one of `experiments`."""
    from .learning.checkpoint import CheckpointError, load_checkpoint
    if not Path(path).is_file():
        raise CliError(f"no such model file: {path}")
    try:
        exp = load_checkpoint(path)["experiment"].get("experiment")
    except CheckpointError as e:
        raise CliError(str(e)) from None
    if exp not in experiments:
        raise CliError(f"{path} was trained on {exp}; {use} needs a model of {' or '.join(experiments)}")


def cmd_evaluate_e3(args) -> int:
    """The sim-to-real table on the plant groups of the real-car family (yaw_retuner.sim2real)."""
    from .learning.checkpoint import CheckpointError
    from .resources import shipped_model
    from .sim2real import GROUPS, METHODS, run_sim2real, write_sim2real
    if args.test or args.wavenet_paper or args.limit:
        raise CliError("--test, --wavenet-paper and --limit belong to --experiment e1")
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
                                                       file=sys.stderr, flush=True), tuners=tuners)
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
    if "gb-ext" in args.skip or "tuner" in args.skip or args.groups is not None:
        raise CliError("gb-ext, tuner and --groups belong to --experiment e3")
    models = {}
    for name, path in (("CNN", args.cnn), ("WN", args.wavenet), ("WN-paper", args.wavenet_paper)):
        if path:
            check_model(path, ("e1",), "Table II (E1 windows)")
            models[name] = path
    baselines = tuple(b for b in ("GB", "BB", "VRFT") if b.lower() not in args.skip)
    if not models and not baselines:
        raise CliError("nothing to evaluate: every baseline skipped and no model given")
    try:
        out = prepare_output_dir(args.out or "results/e1")
    except OSError as e:
        raise CliError(f"--out: {e}") from None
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


def inspect_model(args) -> int:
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
