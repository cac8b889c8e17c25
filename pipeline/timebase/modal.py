"""Step 4b: each floor's time base from an input-output modal model of the building.

Not in the seed (its phones shared one shake table and one clock). Step 2
(:func:`pipeline.timebase.clock_offsets.estimate_clock_offsets`) ties floors together through a
rank-2 subspace of their low-passed motion; on a tall building that subspace model
is biased in a smooth pattern over height (the modes it leaves out are absorbed as
delays), so step 2 leans on the phones' NTP clocks, about 10 ms per floor. Drift is
a small difference of large floor motions, and 10 ms between two floors is several
percent of a green story's drift.

A linear, classically damped building excited at its base has, at every
frequency, the absolute-acceleration transmissibility from the ground to floor f

    H_f(w) = 1 + sum_k c_fk w^2 / (w_k^2 - w^2 + 2 i zeta_k w_k w),

with real c_fk (mode shape times participation factor; base-excited modal
superposition, e.g. Chopra, *Dynamics of Structures*, §13.1) and the modes
(w_k, zeta_k) shared by all floors. A clock error tau_f of floor f multiplies
its spectrum by exp(-i w tau_f), a phase growing with frequency that real c_fk
over shared poles cannot imitate across a band holding several modes. So with
the ground floor's fused record as the input, each floor's record is fitted as

    Y_f(w) = exp(-i w tau_f) [g_f + sum_k b_fk R_k(w) + d_f (w / 2 pi)^2] Y_0(w),

``R_k`` the modal term above, ``g_f``, ``b_fk`` and ``d_f`` real and solved by
linear least squares for given poles and delays (the quasi-static ``d_f`` term
stands for the modes above the band), and the poles and delays by nonlinear
least squares (``scipy.optimize.least_squares``) on the stacked real and
imaginary parts. The modes are found greedily: the first mode's frequency
starts the fit, then a mode is added where the relative misfit spectrum peaks,
as long as it explains at least ``MIN_GAIN`` more of the floors' energy.

The model holds only while the building is linear: the fit is refused when
it explains less than ``min_explained`` of the energy (a yielding building, a
floor bridged through long slips), and a floor is left alone when its delay's
jackknife sd is large. The reference floor must be the ground floor: the ratio
of two floors' modal transmissibilities is not of this form. Measured accuracy:
docs/design-notes.md, "pipeline/timebase/modal.py".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

MIN_GAIN = 0.002
"""Least increase of the explained energy fraction for which a further mode is kept."""

POLE_SPACING = 0.08
"""A new mode is searched at least this relative distance from the modes already in."""

JACKKNIFE_BLOCKS = 8
"""Contiguous frequency blocks left out one at a time for each delay's sd."""

MAX_EVALUATIONS = 200
"""Residual evaluations of the first fit (``least_squares``' ``max_nfev``); a fit that needs
more (a yielding building, whose motion the linear model does not hold) is refused."""

MAX_EVALUATIONS_ADDED = 100
"""The same for a fit with one more mode, which starts from the last fit and so needs fewer
on a linear building."""

DAMPING_START = 0.05
"""Damping ratio a new mode starts from (the Rayleigh 5 % of a code-designed frame)."""

DAMPING_BOUNDS = (0.002, 0.4)
"""Damping ratios a mode may take in the fit."""


@dataclass(frozen=True)
class FloorDelays:
    """Delays of the floors' records against the modal model of the ground floor's input.

    ``delay_s[i]`` (s) is how late floor ``floors[i]``'s record is: it is put right by
    moving the floor's clock offsets up by that much (the ground floor, ``floors[0]``, is
    the reference, delay 0). ``sd_s[i]`` is the delay's delete-one-block jackknife sd over
    the frequency band. ``explained`` is the fraction of the floors' spectral energy in
    ``band_hz`` that the model explains.
    """

    floors: tuple[int, ...]
    delay_s: np.ndarray
    sd_s: np.ndarray
    modes_hz: tuple[float, ...]
    damping: tuple[float, ...]
    explained: float
    band_hz: tuple[float, float]


def floor_delays(
    acc_m_s2: np.ndarray,
    fs: float,
    floors: list[int],
    f1_hz: float,
    *,
    top_f1_multiple: float = 7.5,
    max_top_hz: float = 10.0,
    max_modes: int = 8,
    max_delay_s: float = 0.1,
    min_explained: float = 0.0,
) -> FloorDelays | None:
    """Fit the modal model to ``acc_m_s2`` (n, len(floors)), column 0 the ground floor.

    ``f1_hz`` starts the first mode; the band is 0.1 Hz to ``top_f1_multiple`` f1 (at
    most ``max_top_hz``); at most ``max_modes`` modes (a building of N stories has N).
    A fit that cannot reach ``min_explained`` (even if every mode still to come added as
    much as the last one did) stops early and gets no jackknife (``sd_s`` NaN): the caller
    will refuse it, and a yielding building costs a fraction of a linear one. None when
    there is nothing to fit (fewer than two floors, a record too short for the band) or
    the fit fails.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != len(floors) or acc.shape[1] < 2:
        raise ValueError(f"acc_m_s2 must be (n, {len(floors)}) with 2 or more floors")
    if not (math.isfinite(f1_hz) and f1_hz > 0):
        raise ValueError(f"f1_hz must be finite and > 0, got {f1_hz}")
    if not np.all(np.isfinite(acc)):
        raise ValueError("acc_m_s2 holds NaN or inf")
    n = acc.shape[0]
    top = min(max_top_hz, top_f1_multiple * f1_hz, 0.4 * fs)
    spectra = np.fft.rfft((acc - acc.mean(axis=0)) * signal.windows.tukey(n, 0.1)[:, None], axis=0)
    freq = np.fft.rfftfreq(n, 1.0 / fs)
    inside = (freq >= 0.1) & (freq <= top)
    if inside.sum() < 4 * (max_modes + 3):
        return None
    if not (np.any(spectra[inside, 0]) and np.any(spectra[inside, 1:])):
        return None  # a silent ground floor (no input) or silent floors (nothing to fit)
    model = _Model(freq[inside], spectra[inside, 0], spectra[inside, 1:].T, max_delay_s)
    poles = [(f1_hz, DAMPING_START)]
    fit = model.fit(poles, np.zeros(model.n_floors), MAX_EVALUATIONS)
    if fit is None:
        return None
    while len(fit.poles) < max_modes:
        candidate = model.worst_frequency(fit, 0.6 * f1_hz)
        if candidate is None:
            break
        trial = model.fit(
            [*fit.poles, (candidate, DAMPING_START)], fit.delay_s, MAX_EVALUATIONS_ADDED
        )
        if trial is None or trial.explained < fit.explained + MIN_GAIN or _merged(trial.poles):
            break
        gain = trial.explained - fit.explained
        fit = trial
        if fit.explained + gain * (max_modes - len(fit.poles)) < min_explained:
            break  # out of reach: refused below
    if fit.explained >= min_explained:
        sd = model.jackknife_sd(fit)
    else:
        sd = np.full(model.n_floors, np.nan)
    poles = sorted(fit.poles)
    return FloorDelays(
        floors=tuple(int(f) for f in floors),
        delay_s=np.concatenate([[0.0], fit.delay_s]),
        sd_s=np.concatenate([[0.0], sd]),
        modes_hz=tuple(float(f) for f, _ in poles),
        damping=tuple(float(z) for _, z in poles),
        explained=float(fit.explained),
        band_hz=(0.1, float(top)),
    )


def _merged(poles: list[tuple[float, float]]) -> bool:
    """Two modes fitted within ``POLE_SPACING / 2`` of each other: the added mode only bends
    the model around a response it does not describe (a yielding building's)."""
    freqs = np.sort([f for f, _ in poles])
    return bool(np.any(np.diff(freqs) / freqs[:-1] < POLE_SPACING / 2))


@dataclass(frozen=True)
class _Fit:
    poles: list[tuple[float, float]]
    delay_s: np.ndarray
    explained: float
    misfit: np.ndarray  # (bins,) squared residual summed over floors


class _Model:
    """The fitting problem of :func:`floor_delays` on one band of spectra."""

    def __init__(self, freq, ground, floors, max_delay_s):
        self.freq = freq
        self.w = 2.0 * np.pi * freq
        self.ground = ground
        self.y = floors  # (F, bins)
        self.n_floors = floors.shape[0]
        self.max_delay_s = max_delay_s
        self.energy = float(np.sum(np.abs(floors) ** 2))

    def design(self, poles, keep=None):
        """Real design matrix (2 bins, terms): ground, modal terms, quasi-static term."""
        w = self.w if keep is None else self.w[keep]
        y0 = self.ground if keep is None else self.ground[keep]
        cols = [y0]
        for f_k, zeta in poles:
            wk = 2.0 * np.pi * f_k
            cols.append(w**2 / (wk**2 - w**2 + 2j * zeta * wk * w) * y0)
        cols.append((w / (2.0 * np.pi * self.freq[-1])) ** 2 * y0)
        a = np.array(cols).T
        return np.vstack([a.real, a.imag])

    def residuals(self, a, tau, rows=None, keep=None):
        """Residuals (floors, 2 bins) of floors ``rows`` (default all), each moved by its
        ``tau``, after least squares on the design ``a`` (one projection for all floors)."""
        y = self.y if rows is None else self.y[rows]
        w = self.w
        if keep is not None:
            y, w = y[:, keep], w[keep]
        y = y * np.exp(1j * w[None, :] * np.asarray(tau, dtype=float).reshape(-1, 1))
        yr = np.hstack([y.real, y.imag])
        q, _ = np.linalg.qr(a)
        return yr - (yr @ q) @ q.T

    def fit(self, poles, delay0, max_evaluations) -> _Fit | None:
        k = len(poles)

        def unpack(p):
            return [(math.exp(p[2 * i]), p[2 * i + 1]) for i in range(k)], p[2 * k :]

        def resid(p):
            pl, tau = unpack(p)
            return self.residuals(self.design(pl), tau).ravel()

        # a delay moves only its own floor's residuals: grouped finite differences
        rows = 2 * self.freq.size
        sparsity = np.ones((self.n_floors * rows, 2 * k + self.n_floors), dtype=bool)
        sparsity[:, 2 * k :] = np.kron(np.eye(self.n_floors, dtype=bool), np.ones((rows, 1), bool))
        p0 = [v for f_k, z in poles for v in (math.log(f_k), z)] + list(delay0)
        lo = [v for f_k, _ in poles for v in (math.log(f_k / 1.3), DAMPING_BOUNDS[0])]
        hi = [v for f_k, _ in poles for v in (math.log(f_k * 1.3), DAMPING_BOUNDS[1])]
        lo += [-self.max_delay_s] * self.n_floors
        hi += [self.max_delay_s] * self.n_floors
        p0 = np.clip(p0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
        try:
            sol = optimize.least_squares(
                resid,
                p0,
                bounds=(lo, hi),
                x_scale="jac",
                max_nfev=max_evaluations,
                jac_sparsity=sparsity,
            )
        except (ValueError, np.linalg.LinAlgError):
            return None
        if sol.status <= 0:  # failed, or stopped at max_evaluations
            return None
        pl, tau = unpack(sol.x)
        r = sol.fun.reshape(self.n_floors, 2, -1)
        misfit = np.sum(r**2, axis=(0, 1))
        return _Fit(pl, np.array(tau), 1.0 - float(misfit.sum()) / self.energy, misfit)

    def worst_frequency(self, fit: _Fit, lowest_hz: float) -> float | None:
        """Where the misfit is largest against the floors' energy (smoothed over ~0.1 Hz),
        away from the modes already in: where a mode is missing."""
        power = np.sum(np.abs(self.y) ** 2, axis=0)
        width = max(1, round(0.1 / max(self.freq[1] - self.freq[0], 1e-9)))
        kernel = np.ones(width) / width
        ratio = np.convolve(fit.misfit, kernel, "same") / np.maximum(
            np.convolve(power, kernel, "same"), 1e-300
        )
        # weighted by the misfit's share of the total, so a quiet corner does not win
        score = ratio * np.convolve(fit.misfit, kernel, "same")
        ok = self.freq >= lowest_hz
        for f_k, _ in fit.poles:
            ok &= np.abs(self.freq / f_k - 1.0) > POLE_SPACING
        if not ok.any():
            return None
        return float(self.freq[np.flatnonzero(ok)[np.argmax(score[ok])]])

    def jackknife_sd(self, fit: _Fit) -> np.ndarray:
        """Each delay's sd: refit it (poles kept) with one of ``JACKKNIFE_BLOCKS`` contiguous
        frequency blocks left out at a time."""
        bins = self.freq.size
        block = np.minimum(np.arange(bins) * JACKKNIFE_BLOCKS // bins, JACKKNIFE_BLOCKS - 1)
        est = np.empty((JACKKNIFE_BLOCKS, self.n_floors))
        for b in range(JACKKNIFE_BLOCKS):
            keep = block != b
            a = self.design(fit.poles, keep)
            for f in range(self.n_floors):
                res = optimize.minimize_scalar(
                    lambda t, f=f, a=a, keep=keep: float(
                        np.sum(self.residuals(a, [t], [f], keep) ** 2)
                    ),
                    bounds=(fit.delay_s[f] - 0.02, fit.delay_s[f] + 0.02),
                    method="bounded",
                    options={"xatol": 1e-5},
                )
                est[b, f] = res.x
        k = JACKKNIFE_BLOCKS
        return np.sqrt((k - 1) / k * np.sum((est - est.mean(axis=0)) ** 2, axis=0))
