"""Dataset files: NumPy .npz with the arrays and a JSON metadata string, written atomically."""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["DatasetError", "check_writable", "save_npz", "load_npz", "atomic_write_text"]


class DatasetError(ValueError):
    """A dataset file that is missing, unreadable or not what was asked for."""


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early, before any work, if `path` cannot be created or replaced."""
    path = Path(path)
    if path.is_dir():
        raise DatasetError(f"{path} is a directory, not a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise DatasetError(f"directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DatasetError(f"directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise DatasetError(f"{path} exists and is not writable")
    return path


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write arrays + meta to `path` via a temporary file in the same directory: all or nothing."""
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            _write_npz(f, {"meta": np.array(json.dumps(meta, sort_keys=True)), **arrays})
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)       # mkstemp makes 0600; a dataset is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _write_npz(f, arrays: dict[str, np.ndarray]) -> None:
    # np.savez stamps each member with the current time; a fixed stamp makes same seed → same bytes.
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asarray(arr), allow_pickle=False)


def load_npz(path: str | os.PathLike, required: tuple[str, ...] = ()) -> tuple[dict[str, np.ndarray], dict]:
    """Read a file written by `save_npz` (or any .npz holding the required arrays); meta may be absent."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from e
    meta = {}
    if "meta" in arrays:
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: metadata is not valid JSON ({e})") from e
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DatasetError(f"{path}: missing arrays {', '.join(missing)} (has {', '.join(sorted(arrays))})")
    return arrays, meta


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file via a temporary file in the same directory: a reader never sees half of it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
