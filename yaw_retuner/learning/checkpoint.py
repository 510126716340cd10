"""Model files: a dict of primitives and tensors that loads with `torch.load(weights_only=True)`.

Keys of a model file: format, version, model (state_dict), config (architecture), normalisation,
experiment (the spec of the data it was trained on), train (training settings), log (one dict per epoch),
metrics, label_bounds. The resume checkpoint `<model>.ckpt` adds the optimiser, scheduler and RNG state.
"""
from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path

import torch

from ..files import atomic_file

__all__ = ["FORMAT", "VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint", "resume_path"]

FORMAT = "yaw_retuner-model"
VERSION = 1
REQUIRED = ("model", "config", "normalisation", "experiment", "metrics", "label_bounds")


class CheckpointError(ValueError):
    """A model file that is missing, corrupt or not a yaw_retuner model."""


def resume_path(model_path: str | os.PathLike) -> Path:
    return Path(str(model_path) + ".ckpt")


def save_checkpoint(path: str | os.PathLike, obj: dict) -> None:
    """Atomic write: a crash mid-save leaves the previous file intact."""
    with atomic_file(path, "wb") as f:
        torch.save({"format": FORMAT, "version": VERSION, **obj}, f)


def load_checkpoint(path: str | os.PathLike, required: tuple[str, ...] = REQUIRED) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such model file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, ValueError, OSError) as e:
        # torch's message goes on to explain how to switch the safe loading off: never pass that on.
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        if "weights_only" in first or "Weights only load failed" in first:
            first = "it holds objects other than tensors and plain values, which are never loaded"
        raise CheckpointError(f"{path}: not a readable model file ({type(e).__name__}: {first[:160]})") from e
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a yaw_retuner model file")
    if obj.get("version") != VERSION:
        raise CheckpointError(f"{path}: model file version {obj.get('version')!r}, this program reads {VERSION}")
    missing = [k for k in required if k not in obj]
    if missing:
        raise CheckpointError(f"{path}: model file lacks {', '.join(missing)}")
    for key in required:
        want = _TYPES.get(key)
        if want is not None and not isinstance(obj[key], want):
            raise CheckpointError(f"{path}: model file's {key} is a {type(obj[key]).__name__}, not a "
                                  f"{want.__name__ if isinstance(want, type) else 'dict'}")
    for key, sub in _NEEDS.items():
        if key in required:
            lacking = [k for k in sub if k not in obj[key]]
            if lacking:
                raise CheckpointError(f"{path}: model file's {key} lacks {', '.join(lacking)}")
    return obj


_TYPES = {"model": dict, "config": dict, "normalisation": dict, "experiment": dict, "metrics": dict,
          "label_bounds": dict}
_NEEDS = {"config": ("arch",), "experiment": ("experiment", "window")}
