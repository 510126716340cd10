"""Writing files so that a reader never sees half of one, and output directories checked before any work.

Every file the package writes for later reading (data sets, model files, metadata.yaml, summaries, tables)
goes through `atomic_file`: a temporary file in the target's directory, renamed over the target on success
(`os.replace` is atomic within one file system), removed on any exception — Ctrl-C included.

Standard library only, and outside `core` (whose package import loads SciPy, ~1.5 s): the bag layer and
the nodes that record bags use it without paying for the numerical core.
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

__all__ = ["atomic_file", "atomic_write_text", "prepare_output_dir", "current_umask", "read_side_file",
           "SIDE_FILE_LIMIT"]

SIDE_FILE_LIMIT = 1 << 20  # bytes: the state, calibration and envelope files are a few kB; 1 MB is not one of them

_PROBE_BYTES = 65536       # what the output-directory probe writes: a full disk fails here, not after the work


def current_umask() -> int:
    """The process's umask, read without changing it where Linux says it (/proc/self/status): the
    os.umask(0) round trip would open a window in which another thread creates world-writable files."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "w", perm: int = 0o644, fsync: bool = False,
                encoding: str = "utf-8") -> Iterator[IO]:
    """Open a temporary file beside `path` for writing (mode "w" or "wb"); on a clean exit it gets the
    permissions `perm` less the umask (mkstemp makes 0600) and replaces `path`.

    `fsync` flushes the data to the disk before the rename, for files that must survive a power cut.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file writes with mode 'w' or 'wb', not {mode!r}")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": encoding})) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, perm & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str, perm: int = 0o644, fsync: bool = False) -> Path:
    """`text` written to `path` through `atomic_file`."""
    with atomic_file(path, "w", perm=perm, fsync=fsync) as f:
        f.write(text)
    return Path(path)


def prepare_output_dir(path: str | os.PathLike) -> Path:
    """Create the directory `path` if needed and prove it writable with a probe file (64 KiB, synced, so that
    a full disk is found too), before any work starts.

    NotADirectoryError where something other than a directory is there; PermissionError (or the OSError of
    the failing call) where it cannot be created or written; both say which directory and why.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{p} exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".probe-") as f:
            f.write(b"\0" * _PROBE_BYTES)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        why = f"output directory {p} is not writable: {e.strerror or e}"
        try:
            err = type(e)(why)              # keeps the kind (PermissionError, …) for callers that ask
        except TypeError:
            err = OSError(why)
        raise err from None
    return p


def read_side_file(path: str | os.PathLike, limit: int = SIDE_FILE_LIMIT) -> str:
    """The text of a small side file (a state file, a calibration, an envelope), refused (ValueError) before
    it is read when it is larger than `limit` bytes: a 20 MB state file took 20 s to parse, and held up
    SIGINT that long. OSError and UnicodeDecodeError pass through."""
    size = os.stat(path).st_size
    if size > limit:
        raise ValueError(f"{path} is {size:,} bytes, more than the {limit:,} such a file can need: not read")
    return Path(path).read_text()
