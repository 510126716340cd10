"""Shared pieces of the command line: the program's name, the error type, argument parsers and the checks
several commands make (commands/ holds one module per command)."""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path


PROG = "yaw-retuner"


class CliError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


def finite_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _int_at_least(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be {'> 0' if minimum == 1 else f'>= {minimum}'}, got {value}")
    return value


def positive_int(text: str) -> int:
    return _int_at_least(text, 1)


def nonneg_int(text: str) -> int:
    return _int_at_least(text, 0)


def scheduler(text: str) -> str:
    """--scheduler: local, local:N or tcp://HOST:PORT (yaw_retuner.parallel)."""
    from .parallel import SchedulerError, check_scheduler
    try:
        return check_scheduler(text)
    except SchedulerError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_scheduler(parser, what: str) -> None:
    parser.add_argument("--scheduler", type=scheduler, metavar="local[:N]|tcp://HOST:PORT",
                        help=f"run {what} as tasks on Dask: a local cluster of N worker processes (default: one per "
                             "core) or a running `dask scheduler`; the figures are the serial run's (default: serial, "
                             "in this process)")


def ensure_output_dir(path: str) -> Path:
    """Create `path` if needed and prove it writable with a probe file, before any work starts."""
    from .files import prepare_output_dir
    try:
        return prepare_output_dir(path)
    except OSError as e:
        raise CliError(str(e)) from None


MAX_THREADS = 256          # more threads than this crashed torch's thread pool (train --threads 100000: a segfault)


def check_threads(n: int, flag: str = "--threads") -> int:
    if not 1 <= n <= MAX_THREADS:
        raise CliError(f"{flag} must lie in [1, {MAX_THREADS}], got {n}")
    return n


def check_output_file(path: str | os.PathLike, inputs: dict[str, str | os.PathLike | None] | None = None,
                      force: bool = True, flag: str = "--out") -> Path:
    """Before any work: `path` may be written (a regular file or nothing there, in a writable directory), is
    none of the command's inputs, and exists only if `force` (the same policy in every command)."""
    from .core.datasets import DatasetError, check_writable
    p = Path(path)
    try:
        check_writable(p)
    except DatasetError as e:
        raise CliError(f"{flag}: {e}") from None
    for name, other in (inputs or {}).items():
        if other is None:
            continue
        o = Path(other)
        same = (p.exists() and o.exists() and os.path.samefile(p, o)) or p.resolve() == o.resolve()
        if same:
            raise CliError(f"{flag}: {p} is also the input {name}: refusing to overwrite an input")
    if p.exists() and not force:
        raise CliError(f"{flag}: {p} exists; --force replaces it")
    return p


def check_memory(need_bytes: float, what: str) -> None:
    """Refuse a request whose arrays alone would not fit in the memory available."""
    from .core.datasets import DatasetError, memory_limit_bytes
    try:
        limit = memory_limit_bytes()
    except DatasetError as e:
        raise CliError(str(e)) from None
    if need_bytes > limit:
        raise CliError(f"{what} would need about {need_bytes / 1e9:.3g} GB of memory; {limit / 1e9:.3g} GB are "
                       "available")


PLANT_FLAGS = {"model": "--plant", "mu": "--mu", "mass_delta": "--mass-delta", "speed": "--speed",
               "actuator_lag": "--actuator-lag", "sensor_delay": "--sensor-delay", "tyre": "--tyre",
               "vehicle": "--vehicle"}
VEHICLE_HELP = ("the car: a vehicle file (YAML: mass, yaw inertia, lf, lr, cornering stiffnesses; docs/vehicles.md) "
                "or a shipped car's name (bmw_320i, bmw_5_series, cadillac_srx, paper_sports_car); default the "
                "paper's car")


def add_vehicle(p, plant: bool = True) -> None:
    """The --vehicle flag (`plant`: it needs --plant car)."""
    p.add_argument("--vehicle", metavar="FILE|NAME", default=None,
                   help=VEHICLE_HELP + ("; with --plant car" if plant else ""))


def plant_config(args, **given):
    """The `PlantConfig` the plant flags describe (`given` over `args`; flags left out keep its defaults).

    The ranges are the plant node's, each reported under its flag; a paper twin given the car's
    actuator, latency or tyres is refused, as is an unstable discretisation of the twin.
    """
    from .core.plant_config import PlantConfig, range_problem
    values = {}
    for name, flag in PLANT_FLAGS.items():
        value = given[name] if name in given else getattr(args, name if name != "model" else "plant", None)
        if value is None:
            continue
        if name not in ("model", "tyre", "vehicle"):
            problem = range_problem(name, value)
            if problem:
                raise CliError(f"{flag}: {problem}")
        values[name] = value
    config = PlantConfig(**values)
    if config.model == "paper" and (config.actuator_lag or config.sensor_delay or config.tyre != "linear"):
        raise CliError("--actuator-lag, --sensor-delay and --tyre describe the real car: add --plant car")
    try:
        return config.checked()
    except ValueError as e:
        raise CliError(str(e)) from None


def real_array(arrays: dict, key: str, path, shape: tuple | None = None, ndim: int | None = None):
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


def trust_tuner(predictor, model: str, intervals: str | None, actuator: tuple[float, int] = (-1.0, -1)):
    """The tuner's decision code with its default settings, for commands that judge windows offline; the
    model's interval calibration (`intervals`: a file, '' for the model's own next to it, 'none' for none);
    the car's actuator lag [s] and latency [samples] where known (-1: estimated)."""
    from .identification.intervals import IntervalError
    from .retuner import offline_tuner
    try:
        return offline_tuner(predictor, model, intervals, actuator)
    except IntervalError as e:
        raise CliError(str(e)) from None
    except ValueError as e:
        raise CliError(f"--actuator-lag / --sensor-delay: {e}") from None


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


def check_hop(hop: int | None) -> None:
    from .retuner import MIN_HOP
    if hop is not None and hop < MIN_HOP:
        raise CliError(f"--hop must be at least {MIN_HOP} samples, got {hop}")
