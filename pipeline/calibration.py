"""Six-position calibration of a phone accelerometer: scale, cross-axis and bias (seed §3.3.1).

A MEMS accelerometer reads, per axis and after averaging out its noise (seed Eq. 3-1..3-3),

    A(ã) = (I + S) f + B

with ``f`` the specific force on the phone (m/s^2), ``S`` the 3x3 matrix of scale factors
(diagonal) and cross-axis factors (off-diagonal), and ``B`` the bias (m/s^2). The static
multi-position method (El-Diasty and Pagiatakis 2008, as the seed uses it) lays the phone still
in six known orientations, each axis once up and once down, where ``f`` is known: g along one
axis. Every recording is averaged (seed Eq. 3-3), and the six averages give ``W = E C`` (seed
Eq. 3-6..3-9) with ``E = [S | B]`` (3x4), solved by weighted least squares (seed Eq. 3-10)::

    E = (W P C^T) (C P C^T)^-1

Orientation names and signs
---------------------------
The keys are ``x_up, x_down, y_up, y_down, z_up, z_down``. "``z_up``" means the phone's z axis
points up, away from the ground; an accelerometer at rest reads the specific force, which points
up, so that axis reads ``+g``: a phone lying flat face-up is ``z_up`` and reads about +9.81 m/s^2
on z (CONTRACT §1, Android's convention). ``*_down`` reads ``-g`` on its axis.

The seed writes the opposite sign: its Eq. 3-4 gives the "Xu" position the true value ``-g``,
the *gravitational acceleration* along an axis pointing up, not the specific force the sensor
senses, and Eq. 3-7/3-9 carry that sign into ``W`` (``A(ã^Xu)_x + g``) and ``C`` (``-g`` in the
Xu column). The method only needs each column of ``C`` to hold the value the sensor is supposed
to read in that position, with ``W = A - C[:3]`` to match. Here, in key order::

    C = [[+g, -g,  0,  0,  0,  0],
         [ 0,  0, +g, -g,  0,  0],
         [ 0,  0,  0,  0, +g, -g],
         [ 1,  1,  1,  1,  1,  1]]

i.e. the seed's ``C`` with its first three rows negated; the seed's "Xu" column is the position
whose x axis reads ``-g``, which is ``x_down`` here. ``E`` (and every ``S_ij``, ``B_i``) means
the same under both conventions; only the labels of the positions differ. A recording whose mean
does not point along its key's expected reading is refused (a swapped up/down label shows up as
a mean 180 degrees off).

Weights (``P``, seed Eq. 3-10)
------------------------------
``P = sigma0^2 Sigma^-1`` with ``Sigma`` diagonal over the six positions. Precisely: for
position k and axis i, with ``n_k`` samples and unbiased sample variance ``s2[k, i]`` (ddof=1),
the variance of the average is ``var_mean[k, i] = s2[k, i] / n_k`` (noise taken as white, so the
mean of n samples has 1/n of their variance). Then, by ``weighting``:

``"position"`` (default, the seed's single ``P``)
    ``Sigma_kk = mean_i var_mean[k, i]``, the variance of position k's average taken over its
    three axes; one ``P`` serves all three rows of ``E``, exactly as Eq. 3-10 is written.
``"axis"``
    Row i of ``E`` (axis i) gets its own ``Sigma_kk = var_mean[k, i]``: the Gauss-Markov
    optimum when the axes differ in noise (row i only ever sees axis i's averages).
``"equal"``
    ``P = I``: ordinary least squares, ``S_ij = (w_i(j_up) - w_i(j_down)) / (2 g)`` and ``B_i``
    the mean of row i of ``W``.

``sigma0^2`` (the a-priori variance factor, 1 in the seed) scales ``P`` and cancels in Eq. 3-10,
so it is not a parameter. When a recording's sample std is below ``NOISE_FREE_STD_M_S2`` on some
axis (noise-free input, or noise below the quantisation step) the weights are undefined and
``"equal"`` is used; the result's ``weighting`` records what was used.

Applying (seed Eq. 3-12)
------------------------
:meth:`Calibration.apply` corrects per axis, ``â_i = (ã_i - B_i) / (1 + S_ii)`` (seed Eq.
3-12, which ignores the cross-axis terms as the seed's Eq. 3-2 does for MEMS), or, with
``full_matrix=True``, inverts the whole model, ``â = (I + S)^-1 (ã - B)``. Calibration removes
a constant and divides by ``1 + S_ii``, so it leaves the noise almost untouched: a stationary
record's standard deviation only shrinks by the factor ``1 + S_ii`` (about 1-2 %; seed Table
3-1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.units import STANDARD_GRAVITY_M_S2

__all__ = [
    "CALIBRATION_FORMAT",
    "POSITIONS",
    "WEIGHTINGS",
    "Calibration",
    "expected_readings_m_s2",
    "six_position_calibration",
]

POSITIONS = ("x_up", "x_down", "y_up", "y_down", "z_up", "z_down")
"""The six orientations, in the column order of ``W`` and ``C`` (seed Eq. 3-7, 3-9)."""

WEIGHTINGS = ("position", "axis", "equal")
"""How ``Sigma`` (hence ``P``) of seed Eq. 3-10 is formed; see the module docstring."""

CALIBRATION_FORMAT = "quaketag-calibration"
"""The ``format`` key of a calibration JSON document (version 1)."""

STATIONARY_STD_FLOOR_M_S2 = 0.01
"""Std allowance (m/s^2, about 1 mg) on top of the noise ratio test, so that near-constant
(quantised or noise-free) records are not refused for a ratio of two tiny numbers."""

NOISE_FREE_STD_M_S2 = 1e-9
"""A sample std below this (m/s^2) counts as noise-free: no weights can be formed from it
(float round-off leaves ~1e-15 m/s^2 on a constant record rather than an exact zero)."""

_AXES = "xyz"


def expected_readings_m_s2() -> np.ndarray:
    """(6, 3) reading of an ideal accelerometer at rest in each of :data:`POSITIONS`, m/s^2.

    Row k is +g (``*_up``) or -g (``*_down``) on its axis: the rows of ``C[:3]`` transposed.
    """
    g = STANDARD_GRAVITY_M_S2
    out = np.zeros((6, 3))
    for k in range(6):
        out[k, k // 2] = g if k % 2 == 0 else -g
    return out


def _design_matrix() -> np.ndarray:
    """``C`` (4, 6) of seed Eq. 3-9 in this module's sign convention (module docstring)."""
    return np.vstack([expected_readings_m_s2().T, np.ones((1, 6))])


# --------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------


def _matrix(value: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numbers of shape {shape}, got {value!r}.") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite numbers of shape {shape}, got {value!r}.")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Calibration:
    """A phone accelerometer's deterministic errors, ``E = [S | B]`` (seed Eq. 3-8).

    ``E`` (3, 4): columns 0-2 are ``S`` (dimensionless; ``S[i, j]`` is axis i's response to
    force along axis j, the diagonal the scale-factor errors), column 3 is ``B`` in m/s^2. The
    phone reads ``(I + S) f + B`` for a true specific force ``f``.

    The remaining fields are the fit's provenance and are None for a calibration built by hand
    (e.g. from seed Eq. 3-11): ``std_error`` (3, 4), the standard error of each entry of ``E``
    propagated from the averages' sample variances (same units as ``E``); ``residual_m_s2``
    (3, 6), ``W - E C`` per position in :data:`POSITIONS` order (large values mean the phone was
    not lying square, or moved); ``n_samples`` (6,), samples averaged per position;
    ``weighting``, the one of :data:`WEIGHTINGS` actually used. Arrays are read-only; instances
    compare by identity (compare ``E`` with numpy).
    """

    E: np.ndarray
    std_error: np.ndarray | None = None
    residual_m_s2: np.ndarray | None = None
    n_samples: tuple[int, ...] | None = None
    weighting: str | None = None

    def __post_init__(self) -> None:
        E = _matrix(self.E, (3, 4), "Calibration.E")
        gain = np.eye(3) + E[:, :3]
        if np.any(np.diag(gain) <= 0.0):
            raise ValueError(
                f"Calibration.E: 1 + S_ii must be positive on every axis, got {np.diag(gain)}."
            )
        if np.linalg.cond(gain) > 1e8:
            raise ValueError(f"Calibration.E: I + S is (nearly) singular: {gain.tolist()}.")
        object.__setattr__(self, "E", E)
        if self.std_error is not None:
            std = _matrix(self.std_error, (3, 4), "Calibration.std_error")
            if np.any(std < 0):
                raise ValueError(f"Calibration.std_error must be >= 0, got {std.tolist()}.")
            object.__setattr__(self, "std_error", std)
        if self.residual_m_s2 is not None:
            object.__setattr__(
                self, "residual_m_s2", _matrix(self.residual_m_s2, (3, 6), "Calibration.residual")
            )
        if self.n_samples is not None:
            n = tuple(int(v) for v in self.n_samples)
            if len(n) != 6 or min(n) < 1:
                raise ValueError(
                    f"Calibration.n_samples must be six positive counts, got {self.n_samples!r}."
                )
            object.__setattr__(self, "n_samples", n)
        if self.weighting is not None and self.weighting not in WEIGHTINGS:
            raise ValueError(
                f"Calibration.weighting must be one of {WEIGHTINGS}, got {self.weighting!r}."
            )

    @property
    def scale(self) -> np.ndarray:
        """``S`` (3, 3): scale factors on the diagonal, cross-axis factors off it (seed Eq. 3-4)."""
        return self.E[:, :3]

    @property
    def bias_m_s2(self) -> np.ndarray:
        """``B`` (3,): zero-offset bias per axis, m/s^2."""
        return self.E[:, 3]

    def apply(self, acc_m_s2: np.ndarray, *, full_matrix: bool = False) -> np.ndarray:
        """Calibrated acceleration from raw readings (n, 3) or (3,), m/s^2 (seed Eq. 3-12).

        Default: per axis, ``(ã_i - B_i) / (1 + S_ii)`` (seed Eq. 3-12). ``full_matrix=True``
        also undoes the cross-axis terms: ``(I + S)^-1 (ã - B)``. Returns a new array; the
        calibrated record still holds the sensor's noise.
        """
        acc = np.asarray(acc_m_s2, dtype=float)
        if acc.ndim not in (1, 2) or acc.shape[-1] != 3:
            raise ValueError(
                f"acc_m_s2 must have shape (n, 3) or (3,) (axes x, y, z), got {acc.shape}."
            )
        centred = acc - self.bias_m_s2
        if not full_matrix:
            return centred / (1.0 + np.diag(self.scale))
        gain = np.eye(3) + self.scale
        # Rows are readings: solve gain @ a = centred for every row at once.
        return np.linalg.solve(gain, centred.T).T

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready document (``--out calibration.json``); :meth:`from_dict` reads it back."""
        doc: dict[str, Any] = {
            "format": CALIBRATION_FORMAT,
            "version": 1,
            "method": "six-position static calibration (seed Eq. 3-10)",
            "scale": self.scale.tolist(),
            "bias_m_s2": self.bias_m_s2.tolist(),
        }
        if self.std_error is not None:
            doc["scale_std_error"] = self.std_error[:, :3].tolist()
            doc["bias_std_error_m_s2"] = self.std_error[:, 3].tolist()
        if self.residual_m_s2 is not None:
            doc["residual_m_s2"] = {
                key: self.residual_m_s2[:, k].tolist() for k, key in enumerate(POSITIONS)
            }
        if self.n_samples is not None:
            doc["n_samples"] = dict(zip(POSITIONS, self.n_samples, strict=True))
        if self.weighting is not None:
            doc["weighting"] = self.weighting
        return doc

    @classmethod
    def from_dict(cls, doc: object) -> Calibration:
        """Read a :meth:`to_dict` document (parsed JSON); ValueError naming what is wrong."""
        if not isinstance(doc, Mapping):
            raise ValueError(f"A calibration document must be a JSON object, got {doc!r}.")
        if doc.get("format") != CALIBRATION_FORMAT or doc.get("version") != 1:
            raise ValueError(
                f"Not a version-1 {CALIBRATION_FORMAT!r} document "
                f"(format={doc.get('format')!r}, version={doc.get('version')!r})."
            )
        for key in ("scale", "bias_m_s2"):
            if key not in doc:
                raise ValueError(f"The calibration document lacks {key!r}.")
        scale = _matrix(doc["scale"], (3, 3), "calibration 'scale'")
        bias = _matrix(doc["bias_m_s2"], (3,), "calibration 'bias_m_s2'")
        std_error = None
        if "scale_std_error" in doc or "bias_std_error_m_s2" in doc:
            std_scale = _matrix(doc.get("scale_std_error"), (3, 3), "'scale_std_error'")
            std_bias = _matrix(doc.get("bias_std_error_m_s2"), (3,), "'bias_std_error_m_s2'")
            std_error = np.column_stack([std_scale, std_bias])
        residual = None
        if "residual_m_s2" in doc:
            res = doc["residual_m_s2"]
            if not isinstance(res, Mapping) or set(res) != set(POSITIONS):
                raise ValueError(f"'residual_m_s2' must map each of {POSITIONS} to 3 numbers.")
            residual = np.column_stack(
                [_matrix(res[key], (3,), f"'residual_m_s2.{key}'") for key in POSITIONS]
            )
        n_samples = None
        if "n_samples" in doc:
            counts = doc["n_samples"]
            if not isinstance(counts, Mapping) or set(counts) != set(POSITIONS):
                raise ValueError(f"'n_samples' must map each of {POSITIONS} to a count.")
            if not all(isinstance(counts[key], int) for key in POSITIONS):
                raise ValueError(f"'n_samples' counts must be integers, got {dict(counts)!r}.")
            n_samples = tuple(counts[key] for key in POSITIONS)
        return cls(
            E=np.column_stack([scale, bias]),
            std_error=std_error,
            residual_m_s2=residual,
            n_samples=n_samples,
            weighting=doc.get("weighting"),
        )


# --------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------


def _check_position(
    key: str,
    value: object,
    expected_m_s2: np.ndarray,
    *,
    min_samples: int,
    max_noise_ratio: float,
    gravity_tolerance_m_s2: float,
    max_tilt_deg: float,
) -> tuple[np.ndarray | None, list[str]]:
    """One recording as an (n, 3) array, or None and the sentences saying why not."""
    try:
        acc = np.array(value, dtype=float)
    except (TypeError, ValueError):
        return None, [f"{key}: not an array of numbers"]
    if acc.ndim != 2 or acc.shape[1] != 3:
        return None, [f"{key}: shape {acc.shape}, expected (n, 3) for axes x, y, z"]
    n = acc.shape[0]
    if n < min_samples:
        return None, [f"{key}: {n} samples, at least min_samples = {min_samples} needed"]
    if not np.all(np.isfinite(acc)):
        return None, [f"{key}: holds NaN or infinite values"]

    problems = []
    mean = acc.mean(axis=0)
    std = acc.std(axis=0, ddof=1)
    # Noise of white samples from first differences: var(diff) = 2 var(noise), while a phone
    # that is moved or turned adds slow excursions that raise the std but barely the diffs.
    noise = np.diff(acc, axis=0).std(axis=0, ddof=1) / math.sqrt(2.0)
    moving = std > max_noise_ratio * noise + STATIONARY_STD_FLOOR_M_S2
    if np.any(moving):
        axes = ", ".join(
            f"{_AXES[i]} std {std[i]:.3g} m/s^2 vs noise {noise[i]:.3g} m/s^2"
            for i in np.flatnonzero(moving)
        )
        problems.append(
            f"{key}: not stationary ({axes}; more than max_noise_ratio = {max_noise_ratio} "
            "times the sample-to-sample noise)"
        )
    norm = float(np.linalg.norm(mean))
    g = STANDARD_GRAVITY_M_S2
    if abs(norm - g) > gravity_tolerance_m_s2:
        problems.append(
            f"{key}: mean |a| is {norm:.4g} m/s^2, more than {gravity_tolerance_m_s2:.3g} m/s^2 "
            f"from g = {g} m/s^2 (values must be m/s^2 with gravity, phone at rest)"
        )
    elif norm > 0:
        tilt = math.degrees(math.acos(np.clip(mean @ expected_m_s2 / (norm * g), -1.0, 1.0)))
        if tilt > max_tilt_deg:
            axis = _AXES[int(np.argmax(np.abs(expected_m_s2)))]
            sign = "+" if expected_m_s2.sum() > 0 else "-"
            problems.append(
                f"{key}: mean reading {np.round(mean, 3).tolist()} m/s^2 is {tilt:.0f} degrees "
                f"from {sign}g on {axis} (more than max_tilt_deg = {max_tilt_deg}); '{axis}_up' "
                f"means the {axis} axis points up and reads +g, '{axis}_down' reads -g"
            )
    return acc, problems


def position_problems(by_position: Mapping, *, missing: str) -> list[str]:
    """What is wrong with the keys of a mapping of the six positions: each position it lacks
    (``"<key>: <missing>"``) and any key that is not one."""
    problems = [f"{key}: {missing}" for key in POSITIONS if key not in by_position]
    unknown = sorted(str(key) for key in by_position if key not in POSITIONS)
    if unknown:
        problems.append(f"unknown position(s) {unknown}; expected keys are {POSITIONS}")
    return problems


def six_position_calibration(
    recordings: Mapping[str, np.ndarray],
    *,
    weighting: str = "position",
    min_samples: int = 100,
    max_noise_ratio: float = 3.0,
    gravity_tolerance_m_s2: float = 0.1 * STANDARD_GRAVITY_M_S2,
    max_tilt_deg: float = 20.0,
) -> Calibration:
    """Fit ``E = [S | B]`` from six stationary recordings (seed Eq. 3-3..3-10).

    Parameters
    ----------
    recordings : the phone at rest in each of :data:`POSITIONS` (``"x_up"``: x axis pointing
        up, reading +g; see the module docstring for the sign convention), each an (n, 3)
        array of raw readings in m/s^2, gravity included. Lengths may differ.
    weighting : how ``Sigma`` of seed Eq. 3-10 is formed: ``"position"`` (seed), ``"axis"``
        or ``"equal"`` (module docstring).
    min_samples : fewest samples accepted per recording.
    max_noise_ratio : a recording is not stationary when an axis' std exceeds this many times
        its sample-to-sample noise (``std(diff) / sqrt(2)``) plus
        :data:`STATIONARY_STD_FLOOR_M_S2`.
    gravity_tolerance_m_s2 : largest accepted difference between a recording's mean |a| and g.
    max_tilt_deg : largest accepted angle between a recording's mean and its expected reading
        (catches swapped labels; a real calibration wants the phone square to a few tenths of a
        degree, since a tilt leaks into the cross-axis terms).

    Returns the :class:`Calibration` with its standard errors and residuals. Raises ValueError
    listing every missing, unknown, short, non-finite, non-stationary or misoriented recording.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}.")
    if not (isinstance(min_samples, int) and min_samples >= 2):
        raise ValueError(f"min_samples must be an integer >= 2, got {min_samples!r}.")
    for name, value in (
        ("max_noise_ratio", max_noise_ratio),
        ("gravity_tolerance_m_s2", gravity_tolerance_m_s2),
        ("max_tilt_deg", max_tilt_deg),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}.")
    if not isinstance(recordings, Mapping):
        raise ValueError(f"recordings must map {POSITIONS} to arrays, got {type(recordings)}.")

    problems = position_problems(recordings, missing="missing")
    expected = expected_readings_m_s2()
    arrays: list[np.ndarray] = []
    for k, key in enumerate(POSITIONS):
        if key not in recordings:
            continue
        acc, found = _check_position(
            key,
            recordings[key],
            expected[k],
            min_samples=min_samples,
            max_noise_ratio=max_noise_ratio,
            gravity_tolerance_m_s2=gravity_tolerance_m_s2,
            max_tilt_deg=max_tilt_deg,
        )
        problems.extend(found)
        if acc is not None:
            arrays.append(acc)
    if problems:
        raise ValueError("Six-position calibration refused: " + "; ".join(problems) + ".")

    n = np.array([a.shape[0] for a in arrays])
    averages = np.array([a.mean(axis=0) for a in arrays])  # (6, 3), seed Eq. 3-3
    sample_var = np.array([a.var(axis=0, ddof=1) for a in arrays])  # (6, 3), (m/s^2)^2
    var_mean = sample_var / n[:, None]  # variance of each average (white noise)
    C = _design_matrix()  # (4, 6), seed Eq. 3-9
    W = (averages - expected).T  # (3, 6), seed Eq. 3-7

    used = weighting if np.all(sample_var > NOISE_FREE_STD_M_S2**2) else "equal"
    if used == "position":
        weights = np.tile(1.0 / var_mean.mean(axis=1), (3, 1))
    elif used == "axis":
        weights = 1.0 / var_mean.T
    else:
        weights = np.ones((3, 6))

    E = np.empty((3, 4))
    std_error = np.empty((3, 4))
    for i in range(3):
        CP = C * weights[i]  # C @ diag(P)
        normal = CP @ C.T  # C P C^T
        E[i] = np.linalg.solve(normal, CP @ W[i])  # seed Eq. 3-10, normal matrix symmetric
        # E_i = W_i G with G = P C^T (C P C^T)^-1; Cov(E_i) = G^T Sigma_i G, Sigma_i the true
        # (estimated) variances of row i's averages, whatever weights were chosen.
        G = np.linalg.solve(normal, CP).T  # (6, 4)
        std_error[i] = np.sqrt(np.einsum("kj,k,kj->j", G, var_mean[:, i], G))
    return Calibration(
        E=E,
        std_error=std_error,
        residual_m_s2=W - E @ C,
        n_samples=tuple(int(v) for v in n),
        weighting=used,
    )
