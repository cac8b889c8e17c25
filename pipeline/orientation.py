"""Phone orientation: leveling from gravity, compass azimuths, and the heading between two
records of the same motion (building-wide headings: :mod:`pipeline.headings`).

Frames (all right-handed, z up):

phone frame
    the accelerometer's own axes (CONTRACT §1), gravity included: a phone lying face up
    reads about +g on z (the specific force points up).
leveled frame
    the phone frame turned by the minimal rotation that takes the still phone's mean
    specific force onto +z (:func:`level_from_still`): x and y horizontal, no yaw added
    beyond what that rotation implies. A phone lying exactly face down is turned by
    180 deg about its own x axis (any horizontal axis would do; this one is fixed). Near
    face down the minimal rotation's yaw depends on the direction of the small residual
    tilt (no yaw-free choice is continuous over every tilt); the heading absorbs it.
building frame
    x_B, y_B horizontal, y_B being x_B turned 90 deg counterclockwise seen from above.
    A phone's **heading** psi is the angle from x_B to its leveled x, counterclockwise
    seen from above, in rad: a horizontal vector reads ``a_B = rot(psi) a_L``, and
    ``phone_to_building`` is ``rotz(psi) @ R_level``.

Compass: ``heading_deg`` (CONTRACT §1) is the azimuth A of the phone's x axis, clockwise
from north; ``axes_azimuth_deg`` (CONTRACT §2) the azimuth of the building's x axis. With
beta the angle of the leveled image of the phone's x axis in the leveled frame, the
heading the compass implies is ``psi = radians(axes_azimuth_deg - A) - beta``
(:func:`compass_heading_rad`).

Two records of one motion: floor mates measure the same floor motion, so one phone's
leveled horizontal record is the other's turned by their heading difference: a weighted
2-D Procrustes problem, ``d = atan2(sum w (p_x q_y - p_y q_x), sum w p . q)`` for the
reference q and the other p (:func:`relative_heading`), made robust to sliding samples by
reweighting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from pipeline.filters import butter_sos

__all__ = [
    "LeveledRecord",
    "Leveling",
    "RelativeHeading",
    "align_band_passed",
    "band_pass_horizontal",
    "clean_horizontal",
    "compass_heading_rad",
    "level",
    "level_from_still",
    "minimal_rotation",
    "phone_to_building",
    "relative_heading",
    "rotate_horizontal",
    "wrap_angle",
]

_EZ = np.array([0.0, 0.0, 1.0])
_FACE_DOWN = np.diag([1.0, -1.0, -1.0])
"""180 deg about the phone's x axis: the fixed choice for a phone lying exactly face down."""
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))
"""Median of the length of a 2-D Gaussian residual over its per-component sd."""
_HUBER_K = 1.345
_COMPASS_MIN_HORIZONTAL = 0.5
"""A phone's x axis must lie within 60 deg of the horizontal for its compass azimuth to
say anything about the leveled frame (cos 60 deg = 0.5)."""


def wrap_angle(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """``angle_rad`` wrapped into [-pi, pi)."""
    return (np.asarray(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def _rot2(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def rotate_horizontal(horizontal: np.ndarray, angle_rad: float) -> np.ndarray:
    """(n, 2) horizontal vectors turned counterclockwise by ``angle_rad``: leveled records
    into the building frame with ``angle_rad`` the phone's heading."""
    return np.asarray(horizontal, dtype=float) @ _rot2(angle_rad).T


# --------------------------------------------------------------------------- leveling


@dataclass(frozen=True, eq=False)
class Leveling:
    """A still phone's leveling.

    ``rotation`` (3, 3) takes phone-frame vectors to the leveled frame (``R @ a``);
    ``tilt_rad`` in [0, pi] is the angle between the phone's z axis and the vertical,
    ``tilt_sd_rad`` its standard deviation from the still samples' noise (white noise
    assumed: the mean's covariance is the samples' over n); ``gravity_m_s2`` the length
    of the still mean specific force.
    """

    rotation: np.ndarray
    tilt_rad: float
    tilt_sd_rad: float
    gravity_m_s2: float
    n_samples: int


def minimal_rotation(direction: np.ndarray) -> np.ndarray:
    """The (3, 3) rotation of least angle that takes ``direction`` onto +z (Rodrigues).

    ``R = I + sin(theta) K + (1 - cos(theta)) K^2`` with K the cross-product matrix of
    the unit axis ``u x z / |u x z|``, theta the angle between u and z. Exactly -z turns
    by pi about x (module docstring). ValueError for a zero or non-finite vector.
    """
    u = np.asarray(direction, dtype=float)
    norm = float(np.linalg.norm(u))
    if u.shape != (3,) or not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"direction must be a finite non-zero 3-vector, got {direction!r}")
    u = u / norm
    axis = np.cross(u, _EZ)
    s, c = float(np.linalg.norm(axis)), float(u[2])
    if s < 1e-15:
        return np.eye(3) if c > 0 else _FACE_DOWN.copy()
    kx, ky, kz = axis / s
    k = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def level_from_still(still_acc_m_s2: np.ndarray) -> Leveling:
    """Leveling of a phone from its still samples (n, 3), phone frame, m/s^2, gravity
    included: any tilt, a phone upright in a holder or face down included.

    The tilt's sd propagates the mean's covariance through ``tilt = atan2(h, m_z)``
    (h the horizontal length of the mean m): gradient ``(m_x m_z, m_y m_z, -h^2) /
    (h |m|^2)``; at zero tilt (h = 0) the Rayleigh scale ``sqrt((C_xx + C_yy) / 2) / |m|``.
    ValueError for fewer than 2 samples, non-finite values or a zero mean.
    """
    acc = np.asarray(still_acc_m_s2, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3 or acc.shape[0] < 2:
        raise ValueError(f"still samples must be (n >= 2, 3), got shape {acc.shape}")
    if not np.isfinite(acc).all():
        raise ValueError("still samples contain NaN or infinity")
    n = acc.shape[0]
    m = acc.mean(axis=0)
    r2 = float(m @ m)
    if r2 == 0.0:
        raise ValueError("the still samples' mean is zero: no gravity to level by")
    cov = np.cov(acc, rowvar=False) / n
    h = math.hypot(m[0], m[1])
    tilt = math.atan2(h, m[2])
    if h > 1e-12 * math.sqrt(r2):
        grad = np.array([m[0] * m[2], m[1] * m[2], -h * h]) / (h * r2)
        sd = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    else:
        sd = math.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0) / r2)
    rotation = minimal_rotation(m)
    rotation.setflags(write=False)
    return Leveling(rotation, tilt, sd, math.sqrt(r2), n)


@dataclass(frozen=True, eq=False)
class LeveledRecord:
    """A record in the leveled frame, gravity removed: ``horizontal_m_s2`` (n, 2) x, y;
    ``vertical_m_s2`` (n,) up, less the still phone's ``gravity_m_s2``."""

    horizontal_m_s2: np.ndarray
    vertical_m_s2: np.ndarray


def level(acc_m_s2: np.ndarray, leveling: Leveling) -> LeveledRecord:
    """Phone-frame samples (n, 3), m/s^2, gravity included, in the leveled frame.

    The still mean maps onto (0, 0, g) exactly, so no gravity leaks into the horizontal
    whatever the tilt. The input is not changed.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3:
        raise ValueError(f"samples must be (n, 3), got shape {acc.shape}")
    leveled = acc @ leveling.rotation.T
    return LeveledRecord(
        np.ascontiguousarray(leveled[:, :2]), leveled[:, 2] - leveling.gravity_m_s2
    )


def compass_heading_rad(
    heading_deg: float, leveling: Leveling, axes_azimuth_deg: float = 0.0
) -> float | None:
    """The heading (rad, building frame) a compass azimuth ``heading_deg`` of the phone's x
    axis implies, with the building's x axis at ``axes_azimuth_deg`` (0: east-north-up
    turned so x_B is north). None when the phone's x axis is within 30 deg of vertical:
    its azimuth then says nothing about the leveled frame."""
    image = leveling.rotation[:, 0]  # the phone's x axis in the leveled frame
    if math.hypot(image[0], image[1]) < _COMPASS_MIN_HORIZONTAL:
        return None
    beta = math.atan2(image[1], image[0])
    return float(wrap_angle(math.radians(axes_azimuth_deg - heading_deg) - beta))


def phone_to_building(leveling: Leveling, heading_rad: float) -> np.ndarray:
    """The (3, 3) rotation taking phone-frame vectors into the building frame (x_B, y_B,
    up): the leveling, then the heading about the vertical. In the ``"building-axes"``
    frame (``axes_azimuth_deg`` known) these are the building's axes."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return yaw @ leveling.rotation


# --------------------------------------------------------------------------- two records


@dataclass(frozen=True)
class RelativeHeading:
    """The heading of one record relative to another: ``angle_rad`` is the other's heading
    minus the reference's (the reference reads ``rot(angle) @ other``), ``sd_rad`` its
    standard deviation, ``coherence`` in [-1, 1] how well the aligned records agree,
    ``n_used`` the samples with weight left after reweighting. ``reason`` says why the
    angle is not to be used (None: use it, with its sd)."""

    angle_rad: float
    sd_rad: float
    coherence: float
    n_used: int
    reason: str | None = None

    @property
    def usable(self) -> bool:
        return self.reason is None


def band_pass_horizontal(x: np.ndarray, fs: float, band_hz: tuple[float, float]) -> np.ndarray:
    """``x`` (n, k) band-passed to ``band_hz`` (4th-order Butterworth, zero phase), the top
    edge kept below 0.45 ``fs``; ValueError when the band is empty.

    The ends are padded by their mirror image (even extension) over three periods of the
    low edge: scipy's default odd extension holds the noisy end sample as a level, whose
    transient doubles the spread of a heading from a minute of data.
    """
    low, high = band_hz
    high = min(high, 0.45 * fs)
    if not 0 < low < high:
        raise ValueError(f"band {band_hz} Hz is empty at fs = {fs} Hz")
    sos = butter_sos(4, (low, high), btype="bandpass", fs=fs)
    padlen = min(x.shape[0] - 1, round(3.0 * fs / low))
    return signal.sosfiltfilt(sos, x, axis=0, padtype="even", padlen=padlen)


def clean_horizontal(
    horizontal: np.ndarray, weights: np.ndarray | None, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """A float copy of an (n, 2) record and its weights (n,) (ones when None), both zeroed
    at non-finite samples; ValueError naming ``where`` for a bad shape or weight."""
    x = np.array(horizontal, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{where}: horizontal record must be (n, 2), got shape {x.shape}")
    w = np.ones(x.shape[0]) if weights is None else np.array(weights, dtype=float)
    if w.shape != (x.shape[0],):
        raise ValueError(f"{where}: weights must be ({x.shape[0]},), got shape {w.shape}")
    if np.any(w < 0) or not np.isfinite(w).all():
        raise ValueError(f"{where}: weights must be finite and >= 0")
    bad = ~np.isfinite(x).all(axis=1)
    x[bad] = 0.0
    w[bad] = 0.0
    return x, w


def _procrustes(q: np.ndarray, p: np.ndarray, w: np.ndarray) -> float:
    """argmax over d of sum w q . rot(d) p: atan2(sum w (p_x q_y - p_y q_x), sum w p . q)."""
    cross = np.sum(w * (p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]))
    dot = np.sum(w * (p[:, 0] * q[:, 0] + p[:, 1] * q[:, 1]))
    return math.atan2(cross, dot)


def _reweighted(
    q: np.ndarray, p: np.ndarray, w0: np.ndarray, robust_c: float
) -> tuple[float, np.ndarray, float | None]:
    """The robust angle, its final weights and Tukey's cutoff on the residual length
    (None where the residuals vanish): Huber from ``w0`` until it settles (a convex start
    that sliding samples cannot capture), then Tukey's biweight, which gives them none."""
    angle, w, cutoff = _procrustes(q, p, w0), w0, None
    for kind in ("huber", "tukey"):
        for _ in range(50):
            r = q - rotate_horizontal(p, angle)
            length = np.hypot(r[:, 0], r[:, 1])
            scale = float(np.median(length[w0 > 0])) / _RAYLEIGH_MEDIAN
            if scale <= 0.0:
                return float(wrap_angle(angle)), w, None
            if kind == "huber":
                robust = 1.0 / np.maximum(length / (_HUBER_K * scale), 1.0)
            else:
                cutoff = robust_c * scale
                u = length / cutoff
                robust = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
            if not np.any(w0 * robust > 0):
                break
            w = w0 * robust
            new = _procrustes(q, p, w)
            done = abs(float(wrap_angle(new - angle))) < 1e-12
            angle = new
            if done:
                break
    return float(wrap_angle(angle)), w, cutoff


def align_band_passed(
    reference: np.ndarray,
    other: np.ndarray,
    weights: np.ndarray,
    fs: float,
    *,
    robust_c: float = 4.685,
    block_s: float = 1.0,
    min_coherence: float = 0.5,
    band_text: str = "the band",
) -> RelativeHeading:
    """:func:`relative_heading` of records already band-passed and cleaned
    (:func:`clean_horizontal`), ``weights`` (n,) >= 0; ``band_text`` names the band in a
    reason.

    Iteratively reweighted (:func:`_reweighted`; Tukey at ``robust_c`` robust sds of the
    residual length), so a phone's sliding samples lose their weight. The sd is the
    M-estimator sandwich: the score ``z_k = w_k (v_k x r_k)`` (v the turned other, r the
    residual), summed over blocks of ``block_s`` since band-limited residuals are
    correlated within a block, over the curvature H (``sum w q . v`` less the fall of
    Tukey's weight with the residual); each block's squared score is divided by ``1 - H_b / H``
    (its leverage: the fitted angle absorbs part of the score of the blocks that shake
    most). For white residuals of sd sigma per component it is the Cramér-Rao bound
    ``sigma / sqrt(sum |v|^2)``; for records that share no motion the curvature is small
    and the sd large.
    """
    q, p, w0 = reference, other, weights
    n = q.shape[0]
    block = max(1, round(block_s * fs))
    n_weighted = int(np.count_nonzero(w0))
    if n_weighted < 2 * block or n < 2 * block:
        reason = f"{n_weighted} usable samples, fewer than two blocks of {block_s:g} s"
        return RelativeHeading(0.0, math.pi, 0.0, n_weighted, reason)
    angle, w, cutoff = _reweighted(q, p, w0, robust_c)
    v = rotate_horizontal(p, angle)
    r = q - v
    cross = v[:, 0] * r[:, 1] - v[:, 1] * r[:, 0]
    dot = np.sum(q * v, axis=1)
    power = float(np.sum(w * np.sum(q * q, axis=1))) * float(np.sum(w * np.sum(v * v, axis=1)))
    coherence = float(np.sum(w * dot)) / math.sqrt(power) if power > 0 else 0.0
    n_used = int(np.count_nonzero(w > 0))
    hessian = w * dot
    if cutoff is not None:  # Tukey's weight falls with the residual: d(w c)/d angle
        u2 = np.sum(r * r, axis=1) / cutoff**2
        hessian = hessian - np.where(u2 < 1.0, w0 * 4.0 * (1.0 - u2) * cross**2, 0.0) / cutoff**2
    curvature = float(np.sum(hessian))
    if curvature <= 0:
        reason = f"no common motion in {band_text}"
        return RelativeHeading(angle, math.pi, coherence, n_used, reason)
    starts = np.arange(0, n, block)
    score = np.add.reduceat(w * cross, starts)
    leverage = np.add.reduceat(hessian, starts) / curvature
    var = float(np.sum(score**2 / np.clip(1.0 - leverage, 0.01, None)))
    sd = min(math.sqrt(var) / curvature, math.pi)
    reason = None
    if coherence < min_coherence:
        reason = (
            f"records do not agree in {band_text} (coherence {coherence:.2f} < {min_coherence})"
        )
    return RelativeHeading(angle, sd, coherence, n_used, reason)


def relative_heading(
    reference_m_s2: np.ndarray,
    other_m_s2: np.ndarray,
    fs: float,
    *,
    weights: np.ndarray | None = None,
    band_hz: tuple[float, float] = (0.1, 10.0),
    robust_c: float = 4.685,
    block_s: float = 1.0,
    min_coherence: float = 0.5,
) -> RelativeHeading:
    """Heading of ``other_m_s2`` relative to ``reference_m_s2``: two leveled horizontal
    records (n, 2), m/s^2, of the same motion on one grid of ``fs`` Hz (floor mates,
    synchronised).

    Both are band-passed to ``band_hz`` (4th-order Butterworth, zero phase), where phones
    follow their floor; ``weights`` (n,) >= 0 (e.g. 0 where either phone slides or has a
    gap; non-finite samples get 0) multiply the robust weights of :func:`align_band_passed`.
    """
    q, wq = clean_horizontal(reference_m_s2, weights, "reference")
    p, wp = clean_horizontal(other_m_s2, weights, "other")
    if q.shape != p.shape:
        raise ValueError(f"records differ in shape: {q.shape} and {p.shape}")
    low, high = band_hz
    return align_band_passed(
        band_pass_horizontal(q, fs, band_hz),
        band_pass_horizontal(p, fs, band_hz),
        np.minimum(wq, wp),
        fs,
        robust_c=robust_c,
        block_s=block_s,
        min_coherence=min_coherence,
        band_text=f"{low:g}-{min(high, 0.45 * fs):g} Hz",
    )
