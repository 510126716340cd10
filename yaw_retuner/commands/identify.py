"""`yaw-retuner identify`: the car's actuator lag and latency from a drive of one car."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..cli_common import CliError, add_vehicle

NAME = "identify"
HELP = "the car's actuator lag and latency from a bag or a windows file of one car"
DESCRIPTION = ("Pools the windows of one car (mixed roads, loads and speeds) as the tuner node does while it learns "
               "its car, and prints the actuator lag and latency with their intervals as JSON, and the tuner's -p "
               "arguments to paste (on stderr). The tuner node learns them by itself; this tells them before a drive, "
               "or checks a drive afterwards.")


def add_arguments(p) -> None:
    p.add_argument("source", help="a bag (directory or .mcap) or a windows .npz with u, y (M, N) and speed (M,)")
    p.add_argument("--model", default="", help="model of the real-car family (default: the shipped E3 WaveNet)")
    p.add_argument("--intervals", default="", metavar="FILE",
                   help="interval calibration(s) (default: the model's own; 'none': none)")
    add_vehicle(p, plant=False)
    p.add_argument("--json", metavar="FILE", help="also write the result to FILE")


def _windows_of(source: str, predictor) -> list[tuple]:
    import numpy as np

    from ..core.datasets import DatasetError, load_npz
    from ..replay import ReplayError, bag_windows
    path = Path(source)
    if not path.exists():
        raise CliError(f"{source}: no such file or directory")
    if path.is_file() and path.suffix == ".npz":
        try:
            arrays, _ = load_npz(path, required=("u", "y", "speed"))
        except DatasetError as e:
            raise CliError(str(e)) from None
        u, y, speed = (np.asarray(arrays[k], float) for k in ("u", "y", "speed"))
        if u.ndim != 2 or y.shape != u.shape or speed.shape != (u.shape[0],):
            raise CliError(f"{source}: u and y must be (M, N) and speed (M,), got {u.shape}, {y.shape}, {speed.shape}")
        if u.shape[1] != predictor.window:
            raise CliError(f"{source}: windows of {u.shape[1]} samples, the model takes {predictor.window}")
        stamps = np.arange(u.shape[1], dtype=np.int64) * round(predictor.ts_s * 1e9)
        return [(stamps + i * (u.shape[1] + 10) * round(predictor.ts_s * 1e9), u[i], y[i],
                 np.full(u.shape[1], speed[i])) for i in range(len(u))]
    try:
        return bag_windows(path, predictor.window)
    except ReplayError as e:
        raise CliError(str(e)) from None


def run(args) -> int:
    from ..identification.intervals import IntervalError, calibrations_for
    from ..learning.predictor import CheckpointError, Predictor
    from ..core.scenario import NODE_DEFAULTS
    from ..resources import shipped_model
    from ..retuner.identify import identify_actuator
    model = args.model or str(shipped_model(NODE_DEFAULTS.tuner_model))
    try:
        predictor = Predictor(model, threads=1)
    except (CheckpointError, ValueError, OSError) as e:
        raise CliError(f"--model: {e}") from None
    try:
        cals, _ = calibrations_for(model, args.intervals, ("known", "estimated"))
    except IntervalError as e:
        raise CliError(f"--intervals: {e}") from None
    if args.vehicle:                             # a bad file is refused before the windows are read
        from ..core.vehicle_file import vehicle_of
        try:
            vehicle_of(args.vehicle)
        except ValueError as e:
            raise CliError(f"--vehicle: {e}") from None
    windows = _windows_of(args.source, predictor)
    if not windows:
        raise CliError(f"{args.source}: no complete window of {predictor.window} samples")
    from ..retuner import TunerSettings
    try:
        settings = TunerSettings(vehicle=args.vehicle or "")
        out = identify_actuator(predictor, windows, cals, settings)
    except ValueError as e:                      # a bad vehicle file (VehicleFileError) among them
        raise CliError(str(e)) from None
    out = {"source": str(args.source), "model": model, **({"vehicle": args.vehicle} if args.vehicle else {}), **out}
    text = json.dumps(out, indent=1)
    if args.json:
        from ..files import atomic_write_text
        try:
            atomic_write_text(args.json, text + "\n")
        except OSError as e:
            raise CliError(f"--json: cannot write {args.json}: {e}") from None
    print(text)
    if out.get("ros_args"):
        lag, w = 1e3 * out["actuator_lag_s"], 1e3 * out["actuator_lag_halfwidth_s"]
        print(f"lag {lag:.1f} +- {w:.1f} ms, latency {out['sensor_delay']} samples (p "
              f"{out['sensor_delay_probability'][str(out['sensor_delay'])]:.2f}) from {out['used']} of "
              f"{out['windows']} windows; the tuner: {out['ros_args']}", file=sys.stderr)
    else:
        print(f"no window of {args.source} told anything about the actuator", file=sys.stderr)
    return 0
