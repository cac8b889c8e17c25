"""Step 4: fuse the phones of each floor into one acceleration record (seed §5.2.5).

The seed's Kalman filter has one state per floor, the floor's acceleration,
with a random-walk model (Eq. 5-2/5-3: F = 1, process noise Q) observed by
every phone on that floor (Eq. 5-4..5-6: H a column of ones, R diagonal with
each phone's pre-event stationary variance). With R diagonal, the gain weighs
phones by the inverse of their noise mean square, which is the weighting of
seed Eq. 5-7 (:func:`noise_weights`).

All floors run in one filterpy ``KalmanFilter`` with a diagonal state (one
acceleration per floor; floors do not interact through F, Q or R, so this is
exactly the seed's per-floor filter, just batched). At each instant only the
phones whose sample is usable (sticking, not missing) are measurements: the
filter updates with them (as their per-floor inverse-variance mean, which is the
same update) and, where a floor has none, only predicts, so its variance grows
and says so.

A forward filter lags the signal (the seed notes the lag that a small Q
brings, §5.2.5); an offline assessment can do better, so the forward pass is
followed by filterpy's Rauch-Tung-Striebel smoother, which removes the lag
(zero phase) and gives each fused sample its posterior variance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

DEFAULT_PROCESS_NOISE_M2_S4 = 1e-3
"""Q per sample, (m/s^2)^2: the seed's parametric study (Fig. 5-7) picked 1e-3
for R of order 1e-3, i.e. Q comparable to or above R."""

UNKNOWN_INITIAL_VARIANCE_M2_S4 = 100.0
"""Initial state variance: effectively 'no idea' compared with any phone's noise."""


@dataclass(frozen=True)
class FusedFloors:
    """Fused acceleration per floor and what it rests on.

    ``acc_m_s2`` and ``var_m2_s4`` are (n_samples, n_floors); ``observed`` is
    (n_samples, n_floors) True where at least one phone measured that floor.
    """

    acc_m_s2: np.ndarray
    var_m2_s4: np.ndarray
    observed: np.ndarray
    process_noise_m2_s4: float


def noise_weights(noise_mean_square: np.ndarray) -> np.ndarray:
    """Weights W_i = (1/n_i) / sum(1/n_i) from noise mean squares (seed Eq. 5-7)."""
    ms = np.asarray(noise_mean_square, dtype=float)
    if ms.ndim != 1 or ms.size == 0 or np.any(~np.isfinite(ms)) or np.any(ms <= 0):
        raise ValueError(f"noise mean squares must be positive and finite, got {ms}")
    inverse = 1.0 / ms
    return inverse / inverse.sum()


def fuse_floors(
    acc_m_s2: np.ndarray,
    usable: np.ndarray,
    phone_floor: np.ndarray,
    noise_var_m2_s4: np.ndarray,
    n_floors: int,
    *,
    process_noise_m2_s4: float = DEFAULT_PROCESS_NOISE_M2_S4,
    smooth: bool = True,
) -> FusedFloors:
    """Kalman-fuse phones into floor accelerations (seed Eq. 5-2..5-6, then RTS).

    ``acc_m_s2`` (n_samples, n_phones): each phone's aligned, denoised
    horizontal acceleration on a common grid; ``usable`` (same shape, bool):
    False where a sample is not a measurement (sliding, missing, NaN);
    ``phone_floor`` (n_phones,) floor index of each phone; ``noise_var_m2_s4``
    (n_phones,) the pre-event stationary variance that fills R.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.ndim != 2:
        raise ValueError(f"acc_m_s2 must be (n_samples, n_phones), got shape {acc.shape}")
    n_samples, n_phones = acc.shape
    usable = np.asarray(usable, dtype=bool) & np.isfinite(acc)
    floors = np.asarray(phone_floor, dtype=int)
    noise_var = np.asarray(noise_var_m2_s4, dtype=float)
    if usable.shape != acc.shape or floors.shape != (n_phones,) or noise_var.shape != (n_phones,):
        raise ValueError("usable, phone_floor and noise_var_m2_s4 must match acc_m_s2's phones")
    if np.any((floors < 0) | (floors >= n_floors)):
        raise ValueError(f"phone floors {floors} outside 0..{n_floors - 1}")
    if np.any(~np.isfinite(noise_var)) or np.any(noise_var <= 0):
        raise ValueError(f"noise variances must be positive and finite, got {noise_var}")
    if process_noise_m2_s4 <= 0:
        raise ValueError(f"process noise must be positive, got {process_noise_m2_s4}")

    kf = KalmanFilter(dim_x=n_floors, dim_z=n_phones)
    kf.F = np.eye(n_floors)  # random walk: the state carries over (Eq. 5-2)
    kf.Q = np.eye(n_floors) * process_noise_m2_s4  # process noise (Eq. 5-3)
    kf.P = np.eye(n_floors) * UNKNOWN_INITIAL_VARIANCE_M2_S4  # state covariance
    kf.x = np.zeros((n_floors, 1))
    # Each phone sees its own floor (Eq. 5-4) with its own variance in a diagonal R. Such
    # measurements of one floor update the filter exactly as their inverse-variance mean
    # does, with variance 1 / sum(1 / r) (a sufficient statistic): one measurement per floor
    # observed at that instant instead of one per phone, the same posterior, a smaller S.
    on_floor = np.zeros((n_phones, n_floors))
    on_floor[np.arange(n_phones), floors] = 1.0
    weight = np.where(usable, 1.0 / noise_var, 0.0)
    precision = weight @ on_floor  # (n_samples, n_floors): sum of 1/r of usable phones
    weighted = (weight * np.where(usable, acc, 0.0)) @ on_floor
    eye = np.eye(n_floors)

    xs = np.empty((n_samples, n_floors, 1))
    ps = np.empty((n_samples, n_floors, n_floors))
    for k in range(n_samples):
        kf.predict()
        seen = np.flatnonzero(precision[k])
        if seen.size:
            z = weighted[k, seen] / precision[k, seen]
            kf.update(z[:, None], R=np.diag(1.0 / precision[k, seen]), H=eye[seen])
        xs[k] = kf.x
        ps[k] = kf.P
    if smooth:
        xs, ps, _, _ = kf.rts_smoother(xs, ps)
    observed = np.zeros((n_samples, n_floors), dtype=bool)
    for f in range(n_floors):
        on_floor = floors == f
        if on_floor.any():
            observed[:, f] = usable[:, on_floor].any(axis=1)
    return FusedFloors(
        acc_m_s2=xs[:, :, 0].copy(),
        var_m2_s4=np.diagonal(ps, axis1=1, axis2=2).copy(),
        observed=observed,
        process_noise_m2_s4=process_noise_m2_s4,
    )
