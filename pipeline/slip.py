"""Step 3 of the assessment chain: find where a phone slid on its surface (seed §3.4-3.7, §5.2.3).

A phone lying loose on a desk moves with the desk until the desk's acceleration exceeds what
friction can transmit; it then slides, and while it slides the friction force, hence the phone's
own horizontal acceleration, sits on a plateau ``A_s = mu_k g`` (seed Eq. 3-15..3-17). A sliding
phone's record no longer describes its floor, so the chain masks those samples. This module turns
one phone's uniformly sampled record into a per-sample slip mask, by one of several registered
methods (:data:`SLIP_METHODS`), through one entry point, :func:`detect_slip`. The seed's KCOF
identification, edge method and threshold mask, which the built-in methods run, are in
:mod:`pipeline.kcof`.

Horizontal acceleration (seed Eq. 3-16, §3.6.3 steps 1-2)
---------------------------------------------------------
Contract recordings lie flat with x along the building axis, so gravity sits (mostly) on z and
the friction plateau is a plateau of the HORIZONTAL magnitude ``sqrt(a_x^2 + a_y^2)``. Each of x
and y loses its pre-event mean (:func:`horizontal_acceleration`): that removes the sensor bias and
the small share of gravity that a slightly tilted phone shows on x and y, both constant over a
recording. z is not used. A scale-factor error (about 1-2 %, seed Eq. 3-11) passes straight into
the KCOF estimate; it is left in, as the seed leaves it. Each axis is then denoised (MODWPT,
``pipeline.denoise.denoise_modwpt``, unless another ``denoise`` is injected) and ``|a_bar|`` is
the magnitude of the denoised pair (:func:`denoised_magnitude`).

Missing samples
---------------
NaN (gaps left by gap-aware resampling) is allowed anywhere. A sample whose x or y is NaN cannot
be judged: it is never sliding in the mask and never a plateau point. For the denoiser the gaps
are filled linearly (constant beyond the ends); the filled values are used for nothing else.

Methods
-------
``SLIP_METHODS`` maps a name to a function ``(data: SlipInput, **params) -> SlipResult``;
:func:`register_slip_method` adds one (the learned classifiers of seed Ch. 4 do). Built in:
``"kcof"`` (identify the KCOF, then threshold), ``"threshold"`` (threshold with a given ``mu_k``)
and ``"edges"``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.arrays import fill_gaps
from pipeline.checks import sampling_rate_hz
from pipeline.denoise import denoise_modwpt
from pipeline.kcof import (
    MASK_DILATION_S,
    THRESHOLD_FACTOR,
    KcofEstimate,
    edge_kcof,
    estimate_kcof,
    threshold_mask,
)

__all__ = [
    "DEFAULT_PRE_EVENT_S",
    "LEARNED_METHODS",
    "SLIP_BATCH_METHODS",
    "SLIP_METHODS",
    "SlipInput",
    "SlipResult",
    "denoised_magnitude",
    "detect_slip",
    "detect_slip_batch",
    "horizontal_acceleration",
    "identify_kcof",
    "register_slip_method",
    "slip_input",
    "slip_method",
]

DEFAULT_PRE_EVENT_S = 10.0
"""Default pre-event window: the first 10 s, which contract §1 guarantees to be still."""

Denoiser = Callable[..., np.ndarray]
"""``denoise(x, fs=fs) -> y``: (n,) m/s^2 in, (n,) m/s^2 out, finite input."""


# --------------------------------------------------------------------------------------------
# Step 1-2: horizontal acceleration and its denoised magnitude


def horizontal_acceleration(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    pre_event: slice | tuple[float, ...] | np.ndarray | None = None,
) -> np.ndarray:
    """Horizontal phone acceleration with bias and gravity leakage removed, (n, 2) m/s^2.

    Parameters
    ----------
    acc_m_s2 : (n, 3) phone-frame acceleration (x, y, z) in m/s^2, gravity included, evenly
        sampled; (n, 2) x, y is accepted too. NaN marks missing samples and stays NaN.
    fs : sampling rate, Hz.
    pre_event : the still window before the shaking, as a ``slice`` of rows, or the pre-event
        means themselves (x, y or x, y, z in m/s^2; z is ignored). None: the first
        ``DEFAULT_PRE_EVENT_S`` seconds (all rows of a shorter record, which the contract's
        20 s minimum rules out for real uploads).

    Each of x and y loses its pre-event mean (NaN-aware); see the module notes (seed Eq. 3-16).
    """
    fs = sampling_rate_hz(fs)
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.ndim != 2 or acc.shape[1] not in (2, 3):
        raise ValueError(f"acc_m_s2 must have shape (n, 3) or (n, 2), got {acc.shape}.")
    if np.any(np.isinf(acc)):
        raise ValueError("acc_m_s2 contains infinite values; only NaN marks a missing sample.")
    xy = acc[:, :2]
    if pre_event is None:
        pre_event = slice(0, round(DEFAULT_PRE_EVENT_S * fs))
    if isinstance(pre_event, slice):
        window = xy[pre_event]
        finite = np.isfinite(window).all(axis=1)
        if not finite.any():
            raise ValueError(
                f"the pre-event window {pre_event} holds no finite sample of x and y "
                f"({window.shape[0]} rows); give its means instead."
            )
        means = window[finite].mean(axis=0)
    else:
        means = np.asarray(pre_event, dtype=float).reshape(-1)
        if means.size not in (2, 3) or not np.all(np.isfinite(means)):
            raise ValueError(
                f"pre_event must be a slice or 2-3 finite means (x, y[, z]) in m/s^2, "
                f"got {pre_event!r}."
            )
        means = means[:2]
    return xy - means


def denoised_magnitude(
    horizontal_m_s2: np.ndarray, fs: float, *, denoise: Denoiser | None = None
) -> np.ndarray:
    """``|a_bar|``: magnitude of the denoised horizontal acceleration, (n,) m/s^2 (seed step 2).

    ``horizontal_m_s2`` is (n, 2) (or (n,) for the seed's one-dimensional case), bias removed.
    Each axis is denoised on its own (``denoise(x, fs=fs)``, default
    ``pipeline.denoise.denoise_modwpt``) before the magnitude is taken, so noise is removed
    while it is still zero-mean. NaN rows (either axis) are NaN in the result.
    """
    fs = sampling_rate_hz(fs)
    h = np.asarray(horizontal_m_s2, dtype=float)
    if h.ndim == 1:
        h = h[:, np.newaxis]
    if h.ndim != 2 or h.shape[1] not in (1, 2):
        raise ValueError(f"horizontal_m_s2 must have shape (n, 2) or (n,), got {h.shape}.")
    if np.any(np.isinf(h)):
        raise ValueError("horizontal_m_s2 contains infinite values; only NaN marks a gap.")
    bad = ~np.isfinite(h).all(axis=1)
    mag = np.full(h.shape[0], np.nan)
    if bad.all():
        return mag
    denoise = denoise_modwpt if denoise is None else denoise
    columns = []
    for k in range(h.shape[1]):
        x = h[:, k].copy()
        x[bad] = np.nan
        y = np.asarray(denoise(fill_gaps(x), fs=fs), dtype=float)
        if y.shape != x.shape:
            raise ValueError(f"the denoiser returned shape {y.shape} for an input of {x.shape}.")
        columns.append(y)
    mag[:] = np.sqrt(np.sum(np.square(columns), axis=0))
    mag[bad] = np.nan
    return mag


def identify_kcof(
    horizontal_m_s2: np.ndarray, fs: float, *, denoise: Denoiser | None = None, **params: float
) -> KcofEstimate:
    """Seed §3.6.3 steps 2-7 on a bias-free horizontal record ((n, 2) or (n,), m/s^2).

    Denoises with ``denoise`` (default MODWPT), then :func:`estimate_kcof` with ``params``.
    """
    return estimate_kcof(denoised_magnitude(horizontal_m_s2, fs, denoise=denoise), fs, **params)


# --------------------------------------------------------------------------------------------
# Entry point and method registry


@dataclass(frozen=True)
class SlipInput:
    """What every slip method receives for one phone.

    ``horizontal_m_s2`` (n, 2): x, y with the pre-event means removed, NaN where missing;
    ``magnitude_m_s2`` (n,): the denoised magnitude ``|a_bar|``, NaN where missing;
    ``valid`` (n,): True where x and y are both finite; ``fs`` in Hz.
    """

    horizontal_m_s2: np.ndarray
    magnitude_m_s2: np.ndarray
    valid: np.ndarray
    fs: float


@dataclass(frozen=True)
class SlipResult:
    """A phone's slip mask and how it was found.

    ``mask`` (n,) bool: True where the phone slid on its surface (never at a missing sample);
    ``mu_k_estimate``: the KCOF the method found or used, None when it identified no sliding;
    ``method``: the registered name; ``notes``: JSON-ready provenance (parameters, counts,
    reasons); ``kcof``: the full KCOF identification, for the methods that run one.
    """

    mask: np.ndarray
    mu_k_estimate: float | None
    method: str
    notes: dict
    kcof: KcofEstimate | None = None


SlipMethod = Callable[..., SlipResult]

SLIP_METHODS: dict[str, SlipMethod] = {}
"""Registered slip-detection methods by name (see :func:`register_slip_method`)."""

SLIP_BATCH_METHODS: dict[str, Callable[..., list[SlipResult]]] = {}
"""Optional batch forms ``fn(inputs: list[SlipInput], **params) -> list[SlipResult]`` of
registered methods, for methods that are faster on many phones at once."""

LEARNED_METHODS: dict[str, str] = {
    "lstm": "pipeline.sliplearn.lstm",
    "svm": "pipeline.sliplearn.classical",
    "mlp": "pipeline.sliplearn.classical",
}
"""The learned classifiers of seed Ch. 4, by the module that registers them. They are
imported on first use: torch takes a second or two to import."""


def slip_method(name: str) -> SlipMethod:
    """The registered method ``name``, importing a learned one on first use."""
    if name not in SLIP_METHODS and name in LEARNED_METHODS:
        importlib.import_module(LEARNED_METHODS[name])
    if name not in SLIP_METHODS:
        known = sorted(set(SLIP_METHODS) | set(LEARNED_METHODS))
        raise ValueError(f"unknown slip method {name!r}; known: {known}.")
    return SLIP_METHODS[name]


def register_slip_method(
    name: str, *, batch: Callable[..., list[SlipResult]] | None = None
) -> Callable[[SlipMethod], SlipMethod]:
    """Decorator: register ``fn(data: SlipInput, **params) -> SlipResult`` under ``name``,
    with an optional batch form (:data:`SLIP_BATCH_METHODS`)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a slip method needs a non-empty name, got {name!r}.")

    def decorator(fn: SlipMethod) -> SlipMethod:
        if name in SLIP_METHODS:
            raise ValueError(f"a slip method named {name!r} is already registered.")
        SLIP_METHODS[name] = fn
        if batch is not None:
            SLIP_BATCH_METHODS[name] = batch
        return fn

    return decorator


@register_slip_method("threshold")
def _threshold_method(
    data: SlipInput,
    *,
    mu_k: float | None = None,
    threshold_factor: float = THRESHOLD_FACTOR,
    dilation_s: float = MASK_DILATION_S,
) -> SlipResult:
    if mu_k is None:
        raise ValueError("the 'threshold' slip method needs mu_k= (the phone's KCOF).")
    mask = threshold_mask(
        data.magnitude_m_s2,
        mu_k,
        fs=data.fs,
        threshold_factor=threshold_factor,
        dilation_s=dilation_s,
    )
    notes = {"mu_k": float(mu_k), "threshold_factor": threshold_factor, "dilation_s": dilation_s}
    return SlipResult(mask, float(mu_k), "threshold", notes)


@register_slip_method("kcof")
def _kcof_method(
    data: SlipInput,
    *,
    threshold_factor: float = THRESHOLD_FACTOR,
    dilation_s: float = MASK_DILATION_S,
    **kcof_params: float,
) -> SlipResult:
    kcof = estimate_kcof(data.magnitude_m_s2, data.fs, **kcof_params)
    notes = {"kcof": kcof.summary(), "threshold_factor": threshold_factor, "dilation_s": dilation_s}
    if kcof.mu_k is None:
        return SlipResult(np.zeros(data.valid.size, dtype=bool), None, "kcof", notes, kcof)
    mask = threshold_mask(
        data.magnitude_m_s2,
        kcof.mu_k,
        fs=data.fs,
        threshold_factor=threshold_factor,
        dilation_s=dilation_s,
    )
    return SlipResult(mask, kcof.mu_k, "kcof", notes, kcof)


@register_slip_method("edges")
def _edges_method(
    data: SlipInput,
    *,
    mask_from: str = "threshold",
    threshold_factor: float = THRESHOLD_FACTOR,
    dilation_s: float = MASK_DILATION_S,
    **edge_params: object,
) -> SlipResult:
    if mask_from not in ("threshold", "segments"):
        raise ValueError(f"mask_from must be 'threshold' or 'segments', got {mask_from!r}.")
    est = edge_kcof(data.magnitude_m_s2, data.fs, **edge_params)
    notes = {"edges": est.summary(), "mask_from": mask_from, **edge_params}
    n = data.valid.size
    if est.mu_k is None:
        mask = np.zeros(n, dtype=bool)
    elif mask_from == "segments":
        mask = est.segment_mask(n)
    else:
        mask = threshold_mask(
            data.magnitude_m_s2,
            est.mu_k,
            fs=data.fs,
            threshold_factor=threshold_factor,
            dilation_s=dilation_s,
        )
        notes |= {"threshold_factor": threshold_factor, "dilation_s": dilation_s}
    return SlipResult(mask, est.mu_k, "edges", notes)


def detect_slip(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    method: str = "kcof",
    pre_event: slice | tuple[float, ...] | np.ndarray | None = None,
    denoise: Denoiser | None = None,
    **params: object,
) -> SlipResult:
    """Per-sample slip mask of one phone (seed §3.6-3.7, §5.2.3).

    Parameters
    ----------
    acc_m_s2 : (n, 3) phone acceleration in m/s^2 (x along the building axis, z up, gravity
        included), evenly sampled at ``fs``; (n, 2) x, y also accepted. NaN marks missing
        samples: they are never sliding (the mask is False there) and never plateau points.
    fs : sampling rate, Hz.
    method : a name in :data:`SLIP_METHODS`: ``"kcof"`` (identify the KCOF, then threshold;
        default), ``"threshold"`` (needs ``mu_k=``) or ``"edges"``.
    pre_event : the pre-event still window (slice) or its means; see
        :func:`horizontal_acceleration`.
    denoise : per-axis denoiser ``denoise(x, fs=fs)``; default ``denoise_modwpt``.
    params : passed to the method (e.g. ``mu_k``, ``threshold_factor``, ``dilation_s``,
        ``th_zero_m_s3``).

    Returns
    -------
    SlipResult with an (n,) mask; ``mu_k_estimate`` None when no sliding was identified, in
    which case the mask is all False.
    """
    slip_method(method)  # an unknown name fails before any work
    data = slip_input(acc_m_s2, fs, pre_event=pre_event, denoise=denoise)
    return detect_slip_batch([data], method=method, **params)[0]


def slip_input(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    pre_event: slice | tuple[float, ...] | np.ndarray | None = None,
    denoise: Denoiser | None = None,
) -> SlipInput:
    """What a slip method receives for one phone (arguments as :func:`detect_slip`)."""
    fs = sampling_rate_hz(fs)
    horizontal = horizontal_acceleration(acc_m_s2, fs, pre_event=pre_event)
    valid = np.isfinite(horizontal).all(axis=1)
    magnitude = (
        denoised_magnitude(horizontal, fs, denoise=denoise)
        if valid.any()
        else np.full(valid.size, np.nan)
    )
    return SlipInput(horizontal_m_s2=horizontal, magnitude_m_s2=magnitude, valid=valid, fs=fs)


def detect_slip_batch(
    inputs: list[SlipInput], *, method: str = "kcof", **params: object
) -> list[SlipResult]:
    """:func:`detect_slip` for several prepared phones (:func:`slip_input`) at once.

    A method registered with a batch form (:data:`SLIP_BATCH_METHODS`: the LSTM runs all
    phones' windows as one batch) gets them together; others run phone by phone. A phone with
    no finite sample gets an all-False mask without running the method.
    """
    method_fn = slip_method(method)
    judged = [d for d in inputs if d.valid.any()]
    if method in SLIP_BATCH_METHODS:
        raw = SLIP_BATCH_METHODS[method](judged, **params) if judged else []
    else:
        raw = [method_fn(d, **params) for d in judged]
    results = iter(raw)
    out = []
    for data in inputs:
        n = data.valid.size
        if not data.valid.any():
            notes = {"reason": "no finite sample: nothing to judge", "n_missing": n}
            out.append(SlipResult(np.zeros(n, dtype=bool), None, method, notes))
            continue
        result = next(results)
        mask = np.asarray(result.mask, dtype=bool)
        if mask.shape != (n,):
            raise ValueError(
                f"slip method {method!r} returned a mask of shape {mask.shape}, not {n}."
            )
        mask = mask & data.valid
        notes = {
            **result.notes,
            "method": method,
            "n_samples": n,
            "n_missing": int(n - data.valid.sum()),
            "slip_fraction": float(mask.mean()) if n else 0.0,
        }
        out.append(SlipResult(mask, result.mu_k_estimate, method, notes, result.kcof))
    return out
