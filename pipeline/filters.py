"""Butterworth second-order sections, designed once per parameter set.

The chain designs the same few filters hundreds of times per building (the
high-pass of every bootstrap draw and noise draw, the sync's bands): scipy's
``butter`` costs about a millisecond each, 0.5 s of a 4-story assessment.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import signal


def butter_sos(
    order: int, cutoff_hz: float | tuple[float, float], *, btype: str = "lowpass", fs: float
) -> np.ndarray:
    """``scipy.signal.butter(order, cutoff_hz, btype, fs=fs, output="sos")``, designed once;
    each call gets its own copy (``sosfilt`` wants a writable array; a few dozen floats).
    A band's ``cutoff_hz`` is a ``(low, high)`` pair."""
    cutoff = tuple(float(c) for c in cutoff_hz) if np.ndim(cutoff_hz) else float(cutoff_hz)
    return _design(int(order), cutoff, btype, float(fs)).copy()


@lru_cache(maxsize=512)
def _design(order: int, cutoff: float | tuple[float, ...], btype: str, fs: float) -> np.ndarray:
    sos = signal.butter(order, cutoff, btype=btype, fs=fs, output="sos")
    sos.setflags(write=False)
    return sos
