"""`yaw-retuner adapt`: a model for a described car, from its vehicle file to a working tuner in one command."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..cli_common import PROG, CliError, ensure_output_dir, finite_number, nonneg_int, positive_int

NAME = "adapt"
HELP = "a model for another car: windows of its vehicle file, the shipped E3 model fine-tuned on them, intervals"
DESCRIPTION = ("From a vehicle file to a working tuner: E3 windows of that car (`dataset --vehicle`), the shipped E3 "
               "WaveNet continued on them (`train --init`, fresh windows of the car every epoch), and both interval "
               "calibrations on fresh windows of it (`calibrate`). Writes DIR/e3_wavenet_NAME.pt with its "
               "calibrations, DIR/vehicle.yaml, DIR/adapt.json (each step's time) and the tuner's parameters to use. "
               "Resumable: run it again after an interruption (the data sets are kept in DIR/data, training resumes "
               "from its checkpoint). The shipped model alone already refines on any described car (vehicle:=FILE); "
               "docs/vehicles.md measures what the fine-tuning adds.")

ARCH = ["--arch", "wavenet", "--channels", "12", "--two-channel", "--readout", "mean", "--speed-input", "channel",
        "--target", "ki", "--aux", "--fresh-windows"]        # the shipped E3 WaveNet's (scripts/train.sh e3 wavenet)
CALIBRATION_SEED_OFFSET = 7919


def add_arguments(p) -> None:
    p.add_argument("--vehicle", required=True, metavar="FILE|NAME", help="the car's vehicle file (docs/vehicles.md) "
                   "or a shipped car's name")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    p.add_argument("--init", metavar="MODEL", default="", help="the model to continue (default: the shipped E3 "
                   "WaveNet, models/e3_wavenet.pt)")
    p.add_argument("--scenarios", type=positive_int, default=4000, help="training windows of the car (default 4000)")
    p.add_argument("--epochs", type=positive_int, default=10, help="epochs of fine-tuning (default 10)")
    p.add_argument("--lr", type=finite_number, default=3e-4, help="learning rate of the fine-tuning (default 3e-4)")
    p.add_argument("--calibration-windows", type=positive_int, default=1000,
                   help="fresh windows of the car for each interval calibration (default 1000)")
    p.add_argument("--seed", type=nonneg_int, default=1, help="seed of the car's windows (default 1)")
    p.add_argument("--workers", type=positive_int, default=2, help="processes that simulate windows (default 2)")
    p.add_argument("--threads", type=positive_int, default=1, help="threads of the training (default 1)")
    p.add_argument("--force", action="store_true", help="start over: regenerate the data and retrain")


def _step(argv: list, what: str) -> float:
    """One command of this package, in this process; its time [s]. A failure stops the whole, naming the step."""
    from ..cli import main
    t0 = time.perf_counter()
    print(f"{PROG} adapt: {what}: {PROG} {' '.join(map(str, argv))}", file=sys.stderr, flush=True)
    rc = main([str(a) for a in argv])
    if rc != 0:
        raise CliError(f"{what} failed (exit {rc}); what was written so far is kept: run adapt again to go on")
    return time.perf_counter() - t0


def run(args) -> int:
    from ..core.vehicle_file import vehicle_of, write_vehicle
    from ..resources import shipped_model
    try:
        vehicle = vehicle_of(args.vehicle)
    except ValueError as e:
        raise CliError(f"--vehicle: {e}") from None
    if not 0 < args.lr <= 1:
        raise CliError(f"--lr must lie in (0, 1], got {args.lr:g}")
    init = args.init or str(shipped_model("e3_wavenet.pt"))
    if not Path(init).is_file():
        raise CliError(f"--init: no such model file {init}")
    out = ensure_output_dir(args.out)
    data = ensure_output_dir(str(out / "data"))
    car_file = write_vehicle(vehicle, out / "vehicle.yaml")          # the car as the model was made for it
    model = out / f"e3_wavenet_{vehicle.name}.pt"
    train_npz, cal_npz = data / "train.npz", data / "calibration.npz"
    steps: dict[str, float] = {}
    t0 = time.perf_counter()
    for path, n, seed, what in ((train_npz, args.scenarios, args.seed, "training windows"),
                                (cal_npz, args.calibration_windows, args.seed + CALIBRATION_SEED_OFFSET,
                                 "calibration windows")):
        if args.force or not path.exists():
            steps[what] = _step(["dataset", "--experiment", "e3", "--scenarios", n, "--seed", seed, "--out", path,
                                 "--vehicle", car_file, "--workers", args.workers, "--force"], what)
    ckpt = model.with_name(model.name + ".ckpt")
    if ckpt.exists() and not args.force:
        train = ["train", *ARCH, "--data", train_npz, "--out", model, "--resume", "--epochs", args.epochs]
    else:
        train = ["train", *ARCH, "--data", train_npz, "--out", model, "--init", init, "--epochs", args.epochs,
                 "--lr", args.lr, "--seed", args.seed, "--force"]
    steps["fine-tuning"] = _step(train + ["--threads", args.threads, "--quiet"], "fine-tuning")
    for actuator, suffix in (("known", ".intervals.json"), ("estimated", ".estimated.intervals.json")):
        steps[f"calibration ({actuator})"] = _step(
            ["calibrate", "--model", model, "--windows", cal_npz, "--actuator", actuator, "--force",
             "--out", model.with_name(model.stem + suffix)], f"calibration ({actuator})")
    from ..learning.checkpoint import load_checkpoint
    metrics = load_checkpoint(model).get("metrics")
    ros = (f"tuner: -p model:={model}; plant and controller: -p vehicle:={car_file}")
    summary = {"vehicle": vehicle.summary(), "vehicle_file": str(car_file), "model": str(model), "init": init,
               "scenarios": args.scenarios, "epochs": args.epochs, "calibration_windows": args.calibration_windows,
               "seed": args.seed, "seconds": steps, "total_seconds": time.perf_counter() - t0, "ros_args": ros,
               **({"metrics": metrics} if metrics else {})}
    from ..files import atomic_write_text
    atomic_write_text(out / "adapt.json", json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    print(f"{PROG} adapt: {vehicle.name} in {summary['total_seconds']:.0f} s; {ros}", file=sys.stderr)
    return 0
