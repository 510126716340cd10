"""`yaw-retuner predict`: gains for windows with a trained model, optionally judged by the tuner's checks."""
from __future__ import annotations

import json
import os
import time

from ..cli_common import CliError, check_output_file, check_threads, positive_int, real_array, trust_tuner
from ..core.datasets import DatasetError, load_npz, save_npz

NAME = "predict"
HELP = 'gains for windows with a trained model'
DESCRIPTION = 'Reads u, y (M x N, rad and rad/s) and writes kp, ti (M).'


def add_arguments(pr) -> None:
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


MAX_STEER_RAD = 1.6          # |u| beyond this is no steering angle (π/2 and more)


MAX_YAW_RATE = 10.0          # rad/s; a car never turns at more than ~3 rad/s


def run(args) -> int:
    import numpy as np
    from ..learning.normalise import NormalisationError
    from ..learning.predictor import CheckpointError, Predictor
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
    u = real_array(arrays, "u", args.windows, ndim=2)
    y = real_array(arrays, "y", args.windows, shape=u.shape)
    if u.shape[0] == 0:
        raise CliError(f"{args.windows}: no windows (u has shape {u.shape})")
    for key, v, limit, unit in (("u", u, MAX_STEER_RAD, "rad"), ("y", y, MAX_YAW_RATE, "rad/s")):
        if np.max(np.abs(v)) > limit:
            raise CliError(f"{args.windows}: |{key}| reaches {np.max(np.abs(v)):.3g} {unit}, beyond any car's "
                           f"({limit:g} {unit}): not steer / yaw-rate windows in SI units")
    m = u.shape[0]
    labels = {k: real_array(arrays, k, args.windows, shape=(m,)) for k in ("kp", "ti") if k in arrays}
    speed = real_array(arrays, "speed", args.windows, shape=(m,)) if "speed" in arrays else None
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
        from ..learning.train import relative_rms_pct
        summary["kp_rms_pct"] = relative_rms_pct(labels["kp"], kp)
        summary["ti_rms_pct"] = relative_rms_pct(labels["ti"], ti)
    try:
        save_npz(out_path, out, {"model": str(args.model), "windows": str(args.windows),
                                 "experiment": predictor.experiment})
    except (DatasetError, OSError) as e:
        raise CliError(f"--out: cannot write {out_path}: {e}") from None
    print(json.dumps(summary, indent=2))
    return 0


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
