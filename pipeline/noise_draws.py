"""Displacements of the phones' noise alone, the yardstick of the band and of step 6a.

Each draw gives every measured floor white noise of the density its fused record has in
the pre-event stillness and integrates it as the estimate is integrated (step 5), so what
the noise alone would show is known: :mod:`pipeline.uncertainty` compares the estimate's
rise and lift with it, :func:`pipeline.height_filter.fit_for_floors` weighs the floors by it.
"""

from __future__ import annotations

import numpy as np

from pipeline import integrate

NOISE_DRAWS = 40
NOISE_DRAWS_FS_HZ = 20.0
"""The noise draws' rate: double integration leaves nothing of white noise above a few
hertz, so the draws are made at this rate, not the grid's (ten times cheaper at 200 Hz)."""


def noise_disp_draws(
    still_acc: np.ndarray,
    measured: np.ndarray,
    window: integrate.ShakingWindow,
    fs: float,
    corners: tuple[float, ...],
    seed: int,
) -> np.ndarray:
    """(draws, corners, samples, measured floors): displacements of the phones' noise alone.

    Each of ``NOISE_DRAWS`` draws gives every measured floor white noise of the
    density its fused record has in stillness (``still_acc`` (m, n_floors); the corner's own noise
    model, :func:`pipeline.displacement.highpass_corner`), over the window's length at
    ``NOISE_DRAWS_FS_HZ``, and integrates it with each of ``corners`` as the estimate
    is integrated. Seeded by ``seed`` (``drift.band_seed``).
    """
    cols = np.flatnonzero(measured)
    psd = integrate.low_band_noise_psd(still_acc[:, cols], fs)
    rate = min(fs, NOISE_DRAWS_FS_HZ)
    sigma = np.sqrt(psd * rate / 2.0)  # white noise of one-sided density psd at this rate
    rng = np.random.default_rng(seed)
    n = max(2, round(window.duration_s * rate))
    whole = integrate.ShakingWindow(0, n, rate)
    out = np.empty((NOISE_DRAWS, len(corners), n, cols.size))
    for b in range(NOISE_DRAWS):
        noise = rng.standard_normal((n, cols.size)) * sigma
        for c, f_c in enumerate(corners):
            out[b, c] = integrate.integrate_zupt(noise, rate, whole, highpass_hz=f_c).disp_m
    return out
