"""Excitation and noise signals: the maximum-length PRBS of E1 and measurement noise (docs/design.md §3, §6)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["PRBS_BITS", "PRBS_TAPS", "PRBS_PERIOD", "prbs_sequence", "prbs_windows", "noise_std_for_snr",
           "add_snr_noise"]

PRBS_BITS = 9
PRBS_TAPS = (9, 5)          # x^9 + x^5 + 1
PRBS_PERIOD = 2 ** PRBS_BITS - 1


@lru_cache(maxsize=None)
def _mls(bits: int, taps: tuple[int, ...]) -> np.ndarray:
    # The Fibonacci LFSR a_k = XOR of a_{k-t} over the taps t, from the all-ones state: taps (9, 5)
    # is a_k = a_{k-5} ^ a_{k-9}, polynomial x^9 + x^5 + 1. scipy counts a tap t as bits - t. Imported here:
    # scipy.signal takes ~2 s to import (it loads scipy.stats), which every process would pay at start.
    from scipy.signal import max_len_seq
    seq, _ = max_len_seq(bits, state=np.ones(bits, dtype=np.int8),
                         taps=[bits - t for t in taps if t != bits])
    out = seq.astype(np.int8)
    out.setflags(write=False)
    return out


def prbs_sequence() -> np.ndarray:
    """One period (511 bits, values 0/1) of the 9-bit maximum-length sequence, read-only."""
    return _mls(PRBS_BITS, PRBS_TAPS)


def prbs_windows(offsets, n: int, amplitude: float) -> np.ndarray:
    """Windows (M, n) of the periodic PRBS at levels ±amplitude, window i starting at offsets[i].

    Bit 1 maps to +amplitude, bit 0 to -amplitude; one bit per sample.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    if offsets.ndim != 1:
        raise ValueError(f"offsets must be 1-D, got shape {offsets.shape}")
    idx = (offsets[:, None] + np.arange(n)[None, :]) % PRBS_PERIOD
    return np.where(prbs_sequence()[idx] == 1, amplitude, -amplitude)


def noise_std_for_snr(y_clean: np.ndarray, snr_db: float) -> np.ndarray:
    """σ = rms(y over the last axis) · 10^(−SNR/20), one per window."""
    rms = np.sqrt(np.mean(np.square(y_clean), axis=-1))
    return rms * 10.0 ** (-snr_db / 20.0)


def add_snr_noise(y_clean: np.ndarray, snr_db: float, standard_normal: np.ndarray) -> np.ndarray:
    """y + σ e with σ from `noise_std_for_snr` and e the given N(0, 1) draws of the same shape."""
    if standard_normal.shape != y_clean.shape:
        raise ValueError(f"noise draws {standard_normal.shape} do not match y {y_clean.shape}")
    return y_clean + noise_std_for_snr(y_clean, snr_db)[..., None] * standard_normal
