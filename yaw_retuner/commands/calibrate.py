"""`yaw-retuner calibrate`: a model's 95 % intervals, split conformal."""
from __future__ import annotations

import json
from pathlib import Path

from ..cli_common import CliError, add_scheduler, check_output_file, finite_number, real_array, trust_tuner
from ..core.datasets import DatasetError, load_npz

NAME = "calibrate"
HELP = "calibrate a model's 95 %% intervals on windows of known plants"
DESCRIPTION = ('Split conformal calibration of the intervals the tuner gives kp, Ti, mu and mass_delta '
               '(docs/trust.md). WINDOWS: fresh `yaw-retuner dataset --experiment e2|e3` windows, never trained on.')


def add_arguments(ca) -> None:
    ca.add_argument("--model", required=True)
    ca.add_argument("--windows", required=True)
    ca.add_argument("--out", required=True, help="calibration JSON (the tuner's default: MODEL.intervals.json; for "
                    "an E3 model's tuner estimating the actuator: MODEL.estimated.intervals.json)")
    ca.add_argument("--level", type=finite_number, default=0.95, help="coverage level (default 0.95)")
    ca.add_argument("--force", action="store_true", help="replace OUT if it exists")
    ca.add_argument("--actuator", choices=("known", "estimated"), default="known",
                    help="an E3 model: calibrate the tuner told each car's actuator lag and latency (known, "
                         "default) or estimating them; the tuner uses the calibration with that setting only")
    add_scheduler(ca, "the windows' checks")


def run(args) -> int:
    from ..parallel import SchedulerError
    try:
        return _run(args)
    except SchedulerError as e:
        raise CliError(str(e)) from None


def _run(args) -> int:
    """Calibrate a model's 95 % intervals on windows with known plants (identification/intervals.py)."""
    from ..learning.predictor import CheckpointError, Predictor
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
    from ..retuner.families import TwinFamily
    tuner = trust_tuner(predictor, args.model, "none")
    if not isinstance(tuner.family, TwinFamily):
        raise CliError(f"{args.model} is a model of {predictor.experiment}: intervals are calibrated for models of "
                       "closed-loop windows (e2, e3), whose consistency check gives each window its scale")
    u = real_array(arrays, "u", args.windows, ndim=2)
    y = real_array(arrays, "y", args.windows, shape=u.shape)
    m = u.shape[0]
    truth = {k: real_array(arrays, k, args.windows, shape=(m,)) for k in ("kp", "ti", "mu", "mass_delta")}
    kp, ti = predictor.predict(u, y)
    from ..retuner.batch import consistency_all
    c = consistency_all(args.model, spec.get("experiment"), u, y, kp, ti, args.scheduler)
    keep = c["keep"]
    est = {"kp": kp, "ti": ti, "mu": c["mu"], "mass_delta": c["mass_delta"]}
    scales = {k: c[f"{k}_scale"] for k in truth}
    return _write_calibration(args, out_path, est, truth, scales, keep,
                              f"{Path(args.windows).name}: {spec.get('experiment')} windows, seed {meta.get('seed')}")


def _write_calibration(args, out_path, est: dict, truth: dict, scales: dict, keep, source: str,
                       actuator: str | None = None, tyres=None) -> int:
    """`calibrate`'s end: the calibration of the kept windows (and of each tyre model of their fits, `tyres`),
    written to OUT, and its summary printed."""
    from ..identification.intervals import calibrate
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
    from ..retuner.batch import judge_all
    need = ("speed", "actuator_lag", "sensor_delay") if args.actuator == "known" else ("speed",)
    missing = [k for k in need if k not in arrays]
    if missing:
        raise CliError(f"{args.windows}: an E3 calibration needs {', '.join(missing)} (M,) besides u, y and the labels")
    u = real_array(arrays, "u", args.windows, ndim=2)
    y = real_array(arrays, "y", args.windows, shape=u.shape)
    m = u.shape[0]
    col = {k: real_array(arrays, k, args.windows, shape=(m,)) for k in ("kp", "ti", "mu", "mass_delta", *need)}
    known = args.actuator == "known"
    pacejka = None
    if known and "pacejka" in arrays:
        pacejka = np.asarray(arrays["pacejka"])
        if pacejka.shape != (m,) or pacejka.dtype.kind not in "biu" or not np.isin(pacejka, (0, 1)).all():
            raise CliError(f"{args.windows}: pacejka must be (M,) booleans, got {pacejka.dtype} {pacejka.shape}")
        pacejka = pacejka.astype(bool)
    r = judge_all(args.model, spec.get("experiment"), u, y, col["speed"], col["actuator_lag"] if known else None,
                  col["sensor_delay"].astype(int) if known else None, pacejka, args.scheduler)
    keep = r["kind"] == ""                                     # the windows the tuner would accept
    est = {"kp": r["kp"], "ti": r["ti"], "mu": r["mu"], "mass_delta": r["mass_delta"]}
    scales = {"kp": r["log_kp_std"], "ti": r["log_ti_std"], "mu": r["mu_std"], "mass_delta": r["mass_delta_std"]}
    source = f"{Path(args.windows).name}: e3 windows, seed {meta.get('seed')}, actuator {args.actuator}"
    fit_tyres = np.where(r["pacejka"] == 1.0, "pacejka", "linear")     # the tyre model of each window's fit
    return _write_calibration(args, out_path, est, col, scales, keep, source, actuator=args.actuator,
                              tyres=fit_tyres)
