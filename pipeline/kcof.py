"""The seed's KCOF identification, its edge method and the threshold slip mask (seed §3.6-3.7).

While a phone slides on its surface the friction force, hence the phone's own horizontal
acceleration, sits on a plateau ``A_s = mu_k g`` (seed Eq. 3-15..3-17). This module finds that
plateau in the denoised horizontal magnitude ``|a_bar|`` (m/s^2, from
:func:`pipeline.slip.denoised_magnitude`, seed §3.6.3 steps 1-2), turns it into the kinetic
coefficient of friction (KCOF) ``mu_k`` and the KCOF into a per-sample slip mask. The slip
methods of :mod:`pipeline.slip` (``"kcof"``, ``"threshold"``, ``"edges"``) are built on it.
Measured figures behind the defaults: ``docs/design-notes.md``, "pipeline/kcof.py".

KCOF identification (seed §3.6.3, :func:`estimate_kcof`)
--------------------------------------------------------
The seed's steps 3-7, with its parameters as defaults:

3. ``a_dot``: first derivative of ``|a_bar|`` (central differences, m/s^3);
4. plateau points: ``|a_bar| > Th_a`` and ``|a_dot| < Th_zero`` (seed Eq. 3-22),
   Th_a = 1 m/s^2 (the seed's 0.1 g), Th_zero = 6 m/s^3;
5. outliers: the detected points are sorted by ``|a_bar|`` and those below Th_outlier = 40 % are
   removed. "Below 40 %" is read as *below the 40th percentile of the detected magnitudes*: the
   ``floor(0.4 m)`` smallest of the m detected points go (ties by time). The seed's Fig. 3-10
   draws the cut as a dashed line at "40 % in detected points", i.e. a rank in the sorted
   detections, and its parameter study sweeps it as a share of the detections; a share of the
   largest magnitude instead would hinge on one spike. Fortuitous plateaus (the rounded peaks of
   a phone that is still sticking) spread over every level between Th_a and the plateau, so the
   lower part of the sorted list is where they gather;
6. isolated points: a point is removed when its nearest other remaining point is more than
   Th_d = 0.02 s away (4 samples at 200 Hz); points with a neighbour within Th_d stay;
7. ``KCOF = mean(|a_bar|) / g`` over the points that remain.

Whether sliding happened at all is not part of the seed's seven steps: any record stronger than
Th_a has rounded peaks that pass step 4, so the seven steps alone would always produce a number.
Two checks decide whether the points left after step 6 are a friction plateau (otherwise the
estimate is ``None``):

- they add up to at least ``min_plateau_s`` = 0.2 s of record (40 samples at 200 Hz), and
- they agree on one level: their coefficient of variation is at most ``max_level_cv`` = 0.10.
  Every true plateau sits at the same ``mu_k g`` (seed Eq. 3-17), while the peaks of a sticking
  phone land wherever the floor motion puts them; a large level spread also goes with poor
  estimates, so the check withholds numbers that would mislead.

Known limit: on narrow-band floor motion (a floor of a building with a 0.5-1 s period) the slow,
flat-topped peaks of a sticking phone can pass both checks. The seed validated on broadband
shake-table records and shares this limit.

Slip mask (seed §3.7, :func:`threshold_mask`)
---------------------------------------------
A sample is sliding where ``|a_bar| >= threshold_factor * mu_k * g``, then every run of sliding
samples is widened by ``dilation_s`` on both sides (negative: narrowed). Defaults of the methods:
``threshold_factor`` = 0.85 and ``dilation_s`` = -0.01 s (two samples off each end at 200 Hz;
:func:`threshold_mask` itself defaults to no change). Why:

- the factor is below 1 because the estimate is the plateau's *mean*: with chattering and
  residual noise about half of the plateau lies below it;
- the contract's label (CONTRACT §6: relative speed above 0.01 m/s) starts and ends *inside*
  the plateau: the phone's acceleration is already ``mu_k g`` while its relative speed climbs
  from 0 to 0.01 m/s (10-20 ms for the seed's phones, driven by ``(mu_s - mu_k) g`` at
  breakaway) and again while it decays; narrowing the runs removes that overhang and, with it,
  the short excursions of a sticking phone above the threshold.

A chain that must drop every contaminated sample should *dilate* instead (``dilation_s`` > 0):
during the 0-0.01 m/s onset the phone already reads ``mu_k g``, not its floor; the mask's
default serves the contract's definition of sliding.

Edge method (seed §3.6.1, :func:`edge_kcof`)
--------------------------------------------
The seed's comparison method. The multiscale-product edge detector
(``pipeline.wavelets.wavelet_edges``, seed Eq. 3-21, 'db1', threshold 0.3, here on the finest
scale ``j1`` = 1) marks abrupt changes of ``|a_bar|``. The record between two consecutive edges is
a segment; a segment is a candidate plateau when its level (median ``|a_bar|``) exceeds Th_a, it
is flat (its ``|a_dot|`` has a median below Th_zero) and it lasts at least two samples. The
highest candidate level is the reference, and the candidates within ``level_tolerance`` (15 %)
below it are the plateaus; they must add up to ``min_plateau_s``, and the KCOF is their
duration-weighted mean level over g. The mask is then the threshold mask with that KCOF
(``mask_from="threshold"``, default) or the plateau segments themselves
(``mask_from="segments"``), which miss most sliding samples because few plateaus are bounded by
an edge at both ends once the anti-alias filter and the denoiser have rounded them. The seed
also found edges the weaker method on measured data; it is kept for comparison.

Missing samples
---------------
NaN marks a gap anywhere in ``|a_bar|``: a NaN sample is never sliding in the mask and never a
plateau point, and the derivative next to a gap is undefined, so no plateau point sits next to a
gap either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from pipeline.checks import finite_number, sampling_rate_hz
from pipeline.units import STANDARD_GRAVITY_M_S2
from pipeline.wavelets import wavelet_edges

__all__ = [
    "EDGE_J1",
    "EDGE_LEVEL_TOLERANCE",
    "MASK_DILATION_S",
    "MAX_LEVEL_CV",
    "MIN_PLATEAU_S",
    "THRESHOLD_FACTOR",
    "TH_A_M_S2",
    "TH_D_S",
    "TH_OUTLIER",
    "TH_ZERO_M_S3",
    "EdgeEstimate",
    "KcofEstimate",
    "dilate_mask",
    "drop_isolated",
    "drop_low_outliers",
    "edge_kcof",
    "estimate_kcof",
    "threshold_mask",
]

TH_A_M_S2 = 1.0
"""Th_a: smallest plateau magnitude, m/s^2 (seed §3.6.3: 0.1 g, the lowest KCOF of phones)."""

TH_ZERO_M_S3 = 6.0
"""Th_zero: largest |d|a_bar|/dt| on a plateau, m/s^3 (seed Fig. 3-9)."""

TH_OUTLIER = 0.40
"""Th_outlier: share of the detected points, lowest magnitudes first, dropped in step 5."""

TH_D_S = 0.02
"""Th_d: largest distance to a neighbouring detection, s (seed: 4 samples at 200 Hz)."""

MIN_PLATEAU_S = 0.2
"""Plateau points (after step 6) must add up to this much record, s, for sliding to count."""

MAX_LEVEL_CV = 0.10
"""Largest coefficient of variation of the plateau points' magnitudes for sliding to count."""

THRESHOLD_FACTOR = 0.85
"""Sliding where |a_bar| >= THRESHOLD_FACTOR * mu_k * g (the estimate is the plateau's mean)."""

MASK_DILATION_S = -0.01
"""Signed widening of the methods' masks, s: negative erodes (module notes, "Slip mask")."""

EDGE_LEVEL_TOLERANCE = 0.15
"""Edge method: segments within this fraction below the highest flat level count as sliding."""

EDGE_J1 = 1
"""Edge method: finest scale only (P_11 = f_1^2, the seed's best match in Fig. 3-6)."""


# --------------------------------------------------------------------------------------------
# Checks


def _mu_k(mu_k: object) -> float:
    return finite_number(mu_k, "mu_k (kinetic friction coefficient)", minimum=0.0)


def _check_magnitude(mag_m_s2: object) -> np.ndarray:
    mag = np.asarray(mag_m_s2, dtype=float)
    if mag.ndim != 1:
        raise ValueError(f"the magnitude must be a 1-D array, got shape {mag.shape}.")
    if np.any(np.isinf(mag)):
        raise ValueError("the magnitude contains infinite values; only NaN marks a gap.")
    return mag


# --------------------------------------------------------------------------------------------
# Steps 3-7: KCOF identification


def drop_low_outliers(index: np.ndarray, mag_m_s2: np.ndarray, th_outlier: float) -> np.ndarray:
    """Step 5: drop the ``floor(th_outlier * m)`` lowest-magnitude of m detected points.

    ``index`` are sample indices into ``mag_m_s2``; the result keeps time order. Ties are broken
    by time (the earlier point counts as lower). See the module notes for why a rank is used.
    """
    if not 0.0 <= th_outlier < 1.0:
        raise ValueError(f"th_outlier must be a fraction in [0, 1), got {th_outlier!r}.")
    index = np.asarray(index, dtype=np.intp)
    n_drop = math.floor(th_outlier * index.size)
    order = np.argsort(mag_m_s2[index], kind="stable")
    return np.sort(index[order[n_drop:]])


def drop_isolated(index: np.ndarray, max_gap_samples: int) -> np.ndarray:
    """Step 6: keep the points whose nearest other point is at most ``max_gap_samples`` away.

    ``index`` are increasing sample indices; a lone point, or one whose neighbours are all
    farther than the gap, is removed (seed §3.6.3: chattering and reversals).
    """
    if isinstance(max_gap_samples, bool) or not isinstance(max_gap_samples, (int, np.integer)):
        raise ValueError(f"max_gap_samples must be an integer, got {max_gap_samples!r}.")
    if max_gap_samples < 1:
        raise ValueError(f"max_gap_samples must be >= 1, got {max_gap_samples}.")
    index = np.asarray(index, dtype=np.intp)
    if index.size < 2:
        return index[:0]
    if np.any(np.diff(index) <= 0):
        raise ValueError("index must be strictly increasing sample indices.")
    gaps = np.diff(index)
    before = np.concatenate(([np.iinfo(np.intp).max], gaps))
    after = np.concatenate((gaps, [np.iinfo(np.intp).max]))
    return index[np.minimum(before, after) <= max_gap_samples]


@dataclass(frozen=True)
class KcofEstimate:
    """Result of the KCOF identification (seed §3.6.3) for one phone.

    ``mu_k`` is the estimate (dimensionless) or None when no sliding plateau was identified
    (``identified`` False, ``reason`` says why). ``plateau_index`` are the sample indices left
    after step 6, the points averaged in step 7 (provenance); ``level_m_s2`` their mean and
    ``level_cv`` their coefficient of variation (None with fewer than 2 points).
    ``n_detected``, ``n_after_outliers`` and ``n_after_isolated`` count the points after steps
    4, 5 and 6.
    """

    mu_k: float | None
    identified: bool
    reason: str
    plateau_index: np.ndarray
    level_m_s2: float | None
    level_cv: float | None
    n_detected: int
    n_after_outliers: int
    n_after_isolated: int
    params: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready provenance (no index array)."""
        return {
            "mu_k": self.mu_k,
            "identified": self.identified,
            "reason": self.reason,
            "level_m_s2": self.level_m_s2,
            "level_cv": self.level_cv,
            "n_detected": self.n_detected,
            "n_after_outliers": self.n_after_outliers,
            "n_after_isolated": self.n_after_isolated,
            **self.params,
        }


def estimate_kcof(
    mag_m_s2: np.ndarray,
    fs: float,
    *,
    th_a_m_s2: float = TH_A_M_S2,
    th_zero_m_s3: float = TH_ZERO_M_S3,
    th_outlier: float = TH_OUTLIER,
    th_d_s: float = TH_D_S,
    min_plateau_s: float = MIN_PLATEAU_S,
    max_level_cv: float = MAX_LEVEL_CV,
) -> KcofEstimate:
    """KCOF from the denoised horizontal magnitude ``|a_bar|`` (seed §3.6.3 steps 3-7).

    Parameters
    ----------
    mag_m_s2 : (n,) ``|a_bar|`` in m/s^2 (:func:`denoised_magnitude`), evenly sampled; NaN
        samples are never plateau points, nor are their neighbours.
    fs : sampling rate, Hz.
    th_a_m_s2, th_zero_m_s3, th_outlier, th_d_s : the seed's Th_a (m/s^2), Th_zero (m/s^3),
        Th_outlier (fraction) and Th_d (s); Th_d is rounded to whole samples (at least 1).
    min_plateau_s, max_level_cv : the checks that decide whether sliding was identified (module
        notes).

    Returns
    -------
    KcofEstimate; ``mu_k`` = mean of the plateau points / g (seed step 7) when identified, else
    None.
    """
    fs = sampling_rate_hz(fs)
    mag = _check_magnitude(mag_m_s2)
    th_a = finite_number(th_a_m_s2, "th_a_m_s2", minimum=0.0, strict=False)
    th_zero = finite_number(th_zero_m_s3, "th_zero_m_s3", minimum=0.0, strict=False)
    th_d = finite_number(th_d_s, "th_d_s", minimum=0.0, strict=False)
    min_plateau = finite_number(min_plateau_s, "min_plateau_s", minimum=0.0, strict=False)
    max_cv = finite_number(max_level_cv, "max_level_cv", minimum=0.0, strict=False)
    max_gap = max(1, round(th_d * fs))
    params = {
        "th_a_m_s2": th_a,
        "th_zero_m_s3": th_zero,
        "th_outlier": float(th_outlier),
        "th_d_s": th_d,
        "min_plateau_s": min_plateau,
        "max_level_cv": max_cv,
    }

    # Step 3: derivative of |a_bar|; NaN next to a gap, so no plateau point touches one.
    if mag.size >= 2:
        with np.errstate(invalid="ignore"):
            rate = np.gradient(mag) * fs
    else:
        rate = np.full(mag.size, np.nan)
    # Step 4 (seed Eq. 3-22); comparisons with NaN are False.
    with np.errstate(invalid="ignore"):
        detected = np.flatnonzero((mag > th_a) & (np.abs(rate) < th_zero))
    # Step 5 and 6.
    kept5 = drop_low_outliers(detected, mag, th_outlier)
    kept6 = drop_isolated(kept5, max_gap)

    level = float(np.mean(mag[kept6])) if kept6.size else None
    cv = float(np.std(mag[kept6]) / level) if kept6.size >= 2 and level else None
    need = max(2, math.ceil(min_plateau * fs - 1e-9))
    if detected.size == 0:
        reason = f"no sample with |a_bar| > {th_a} m/s^2 and |d|a_bar|/dt| < {th_zero} m/s^3"
    elif kept6.size < need:
        reason = (
            f"{kept6.size} plateau points after steps 5-6, fewer than the {need} "
            f"({min_plateau} s) a sliding plateau needs"
        )
    elif cv is None or cv > max_cv:
        reason = f"plateau points spread too much (CV {cv:.3f} > {max_cv}) to be one friction level"
    else:
        reason = "sliding plateau identified"
    identified = reason == "sliding plateau identified"
    return KcofEstimate(
        mu_k=level / STANDARD_GRAVITY_M_S2 if identified and level is not None else None,
        identified=identified,
        reason=reason,
        plateau_index=kept6,
        level_m_s2=level,
        level_cv=cv,
        n_detected=int(detected.size),
        n_after_outliers=int(kept5.size),
        n_after_isolated=int(kept6.size),
        params=params,
    )


# --------------------------------------------------------------------------------------------
# Masks


def dilate_mask(mask: np.ndarray, fs: float, dilation_s: float) -> np.ndarray:
    """Widen (dilation_s > 0) or narrow (< 0) every True run by |dilation_s| on each side."""
    if (
        isinstance(dilation_s, bool)
        or not isinstance(dilation_s, (int, float))
        or not (math.isfinite(dilation_s))
    ):
        raise ValueError(f"dilation_s must be a finite number of seconds, got {dilation_s!r}.")
    width = round(abs(dilation_s) * fs)
    if width == 0 or not mask.any():
        return mask
    if dilation_s < 0:
        return ndimage.binary_erosion(mask, iterations=width)
    return ndimage.binary_dilation(mask, iterations=width)


def threshold_mask(
    mag_m_s2: np.ndarray,
    mu_k: float,
    *,
    fs: float,
    threshold_factor: float = THRESHOLD_FACTOR,
    dilation_s: float = 0.0,
) -> np.ndarray:
    """Sliding where ``|a_bar| >= threshold_factor * mu_k * g`` (seed §3.7, Eq. 3-17), (n,) bool.

    ``mag_m_s2`` is the denoised horizontal magnitude in m/s^2, NaN where missing (never
    sliding). ``dilation_s`` widens each sliding run by that many seconds on both sides (rounded
    to samples); see the module notes for why the default is 0.
    """
    fs = sampling_rate_hz(fs)
    mag = _check_magnitude(mag_m_s2)
    mu_k = _mu_k(mu_k)
    factor = finite_number(threshold_factor, "threshold_factor", minimum=0.0, strict=False)
    if factor == 0:
        raise ValueError("threshold_factor must be > 0 (0 would call every sample sliding).")
    with np.errstate(invalid="ignore"):
        mask = mag >= factor * mu_k * STANDARD_GRAVITY_M_S2
    return dilate_mask(mask, fs, dilation_s)


@dataclass(frozen=True)
class EdgeEstimate:
    """KCOF from edge-bounded plateaus (seed §3.6.1) for one phone.

    ``mu_k`` is None when no plateau was identified (``reason`` says why); ``segments`` are the
    chosen plateaus as ``(start, stop, level_m_s2)`` with ``[start, stop)`` sample ranges;
    ``edge_index`` are all detected edges.
    """

    mu_k: float | None
    reason: str
    segments: list[tuple[int, int, float]]
    edge_index: np.ndarray

    def segment_mask(self, n: int) -> np.ndarray:
        """(n,) bool, True inside the chosen segments."""
        mask = np.zeros(n, dtype=bool)
        for start, stop, _ in self.segments:
            mask[start:stop] = True
        return mask

    def summary(self) -> dict:
        """JSON-ready provenance."""
        return {
            "mu_k": self.mu_k,
            "reason": self.reason,
            "n_edges": int(self.edge_index.size),
            "n_segments": len(self.segments),
        }


def edge_kcof(
    mag_m_s2: np.ndarray,
    fs: float,
    *,
    wavelet: str = "db1",
    threshold: float = 0.3,
    j1: int = EDGE_J1,
    th_a_m_s2: float = TH_A_M_S2,
    th_zero_m_s3: float = TH_ZERO_M_S3,
    level_tolerance: float = EDGE_LEVEL_TOLERANCE,
    min_plateau_s: float = MIN_PLATEAU_S,
) -> EdgeEstimate:
    """KCOF from the plateaus between multiscale-product edges of ``|a_bar|`` (module notes).

    ``wavelet``, ``threshold`` and ``j1`` go to ``pipeline.wavelets.wavelet_edges`` (seed Eq.
    3-21 with 'db1' and the 0.3 threshold; ``j1`` = 1 is the seed's f_1^2, the component whose
    KCOF matched best in its Fig. 3-6). ``mag_m_s2`` is (n,) m/s^2, NaN where missing.
    """
    fs = sampling_rate_hz(fs)
    mag = _check_magnitude(mag_m_s2)
    th_a = finite_number(th_a_m_s2, "th_a_m_s2", minimum=0.0, strict=False)
    th_zero = finite_number(th_zero_m_s3, "th_zero_m_s3", minimum=0.0, strict=False)
    tol = finite_number(level_tolerance, "level_tolerance", minimum=0.0, strict=False)
    min_plateau = finite_number(min_plateau_s, "min_plateau_s", minimum=0.0, strict=False)
    if np.isfinite(mag).sum() < 2:
        return EdgeEstimate(None, "fewer than 2 finite samples", [], np.zeros(0, dtype=np.intp))
    edges = np.flatnonzero(wavelet_edges(mag, fs, wavelet=wavelet, j1=j1, threshold=threshold))
    with np.errstate(invalid="ignore"):
        rate = np.abs(np.gradient(mag)) * fs
    candidates = []
    for start, stop in zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True):
        seg = mag[start:stop]
        if stop - start < 2 or not np.all(np.isfinite(seg)):
            continue
        level = float(np.median(seg))
        if level > th_a and float(np.nanmedian(rate[start:stop])) < th_zero:
            candidates.append((start, stop, level))
    if not candidates:
        return EdgeEstimate(None, "no flat segment above Th_a between two edges", [], edges)
    reference = max(level for _, _, level in candidates)
    chosen = [s for s in candidates if s[2] >= (1.0 - tol) * reference]
    weights = np.array([stop - start for start, stop, _ in chosen], dtype=float)
    need = max(2, math.ceil(min_plateau * fs - 1e-9))
    if weights.sum() < need:
        reason = f"edge-bounded plateaus span {int(weights.sum())} samples, fewer than {need}"
        return EdgeEstimate(None, reason, chosen, edges)
    levels = np.array([level for _, _, level in chosen])
    mu_k = float(np.average(levels, weights=weights)) / STANDARD_GRAVITY_M_S2
    return EdgeEstimate(mu_k, "edge-bounded plateau identified", chosen, edges)
