"""From a phone's uneven stamps to a uniform grid with a per-sample validity mask.

Phones do not sample at their nominal rate: stamps jitter, the sensor
freezes for fractions of a second and then delivers its buffered samples in
a compressed catch-up burst, and now and then a stamp repeats or steps
backwards (seed §5.2.2 after Akhavian and Behzadan 2016; seed Fig. 5-3;
CONTRACT §1). Two steps turn that into something the signal chain can use:

1. :func:`clean_stamps` decides, per input row, whether it is kept and at
   what time (bursts re-timed into their gap, glitched stamps repaired or
   dropped), and says what it did in ``notes`` for the provenance.
2. :func:`resample_uniform` interpolates the kept samples linearly onto
   ``t0_s + k / fs`` and marks a grid sample valid only where real samples
   bracket it closely; inside longer gaps the grid holds NaN, never an
   invented value.

:func:`grid_index` maps times back to grid indices, so a per-grid-sample
result (a slip mask) can be written back to every input row::

    cleaning = clean_stamps(rec.time_s, rec.metadata.nominal_rate_hz)
    uniform = resample_uniform(cleaning.time_s, rec.acc_m_s2[cleaning.kept], fs=200.0)
    row_to_grid = grid_index(uniform, cleaning.row_time_s)   # one per input row

Cost: both steps are vectorised numpy, O(n log n) at worst (``searchsorted``),
with Python loops only over detected bursts and glitches (a few per minute).
Memory is a handful of float arrays the size of the input and of the grid:
about 180 bytes per sample at peak, so 150 s at 200 Hz (30 000 samples) needs
~5 MB transiently per phone (a timing: docs/design-notes.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "StampCleaning",
    "UniformRecord",
    "clean_stamps",
    "grid_index",
    "resample_uniform",
]

BURST_STEP_FRACTION = 0.25
"""A step shorter than this fraction of the sample period is compressed (burst).

Jitter alone almost never gets there: the simulator's stamp and instant
jitter (0.5 ms and 0.2 ms s.d.) give a 200 Hz step a spread of about 0.15
periods, so 0.25 periods is five standard deviations below the mean step,
while catch-up bursts step 0.04 periods (0.2 ms) or less.
"""

BURST_MIN_ROWS = 3
"""A burst is the gap row plus at least two compressed rows.

Real catch-up bursts hold many rows (the simulator's shortest freeze, 50 ms,
releases 10 at 200 Hz). Two rows are not enough evidence: a backwards stamp
right after a repeated-stamp hole looks the same, and rule 2 of
:func:`clean_stamps` repairs that case better.
"""

GAP_PERIODS = 1.5
"""A step longer than this many sample periods is a gap (a freeze or lost samples)."""

TIME_TOLERANCE_S = 1e-6
"""Grid points this close to a sample (or to the span's ends) count as on it, s.

The contract writes stamps with 6 decimals (1 us) and an epoch float holds
about 0.24 us; 1 us is far below any sample period (at most 1e-3 periods is
used for very high grid rates).
"""

REPAIR_TOLERANCE_PERIODS = 0.5
"""How far from an exact fit (in periods) a re-timing may be and still count as consistent."""


# --------------------------------------------------------------------------
# Stamp cleaning
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class StampCleaning:
    """Which input rows to keep, at what time, and why.

    ``kept`` (k,) are indices into the input, increasing (file order);
    ``time_s`` (k,) their corrected times, strictly increasing, in the input's
    units (UNIX epoch seconds); ``retimed`` (k,) marks kept rows whose time
    was changed. ``row_time_s`` (n,) gives every input row a time, for
    mapping per-grid results back to rows: the corrected time for kept rows
    and, for a dropped row, the time of the last kept row before it (a
    dropped row was written right after that one). ``period_s`` is the
    sample period used, estimated from the stamps. ``notes`` say what was
    done, with counts, for the provenance.
    """

    kept: np.ndarray
    time_s: np.ndarray
    retimed: np.ndarray
    row_time_s: np.ndarray
    period_s: float
    n_bursts_retimed: int
    n_burst_rows_retimed: int
    n_bursts_kept: int
    n_repeated: int
    n_backwards: int
    n_glitches_retimed: int
    n_dropped: int
    notes: tuple[str, ...]

    @property
    def n_input(self) -> int:
        return int(self.row_time_s.size)


def _check_times(time_s: object, what: str) -> np.ndarray:
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"{what} must be a 1-D array of at least 2 times, got shape {t.shape}.")
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise ValueError(f"{what} must be finite; sample {bad} is {t[bad]}.")
    return t


def _estimate_period_s(t: np.ndarray) -> float:
    """Median positive step: the phone's actual sample period, robust to bursts and gaps."""
    steps = np.diff(t)
    positive = steps[steps > 0]
    if positive.size == 0:
        raise ValueError("time_s never advances; no sample period can be found.")
    return float(np.median(positive))


def clean_stamps(
    time_s: np.ndarray,
    nominal_rate_hz: float,
    *,
    retime_bursts: bool = True,
    burst_step_fraction: float = BURST_STEP_FRACTION,
    gap_periods: float = GAP_PERIODS,
) -> StampCleaning:
    """Decide, per input row, whether it is kept and at what time (seed §5.2.2).

    Parameters
    ----------
    time_s : (n,) stamps in file order, s (UNIX epoch seconds or relative).
    nominal_rate_hz : the phone's requested rate, Hz; only compared with the
        rate the stamps show (a note when they differ by more than 10 %).
    retime_bursts : re-time catch-up bursts (rule 1); False keeps them as
        stamped (for comparison).
    burst_step_fraction, gap_periods : thresholds in sample periods (see
        ``BURST_STEP_FRACTION``, ``GAP_PERIODS``).

    The sample period P is the median positive step: it equals 1 /
    ``nominal_rate_hz`` within the phone's rate error, and stays right for a
    phone that delivers at another rate than it was asked for. Stamps are
    then judged in file order against the running maximum R of the stamps
    before them (a row's "advance" is its stamp minus R):

    1. **Catch-up burst.** A row that advances by more than ``gap_periods``
       P (a gap), followed by rows that advance by less than
       ``burst_step_fraction`` P (compressed, repeated or even backwards),
       ``BURST_MIN_ROWS`` rows or more in all, is a burst: samples measured
       during a freeze and delivered late, in file order. They were measured
       just before the first row after them that advances normally (the
       "anchor", measured on time), so burst row r of N (r = 0..N-1) is
       re-timed to ``anchor - (N - r) P``. That is consistent when the
       re-timed first row still lies at least half a period after R (the
       gap has room for the burst); otherwise the burst is kept as stamped
       and a note says so. With no normal row after the burst (end of file,
       or another gap at once) the delivery time, the first burst stamp,
       stands in for the anchor, and the last burst row is put half a period
       before it (it was measured at most one period before delivery). The
       same rule puts back a stamp that jumped ahead of its successors.
    2. **Repeated or backwards stamp.** A row that still does not advance
       past R is a glitch. If the rows around it leave room for exactly the
       glitched rows (next kept stamp minus R within half a period of
       (c + 1) P for c glitched rows), the phone measured them but failed
       to advance their stamps (seed §5.2.2: "removing redundant ones" and
       filling in), so they are spread evenly in between. Otherwise they
       are dropped: a repeated stamp whose successor follows one period
       later is a row delivered twice, and the first copy, whose stamp was
       written with it, is the one kept.

    Returns a :class:`StampCleaning`; the input is not modified.
    """
    t = _check_times(time_s, "time_s")
    if not (math.isfinite(nominal_rate_hz) and nominal_rate_hz > 0):
        raise ValueError(f"nominal_rate_hz must be a positive rate in Hz, got {nominal_rate_hz}.")
    if not 0 < burst_step_fraction < 1:
        raise ValueError(f"burst_step_fraction must be in (0, 1), got {burst_step_fraction}.")
    if not gap_periods > 1:
        raise ValueError(f"gap_periods must be above 1, got {gap_periods}.")
    n = t.size
    period_s = _estimate_period_s(t)
    notes: list[str] = []
    nominal_period_s = 1.0 / nominal_rate_hz
    if abs(period_s / nominal_period_s - 1.0) > 0.1:
        notes.append(
            f"sample period {period_s * 1e3:.3f} ms differs from the nominal "
            f"{nominal_period_s * 1e3:.3f} ms ({1.0 / period_s:.1f} Hz vs {nominal_rate_hz} Hz)"
        )

    work = t.copy()
    retimed = np.zeros(n, dtype=bool)
    n_bursts_retimed = n_burst_rows_retimed = n_bursts_kept = 0
    if retime_bursts:
        n_bursts_retimed, n_burst_rows_retimed, n_bursts_kept = _retime_bursts(
            t, work, retimed, period_s, burst_step_fraction, gap_periods, notes
        )

    # Rule 2: rows that do not advance past every earlier row.
    prior_max = np.concatenate(([-np.inf], np.maximum.accumulate(work)[:-1]))
    advancing = work > prior_max
    n_repeated = int(np.count_nonzero(work == prior_max))
    n_backwards = int(np.count_nonzero(work < prior_max))
    n_glitches_retimed = 0
    keep = advancing.copy()
    if not advancing.all():
        kept_idx = np.flatnonzero(advancing)
        glitch_idx = np.flatnonzero(~advancing)
        # Each glitch lies between kept rows kept_idx[g - 1] and kept_idx[g].
        group = np.searchsorted(kept_idx, glitch_idx)
        for g in np.unique(group):
            rows = glitch_idx[group == g]
            if g >= kept_idx.size:
                continue  # glitches after the last kept row: nothing to bracket them
            before, after = work[kept_idx[g - 1]], work[kept_idx[g]]
            c = rows.size
            room = (after - before) / period_s
            if abs(room - (c + 1)) <= REPAIR_TOLERANCE_PERIODS:
                work[rows] = before + (after - before) * np.arange(1, c + 1) / (c + 1)
                keep[rows] = True
                retimed[rows] = True
                n_glitches_retimed += c
    n_dropped = int(n - np.count_nonzero(keep))
    if n_repeated or n_backwards:
        notes.append(
            f"{n_repeated} repeated and {n_backwards} backwards stamp(s): "
            f"{n_glitches_retimed} re-timed between their neighbours, {n_dropped} dropped"
        )

    kept = np.flatnonzero(keep)
    kept_time = work[kept]
    if not np.all(np.diff(kept_time) > 0):  # guaranteed by construction; cheap to confirm
        raise AssertionError("clean_stamps produced non-increasing times")
    # Dropped rows take the time of the last kept row before them (row 0 is always kept).
    last_kept = np.maximum.accumulate(np.where(keep, np.arange(n), 0))
    row_time = work[last_kept]
    for arr in (kept, kept_time, row_time):
        arr.setflags(write=False)
    kept_retimed = retimed[kept]
    kept_retimed.setflags(write=False)
    return StampCleaning(
        kept=kept,
        time_s=kept_time,
        retimed=kept_retimed,
        row_time_s=row_time,
        period_s=period_s,
        n_bursts_retimed=n_bursts_retimed,
        n_burst_rows_retimed=n_burst_rows_retimed,
        n_bursts_kept=n_bursts_kept,
        n_repeated=n_repeated,
        n_backwards=n_backwards,
        n_glitches_retimed=n_glitches_retimed,
        n_dropped=n_dropped,
        notes=tuple(notes),
    )


def _retime_bursts(
    t: np.ndarray,
    work: np.ndarray,
    retimed: np.ndarray,
    period_s: float,
    burst_step_fraction: float,
    gap_periods: float,
    notes: list[str],
) -> tuple[int, int, int]:
    """Rule 1 of :func:`clean_stamps`, in place on ``work``; returns the counts."""
    n = t.size
    running_max = np.maximum.accumulate(t)
    advance = np.empty(n)
    advance[0] = np.inf  # the first row starts nothing
    advance[1:] = t[1:] - running_max[:-1]
    compressed = advance < burst_step_fraction * period_s
    gap = advance > gap_periods * period_s
    gap[0] = False
    # A burst starts at a gap row followed by at least one compressed row.
    starts = np.flatnonzero(gap[:-1] & compressed[1:])
    if starts.size == 0:
        return 0, 0, 0
    # Where each run of compressed rows ends: the first non-compressed row after.
    not_compressed = np.flatnonzero(~compressed)
    n_bursts = n_rows = n_kept = 0
    kept_rows = 0
    for i in starts.tolist():
        k = np.searchsorted(not_compressed, i + 1)
        j = int(not_compressed[k]) if k < not_compressed.size else n  # first row after the burst
        size = j - i
        if size < BURST_MIN_ROWS:
            continue
        before = running_max[i - 1]
        if j < n and not gap[j]:
            last = t[j] - period_s  # the anchor row was measured on time
        else:
            last = t[i] - 0.5 * period_s  # delivered at t[i], measured up to P before
        new = last - period_s * np.arange(size - 1, -1, -1)
        if new[0] - before >= REPAIR_TOLERANCE_PERIODS * period_s:
            work[i:j] = new
            retimed[i:j] = True
            n_bursts += 1
            n_rows += size
        else:
            n_kept += 1
            kept_rows += size
    if n_bursts:
        notes.append(
            f"{n_bursts} catch-up burst(s) after a gap ({n_rows} rows) re-timed backwards "
            f"into the gap at the sample period {period_s * 1e3:.3f} ms"
        )
    if n_kept:
        notes.append(
            f"{n_kept} compressed run(s) after a gap ({kept_rows} rows) kept as stamped: "
            "the gap has no room for them at the sample period"
        )
    return n_bursts, n_rows, n_kept


# --------------------------------------------------------------------------
# Uniform resampling
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class UniformRecord:
    """Samples on the grid ``t0_s + k / fs``, k = 0..m-1, with a validity mask.

    ``acc_m_s2`` (m, c) holds NaN wherever ``valid`` (m,) is False: before or
    after the input, or inside a gap longer than the resampler allowed.
    Arrays are read-only.
    """

    t0_s: float
    fs: float
    acc_m_s2: np.ndarray
    valid: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.valid.size)

    @property
    def time_s(self) -> np.ndarray:
        """Grid times ``t0_s + k / fs``, s."""
        return self.t0_s + np.arange(self.n_samples) / self.fs

    @property
    def valid_fraction(self) -> float:
        return float(np.count_nonzero(self.valid)) / max(self.n_samples, 1)


def resample_uniform(
    time_s: np.ndarray,
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    t0_s: float | None = None,
    t_end_s: float | None = None,
    max_gap_periods: float = 2.0,
) -> UniformRecord:
    """Interpolate samples linearly onto ``t0_s + k / fs`` with a validity mask.

    Parameters
    ----------
    time_s : (n,) strictly increasing sample times, s (clean them first with
        :func:`clean_stamps`).
    acc_m_s2 : (n,) or (n, c) values at those times (m/s^2 for accelerations).
    fs : grid rate, Hz (normally the phone's nominal rate).
    t0_s, t_end_s : first and last grid time, s; default the first and last
        input time. The grid holds ``floor((t_end_s - t0_s) fs) + 1`` samples
        (``t_end_s`` is included when it falls on the grid within
        ``TIME_TOLERANCE_S``).
    max_gap_periods : a grid sample is valid only if it lies between two
        input samples no more than this many grid periods (1 / fs) apart, or
        on an input sample (within ``TIME_TOLERANCE_S``).

    Invalid grid samples (outside the input's span, inside a longer gap, or
    next to a non-finite input value) hold NaN.

    Linear interpolation of a band-limited signal errs by at most h^2 / 8
    times its largest second derivative for input spacing h, and its
    transfer at a fractional offset of half a sample is cos(pi f h): at
    200 Hz that is a 1.2 % loss at 10 Hz and 0.3 % at 5 Hz, below the
    phones' noise for building motion (0.1-10 Hz); content near the phones'
    anti-alias corner (0.4 x rate) is damped much more.
    """
    t = _check_times(time_s, "time_s")
    if not np.all(np.diff(t) > 0):
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise ValueError(
            f"time_s must be strictly increasing (sample {bad}: {t[bad]!r} after "
            f"{t[bad - 1]!r}); run clean_stamps first."
        )
    acc = np.asarray(acc_m_s2, dtype=float)
    one_d = acc.ndim == 1
    values = acc[:, np.newaxis] if one_d else acc
    if values.ndim != 2 or values.shape[0] != t.size:
        raise ValueError(
            f"acc_m_s2 must have shape ({t.size},) or ({t.size}, c) to match time_s, "
            f"got {acc.shape}."
        )
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive rate in Hz, got {fs}.")
    if not (math.isfinite(max_gap_periods) and max_gap_periods > 0):
        raise ValueError(f"max_gap_periods must be positive, got {max_gap_periods}.")
    t0 = float(t[0]) if t0_s is None else float(t0_s)
    t_end = float(t[-1]) if t_end_s is None else float(t_end_s)
    if not (math.isfinite(t0) and math.isfinite(t_end)) or t_end < t0:
        raise ValueError(f"need finite t0_s <= t_end_s, got t0_s={t0}, t_end_s={t_end}.")

    # Work in time relative to t0: epoch seconds (~1.8e9) keep only ~0.2 us
    # of resolution, and differences of nearby epoch values are exact enough.
    # Comparisons allow TIME_TOLERANCE_S so that rounding never moves a grid
    # point off a sample it sits on, or off the end of the span.
    tol = min(TIME_TOLERANCE_S, 1e-3 / fs)
    m = math.floor((t_end - t0 + tol) * fs) + 1
    grid = np.arange(m) / fs
    rel = t - t0
    left = np.clip(np.searchsorted(rel, grid, side="right") - 1, 0, t.size - 2)
    right = left + 1
    spacing = rel[right] - rel[left]
    inside = (grid >= rel[0] - tol) & (grid <= rel[-1] + tol)
    on_left = np.abs(grid - rel[left]) <= tol
    on_right = np.abs(grid - rel[right]) <= tol
    valid = inside & ((spacing <= max_gap_periods / fs + tol) | on_left | on_right)
    weight = np.clip((grid - rel[left]) / spacing, 0.0, 1.0)[:, np.newaxis]
    out = values[left] + weight * (values[right] - values[left])
    # On an input sample, take it exactly (its neighbour may be across a long gap).
    out[on_left] = values[left[on_left]]
    out[on_right & ~on_left] = values[right[on_right & ~on_left]]
    valid &= np.isfinite(out).all(axis=1)
    out[~valid] = np.nan
    if one_d:
        out = out[:, 0]
    out.setflags(write=False)
    valid.setflags(write=False)
    return UniformRecord(t0_s=t0, fs=float(fs), acc_m_s2=out, valid=valid)


def grid_index(uniform: UniformRecord, time_s: np.ndarray) -> np.ndarray:
    """Nearest grid index for each time (s), clipped to ``[0, m - 1]``; int64 array.

    Times before the grid map to 0 and after it to m - 1 (their nearest
    grid sample); check ``uniform.valid`` at the result to know whether that
    grid sample holds data.
    """
    t = np.asarray(time_s, dtype=float)
    if not np.all(np.isfinite(t)):
        raise ValueError("time_s must be finite to map it to grid indices.")
    index = np.rint((t - uniform.t0_s) * uniform.fs)
    return np.clip(index, 0, uniform.n_samples - 1).astype(np.int64)
