"""Undecimated wavelet transforms and the multiscale-product edge detector (seed §3.6.1).

Two shift-invariant transforms over circular (periodic) signals of any length:

- :func:`modwt` / :func:`imodwt`: the maximal overlap discrete wavelet transform
  (Percival & Walden 2000, ch. 5), the transform the seed uses for comparison.
- :func:`modwpt` / :func:`imodwpt`: the maximal overlap discrete wavelet packet transform
  (Walden & Contreras Cristan 1998), the seed's MODWPT (§3.6.1-3.6.2, §5.2.1).

Both are computed here by circular filtering in the frequency domain (rFFT), not with
``pywt.swt``: pywt only supplies the filters. pywt's SWT needs a length that is a multiple of
``2**level``; circular filtering has no such limit, so odd lengths work without padding, and the
packet tree (which pywt does not offer undecimated) shares the same code. ``pywt.swt`` with
``norm=True`` serves the tests as an independent reference.

Filters (Percival & Walden's notation): the MODWT scaling and wavelet filters are
``g~ = rec_lo / sqrt(2)`` and ``h~ = rec_hi / sqrt(2)`` of an orthogonal ``pywt.Wavelet`` (so that
``h_l = (-1)^l g_{L-1-l}``); at level j they are upsampled by ``2**(j-1)``. Their transfer
functions satisfy ``|G~(f)|^2 + |H~(f)|^2 = 1`` at every frequency, which makes each synthesis
step (the adjoint of the analysis step) an exact inverse and each split energy-preserving.

Conventions: filtering is causal circular convolution, ``W_t = sum_l h~_l X_{(t - l) mod N}``, so
coefficients lag the features that cause them (a time-alignment shift is applied only where it
matters, in the edge detector). Boundaries are periodic; callers that want a reflection boundary
(``pipeline.denoise`` does) extend the series symmetrically first.
"""

from __future__ import annotations

import math
import numbers
from functools import lru_cache

import numpy as np
import pywt
from scipy import signal
from scipy.fft import next_fast_len

from pipeline.arrays import fill_gaps

__all__ = [
    "DEFAULT_MIN_STEP_M_S2",
    "edge_components",
    "imodwpt",
    "imodwt",
    "modwpt",
    "modwpt_bands_hz",
    "modwpt_node",
    "modwt",
    "multiscale_product",
    "reflect",
    "wavelet_edges",
]

MAX_LEVEL = 10
"""Deepest decomposition accepted (a 2**10-node packet tree is already very large)."""

DEFAULT_MIN_STEP_M_S2 = 0.5
"""Normalisation floor of the edge detector, m/s^2: about (mu_s - mu_k) g for a phone on a bare
desk (seed §3.6.1 contacts 0.216 / 0.164), the jump at the onset of sliding."""


# --------------------------------------------------------------------------
# Input checks and filters
# --------------------------------------------------------------------------


def _wavelet(wavelet: str | pywt.Wavelet) -> pywt.Wavelet:
    try:
        w = wavelet if isinstance(wavelet, pywt.Wavelet) else pywt.Wavelet(wavelet)
    except (ValueError, TypeError):
        raise ValueError(
            f"Unknown wavelet {wavelet!r}; use a discrete pywt name such as 'db1', 'db4' or 'sym8'."
        ) from None
    if not w.orthogonal:
        raise ValueError(
            f"Wavelet {w.name!r} is not orthogonal; the MODWT and MODWPT need an orthogonal "
            "wavelet (db, sym, coif, haar)."
        )
    return w


def _level(level: object) -> int:
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
        raise ValueError(f"level must be an integer from 1 to {MAX_LEVEL}, got {level!r}.")
    if not 1 <= int(level) <= MAX_LEVEL:
        raise ValueError(f"level must be from 1 to {MAX_LEVEL}, got {level}.")
    return int(level)


def _series(x: object, what: str = "x") -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1 or arr.size < 2:
        raise ValueError(
            f"{what} must be a 1-D array of at least 2 samples, got shape {arr.shape}."
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite everywhere (fill NaN gaps first).")
    return arr


def _transfer(filt: np.ndarray, stride: int, n: int) -> np.ndarray:
    """rFFT (n points) of ``filt`` upsampled by ``stride`` and wrapped circularly onto n samples."""
    taps = np.zeros(n)
    np.add.at(taps, (stride * np.arange(filt.size)) % n, filt)
    return np.fft.rfft(taps)


@lru_cache(maxsize=256)
def _level_transfers(name: str, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(G~_j, H~_j): MODWT scaling and wavelet transfer functions of level j on n samples."""
    w = pywt.Wavelet(name)
    g = np.asarray(w.rec_lo) / math.sqrt(2.0)
    h = np.asarray(w.rec_hi) / math.sqrt(2.0)
    g_j, h_j = _transfer(g, 2 ** (j - 1), n), _transfer(h, 2 ** (j - 1), n)
    g_j.setflags(write=False)
    h_j.setflags(write=False)
    return g_j, h_j


def _packet_uses_wavelet_filter(node: int) -> bool:
    """Walden & Contreras Cristan's rule: node n takes h~ if n mod 4 is 1 or 2, else g~.

    Alternating the filter under odd parents keeps the nodes of every level in frequency
    (sequency) order instead of the natural (Paley) order of the plain tree.
    """
    return node % 4 in (1, 2)


# --------------------------------------------------------------------------
# MODWT
# --------------------------------------------------------------------------


def modwt(x: np.ndarray, wavelet: str | pywt.Wavelet = "db4", level: int = 4) -> np.ndarray:
    """Maximal overlap discrete wavelet transform of a 1-D series (Percival & Walden 2000).

    Parameters
    ----------
    x : (n,) finite samples; any length n >= 2 (no power-of-two requirement).
    wavelet : an orthogonal pywt wavelet or its name.
    level : number of levels J, 1..10.

    Returns
    -------
    (J + 1, n) array: rows ``W_1, ..., W_J`` (wavelet coefficients, level j covering
    ``[1/2^(j+1), 1/2^j]`` cycles per sample) and last row ``V_J`` (scaling coefficients,
    ``[0, 1/2^(J+1)]``). Circular boundary; energy is conserved:
    ``sum(coeffs**2) == sum(x**2)``.

    Relation to pywt (checked in the tests, lengths a multiple of ``2**J``): pywt's SWT filters
    by correlation (anti-causally) where the MODWT convolves, so with ``L`` the filter length,
    ``pywt.swt(x, wavelet, J, norm=True, trim_approx=True)[-j]`` equals
    ``np.roll(modwt(x[::-1], wavelet, J)[j - 1][::-1], (L // 2 - 1) * (2**j - 1))``; without
    ``norm=True`` pywt's level-j coefficients are ``2**(j/2)`` times larger.
    """
    x = _series(x)
    w = _wavelet(wavelet)
    level = _level(level)
    n = x.size
    out = np.empty((level + 1, n))
    v = np.fft.rfft(x)
    for j in range(1, level + 1):
        g_j, h_j = _level_transfers(w.name, j, n)
        out[j - 1] = np.fft.irfft(h_j * v, n=n)
        v = g_j * v
    out[level] = np.fft.irfft(v, n=n)
    return out


def imodwt(coeffs: np.ndarray, wavelet: str | pywt.Wavelet = "db4") -> np.ndarray:
    """Inverse of :func:`modwt`: ``(J + 1, n)`` rows ``W_1..W_J, V_J`` back to the (n,) series.

    Each level is undone by its adjoint, ``V_{j-1} = G~_j* V_j + H~_j* W_j``, exact because
    ``|G~|^2 + |H~|^2 = 1``.
    """
    c = np.asarray(coeffs, dtype=float)
    if c.ndim != 2 or c.shape[0] < 2 or c.shape[1] < 2:
        raise ValueError(f"coeffs must be a (level + 1, n) array with level >= 1, got {c.shape}.")
    w = _wavelet(wavelet)
    level = _level(c.shape[0] - 1)
    n = c.shape[1]
    v = np.fft.rfft(c[level])
    for j in range(level, 0, -1):
        g_j, h_j = _level_transfers(w.name, j, n)
        v = np.conj(g_j) * v + np.conj(h_j) * np.fft.rfft(c[j - 1])
    return np.fft.irfft(v, n=n)


# --------------------------------------------------------------------------
# MODWPT
# --------------------------------------------------------------------------


def modwpt(x: np.ndarray, wavelet: str | pywt.Wavelet = "db4", level: int = 4) -> np.ndarray:
    """Maximal overlap discrete wavelet packet transform (Walden & Contreras Cristan 1998).

    The full packet tree without downsampling: at level j every node of level j-1 is split by
    the MODWT filters ``g~, h~`` upsampled by ``2**(j-1)``, by circular convolution. This is the
    seed's MODWPT (seed Eq. 3-18..3-20 in its undecimated form, §3.6.1).

    Parameters
    ----------
    x : (n,) finite samples, any length n >= 2.
    wavelet : an orthogonal pywt wavelet or its name.
    level : tree depth J, 1..10 (memory is ``2**J * n`` floats).

    Returns
    -------
    (2**J, n) array of the level-J nodes in FREQUENCY (sequency) order: row n is the seed's
    component ``f_J^(n+1)`` and covers nominally ``[n, n+1] / 2**(J+1)`` cycles per sample
    (``[n, n+1] * fs / 2**(J+1)`` Hz; see :func:`modwpt_bands_hz`). Row 0 equals the MODWT
    scaling coefficients ``V_J``; the last row is the highest-frequency component
    ``f_J^(2^J)``. Energy is conserved: ``sum(w**2) == sum(x**2)``.
    """
    x = _series(x)
    w = _wavelet(wavelet)
    level = _level(level)
    n = x.size
    spectra = [np.fft.rfft(x)]
    for j in range(1, level + 1):
        g_j, h_j = _level_transfers(w.name, j, n)
        spectra = [
            (h_j if _packet_uses_wavelet_filter(node) else g_j) * spectra[node // 2]
            for node in range(2**j)
        ]
    return np.fft.irfft(np.asarray(spectra), n=n, axis=-1)


def imodwpt(coeffs: np.ndarray, wavelet: str | pywt.Wavelet = "db4") -> np.ndarray:
    """Inverse of :func:`modwpt`: ``(2**J, n)`` frequency-ordered nodes back to the (n,) series.

    Each parent is rebuilt from its two children by the adjoint of the split,
    ``P = U_a* C_a + U_b* C_b``, where the children's filters are ``g~`` and ``h~`` in some order;
    exact because ``|G~|^2 + |H~|^2 = 1``.
    """
    c = np.asarray(coeffs, dtype=float)
    if c.ndim != 2 or c.shape[1] < 2:
        raise ValueError(f"coeffs must be a (2**level, n) array, got shape {c.shape}.")
    level = round(math.log2(c.shape[0])) if c.shape[0] >= 2 else 0
    if c.shape[0] != 2**level:
        raise ValueError(f"coeffs must have 2**level rows (level >= 1), got {c.shape[0]} rows.")
    w = _wavelet(wavelet)
    level = _level(level)
    n = c.shape[1]
    spectra = list(np.fft.rfft(c, axis=-1))
    for j in range(level, 0, -1):
        g_j, h_j = _level_transfers(w.name, j, n)
        filt = [np.conj(h_j if _packet_uses_wavelet_filter(node) else g_j) for node in range(2**j)]
        spectra = [
            filt[2 * p] * spectra[2 * p] + filt[2 * p + 1] * spectra[2 * p + 1]
            for p in range(2 ** (j - 1))
        ]
    return np.fft.irfft(spectra[0], n=n)


def modwpt_node(
    x: np.ndarray, wavelet: str | pywt.Wavelet = "db1", level: int = 1, node: int = 1
) -> np.ndarray:
    """One MODWPT node (row ``node`` of ``modwpt(x, wavelet, level)``) without the whole tree.

    Walks the single path from the root to the node, so it costs ``level`` filters instead of
    ``2**level``. ``node`` is the frequency-ordered index, 0..2**level - 1.
    """
    x = _series(x)
    w = _wavelet(wavelet)
    level = _level(level)
    if isinstance(node, bool) or not isinstance(node, (int, np.integer)):
        raise ValueError(f"node must be an integer, got {node!r}.")
    if not 0 <= node < 2**level:
        raise ValueError(f"node must be from 0 to {2**level - 1} at level {level}, got {node}.")
    n = x.size
    spec = np.fft.rfft(x)
    for j in range(1, level + 1):
        g_j, h_j = _level_transfers(w.name, j, n)
        node_j = int(node) >> (level - j)  # the ancestor of ``node`` at level j
        spec = (h_j if _packet_uses_wavelet_filter(node_j) else g_j) * spec
    return np.fft.irfft(spec, n=n)


def modwpt_bands_hz(level: int, fs: float) -> np.ndarray:
    """Nominal frequency band [low, high] in Hz of each level-``level`` MODWPT node, (2**J, 2).

    Node n covers ``[n, n+1] * fs / 2**(J+1)``; real filters overlap their neighbours a little
    (less for longer wavelets).
    """
    level = _level(level)
    if not (isinstance(fs, numbers.Real) and math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive sampling rate in Hz, got {fs!r}.")
    edges = np.arange(2**level + 1) * (fs / 2 ** (level + 1))
    return np.column_stack([edges[:-1], edges[1:]])


# --------------------------------------------------------------------------
# Multiscale-product edge detector (seed Eq. 3-21)
# --------------------------------------------------------------------------


def reflect(x: np.ndarray) -> np.ndarray:
    """Half-sample symmetric extension, so circular filters see no jump at the wrap.

    x is followed by its mirror image; between them the last value is
    repeated just enough to reach ``scipy.fft.next_fast_len`` (every junction
    stays continuous; a record of 18,001 samples otherwise costs an FFT four
    times slower). Transform the result and keep the first ``x.size`` samples.
    """
    n = x.size
    pad = next_fast_len(2 * n, real=True) - 2 * n
    return np.concatenate([x, np.full(pad, x[-1]), x[::-1]])


def _raw_components(x: np.ndarray, wavelet: str, j1: int) -> np.ndarray:
    """Unaligned ``f_j^(2^j)`` for j = 1..j1 (highest-frequency node of each level)."""
    return np.array([modwpt_node(x, wavelet, j, 2**j - 1) for j in range(1, j1 + 1)])


@lru_cache(maxsize=64)
def _step_response(wavelet: str, j1: int) -> tuple[int, float]:
    """(lag, peak) of |P_1j1| for a unit step: where the product peaks after the step, and how high.

    The lag realigns the product with the first sample after a jump; the peak scales the
    normalisation floor (a step of ``min_step_m_s2`` gives ``peak * min_step_m_s2**j1``).
    """
    half = 8 * 2**j1 * pywt.Wavelet(wavelet).dec_len
    step = np.concatenate([np.zeros(half), np.ones(half)])
    p = np.abs(np.prod(_raw_components(step, wavelet, j1), axis=0))
    lag = int(np.argmax(p[half // 2 : half + half // 2])) + half // 2 - half
    return lag, float(p.max())


def _check_edge_args(wavelet: object, j1: object) -> tuple[str, int]:
    name = _wavelet(wavelet).name
    if isinstance(j1, bool) or not isinstance(j1, (int, np.integer)) or not 1 <= j1 <= 6:
        raise ValueError(f"j1 must be an integer from 1 to 6, got {j1!r}.")
    return name, int(j1)


def edge_components(acc_m_s2: np.ndarray, *, wavelet: str = "db1", j1: int = 3) -> np.ndarray:
    """The seed's per-level edge components ``f_j^(2^j)``, j = 1..j1, time-aligned, (j1, n).

    Row j-1 is the highest-frequency MODWPT node of level j (seed §3.6.1, Fig. 3-4 a-c), in
    m/s^2. The series is reflected at both ends (no wrap-around jump) and every row is shifted by
    the lag of the multiscale product's step response, so a jump between samples k-1 and k shows
    at index k. NaN samples are filled linearly for the transform and are NaN again here.
    """
    name, j1 = _check_edge_args(wavelet, j1)
    x = np.asarray(acc_m_s2, dtype=float)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"acc_m_s2 must be a 1-D array of at least 2 samples, got {x.shape}.")
    filled, bad = fill_gaps(x), ~np.isfinite(x)
    n = x.size
    lag, _ = _step_response(name, j1)
    comps = np.roll(_raw_components(reflect(filled), name, j1), -lag, axis=1)[:, :n]
    comps[:, bad] = np.nan
    return comps


def multiscale_product(
    acc_m_s2: np.ndarray,
    *,
    wavelet: str = "db1",
    j1: int = 3,
    min_step_m_s2: float = DEFAULT_MIN_STEP_M_S2,
) -> np.ndarray:
    """Normalised multiscale product ``|P_1j1|`` in [0, 1] (seed Eq. 3-21), (n,).

    ``P_1j1 = prod_{j=1..j1} f_j^(2^j)`` (see :func:`edge_components`), divided by the larger
    of its own maximum (the seed's normalisation to [0, 1]) and the product that a clean step of
    ``min_step_m_s2`` would give. The floor keeps a record without any real jump (smooth motion,
    a phone lying still) from having its largest wiggle blown up to 1. NaN stays NaN.
    """
    name, j1 = _check_edge_args(wavelet, j1)
    if not (math.isfinite(min_step_m_s2) and min_step_m_s2 >= 0):
        raise ValueError(f"min_step_m_s2 must be finite and >= 0, got {min_step_m_s2!r}.")
    p = np.abs(np.prod(edge_components(acc_m_s2, wavelet=name, j1=j1), axis=0))
    _, unit_peak = _step_response(name, j1)
    finite = p[np.isfinite(p)]
    scale = max(float(finite.max()) if finite.size else 0.0, unit_peak * min_step_m_s2**j1)
    return p / scale if scale > 0 else np.zeros_like(p)


def wavelet_edges(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    wavelet: str = "db1",
    j1: int = 3,
    threshold: float = 0.3,
    min_step_m_s2: float = DEFAULT_MIN_STEP_M_S2,
    min_separation_s: float = 0.0,
) -> np.ndarray:
    """Stick/slip transition edges by the multiscale product (seed §3.6.1, Eq. 3-21), (n,) bool.

    Edges are the local maxima of :func:`multiscale_product` that exceed ``threshold`` (the
    seed's 0.3 criterion with the Haar wavelet 'db1'; seed j1 = 1..4, default 3 = ``P_13``).
    A jump between samples k-1 and k is marked at k.

    Parameters
    ----------
    acc_m_s2 : (n,) horizontal phone acceleration, m/s^2, evenly sampled; NaN allowed (never an
        edge).
    fs : sampling rate, Hz.
    threshold : in (0, 1], on the normalised product.
    min_step_m_s2 : normalisation floor (see :func:`multiscale_product`); 0 gives the seed's pure
        normalisation by the record's own maximum, which always finds at least one edge.
    min_separation_s : closest allowed spacing of two edges, s (0: any two local maxima).

    Limits (why the seed found it weak on measured data): smooth motion is not invisible. With
    'db1', a ramp of slope ``d`` per sample gives every component ``d / 2``, the same product
    as a step of ``d * 2**((j1 - 1) / 2)``; so floor motion with jerk ``J`` m/s^3 reads like a
    jump of about ``J / fs * 2**((j1 - 1) / 2)``, and two jumps of heights ``a < b`` in one
    record have product ratio ``(a / b)**j1``, so the smaller is missed once that ratio falls
    below ``threshold``.
    """
    if not (isinstance(fs, numbers.Real) and math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive sampling rate in Hz, got {fs!r}.")
    if not (isinstance(threshold, numbers.Real) and 0 < threshold <= 1):
        raise ValueError(f"threshold must be in (0, 1], got {threshold!r}.")
    if not (math.isfinite(min_separation_s) and min_separation_s >= 0):
        raise ValueError(f"min_separation_s must be finite and >= 0, got {min_separation_s!r}.")
    p = multiscale_product(acc_m_s2, wavelet=wavelet, j1=j1, min_step_m_s2=min_step_m_s2)
    distance = max(1, round(min_separation_s * fs))
    peaks, _ = signal.find_peaks(np.nan_to_num(p, nan=0.0), height=threshold, distance=distance)
    edges = np.zeros(p.size, dtype=bool)
    edges[peaks] = True
    return edges
