"""Shared pieces of the command line: the error type and argument parsers."""
from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path


class CliError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


def _finite(text: str) -> float:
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


def _positive_int(text: str) -> int:
    return _int_at_least(text, 1)


def _nonneg_int(text: str) -> int:
    return _int_at_least(text, 0)


def ensure_output_dir(path: str) -> Path:
    """Create `path` if needed and prove it writable with a probe file, before any work starts."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f"{p} exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".probe-") as f:
            f.write(b"\0" * 65536)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise CliError(f"output directory {p} is not writable: {e.strerror or e}") from None
    return p
