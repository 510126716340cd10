"""Dataset files: NumPy .npz with the arrays and a JSON metadata string, written atomically."""
from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from ..files import atomic_file
from ..files import atomic_write_text as _atomic_write_text

__all__ = ["DatasetError", "check_writable", "save_npz", "load_npz", "atomic_write_text", "npz_bytes",
           "memory_limit_bytes"]

MEMORY_SHARE = 0.8        # of the memory available, what one file's arrays may take


class DatasetError(ValueError):
    """A dataset file that is missing, unreadable or not what was asked for."""


def not_regular(path: str | os.PathLike) -> str | None:
    """What `path` is if it exists and is not a regular file (a symbolic link counts, whatever it points to):
    "directory", "symbolic link", "FIFO", "device", "socket" or "special file"; None otherwise."""
    path = Path(path)
    if not os.path.lexists(path) or (path.is_file() and not path.is_symlink()):
        return None
    return ("symbolic link" if path.is_symlink() else "directory" if path.is_dir() else "FIFO" if path.is_fifo()
            else "device" if path.is_char_device() or path.is_block_device()
            else "socket" if path.is_socket() else "special file")


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early, before any work, if `path` cannot be created or replaced."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        raise DatasetError(f"{path} is a directory, not a file name")
    kind = not_regular(path)
    if kind is not None:
        raise DatasetError(f"{path} exists and is a {kind}, not a regular file: refusing to replace it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise DatasetError(f"directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DatasetError(f"directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise DatasetError(f"{path} exists and is not writable")
    return path


def memory_limit_bytes() -> float:
    """MEMORY_SHARE of the memory available now (MemAvailable; without /proc/meminfo, 8 GB), or
    $YAW_RETUNER_MEMORY_LIMIT_GB where it is set (a machine shared with other work)."""
    env = os.environ.get("YAW_RETUNER_MEMORY_LIMIT_GB")
    if env:
        try:
            return float(env) * 1e9
        except ValueError:
            raise DatasetError(f"YAW_RETUNER_MEMORY_LIMIT_GB={env!r} is not a number") from None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return MEMORY_SHARE * int(line.split()[1]) * 1024
    except OSError:
        pass
    return MEMORY_SHARE * 8e9


def npz_bytes(path: str | os.PathLike) -> int:
    """What the arrays of an .npz take once loaded, from the .npy headers alone (nothing is decompressed);
    DatasetError if a header claims more data than its member holds, or the file is not an .npz."""
    path = Path(path)
    total = 0
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                        np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(f)
                    header = f.tell()
                n = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if dtype.hasobject:
                    raise DatasetError(f"{path}: {info.filename} holds Python objects, which are never loaded")
                if n > info.file_size - header + 16:
                    raise DatasetError(f"{path}: {info.filename} claims {shape} {dtype} ({n / 1e9:.3g} GB) but holds "
                                       f"{info.file_size / 1e9:.3g} GB: truncated or forged")
                total += n
    except DatasetError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({str(e)[:200]})") from e
    return total


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write arrays + meta to `path` via a temporary file in the same directory: all or nothing."""
    path = check_writable(path)
    with atomic_file(path, "wb", perm=0o666) as f:        # a dataset is an ordinary file: 0666 less the umask
        _write_npz(f, {"meta": np.array(json.dumps(meta, sort_keys=True)), **arrays})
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
    need = npz_bytes(path)
    limit = memory_limit_bytes()
    if need > limit:
        raise DatasetError(f"{path}: its arrays would take {need / 1e9:.3g} GB in memory, more than the "
                           f"{limit / 1e9:.3g} GB this machine has available")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({str(e)[:200]})") from e
    if any(n.endswith("data.pkl") for n in names):
        raise DatasetError(f"{path}: a PyTorch file, not a data set (a model is given with --model, inspected as .pt)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({str(e)[:200]})") from e
    odd = [k for k, v in arrays.items() if not isinstance(v, np.ndarray)]
    if odd:
        raise DatasetError(f"{path}: {', '.join(odd)} are not .npy arrays: not an .npz data file")
    meta = {}
    if "meta" in arrays:
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: metadata is not valid JSON ({e})") from e
        if not isinstance(meta, dict):
            raise DatasetError(f"{path}: metadata is a JSON {type(meta).__name__}, not an object")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DatasetError(f"{path}: missing arrays {', '.join(missing)} (has {', '.join(sorted(arrays))})")
    return arrays, meta


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """`files.atomic_write_text` after `check_writable`: a reader never sees half of it, and a directory,
    FIFO or device in its place is refused with a clear error rather than replaced."""
    return _atomic_write_text(check_writable(path), text)
