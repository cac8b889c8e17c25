"""Ground-motion records: PEER readers, a stochastic generator, spectra.

Real records are read from a path the user gives (PEER's copyright forbids
shipping them; see ``../shared/data/ground_motions/README.md``). Tests and the
demo use :func:`stochastic_ground_motion`, a documented model that needs no
data. Every record is converted from g to m/s^2 here, at the edge, and is a
:class:`GroundMotion` from then on.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal
from scipy.integrate import cumulative_trapezoid

from pipeline.units import CM_TO_M, G_TO_M_S2

_AT2_HEADER_LINES = 4
# PEER writes line 4 as "NPTS=  2999, DT=   .0100 SEC," or "NPTS= 5000, DT=  0.01000 SEC",
# sometimes followed by filter corner notes; only NPTS and DT matter.
_AT2_NPTS_DT = re.compile(r"NPTS\s*=\s*(\d+)\s*,?\s*DT\s*=\s*([0-9.Ee+-]+)\s*SEC", re.IGNORECASE)
_AT2_UNITS = {
    "ACCELERATION": ("G", G_TO_M_S2),
    "VELOCITY": ("CM/S", CM_TO_M),
    "DISPLACEMENT": ("CM", CM_TO_M),
}


@dataclass(frozen=True)
class GroundMotion:
    """One horizontal (or vertical) component sampled uniformly.

    ``values`` is in SI: m/s^2 for acceleration (the usual case), m/s or m for
    the velocity and displacement series PEER also publishes.
    """

    name: str
    dt_s: float
    values: np.ndarray
    quantity: str = "acceleration"

    @property
    def fs(self) -> float:
        """Sampling rate in Hz."""
        return 1.0 / self.dt_s

    @property
    def t_s(self) -> np.ndarray:
        """Sample times in seconds from the first sample."""
        return np.arange(self.values.size) * self.dt_s

    @property
    def duration_s(self) -> float:
        return self.values.size * self.dt_s

    @property
    def peak(self) -> float:
        """Peak absolute value (PGA in m/s^2 for an acceleration record)."""
        return float(np.max(np.abs(self.values)))

    def scaled(self, factor: float) -> GroundMotion:
        """The same record multiplied by ``factor``."""
        return GroundMotion(self.name, self.dt_s, self.values * factor, self.quantity)


def read_at2(path: str | Path) -> GroundMotion:
    """Read a PEER NGA ``.AT2`` (or ``.VT2``/``.DT2``) file into SI units.

    Four header lines, the third naming the quantity and unit, the fourth
    giving ``NPTS`` and ``DT``; then the values, several per line.
    """
    path = Path(path)
    lines = path.read_text(encoding="latin-1").splitlines()
    if len(lines) < _AT2_HEADER_LINES:
        raise ValueError(f"{path}: a PEER file needs 4 header lines, found {len(lines)}")
    match = _AT2_NPTS_DT.search(lines[3])
    if match is None:
        raise ValueError(f"{path}: line 4 {lines[3].strip()!r} does not give NPTS= and DT=")
    npts, dt_s = int(match.group(1)), float(match.group(2))
    if dt_s <= 0:
        raise ValueError(f"{path}: DT must be positive, got {dt_s}")
    quantity, factor = _at2_quantity(path, lines[2])
    values = np.array(" ".join(lines[_AT2_HEADER_LINES:]).split(), dtype=float)
    if values.size != npts:
        raise ValueError(f"{path}: header says NPTS={npts} but the file holds {values.size} values")
    return GroundMotion(path.stem, dt_s, values * factor, quantity)


def _at2_quantity(path: Path, units_line: str) -> tuple[str, float]:
    upper = units_line.upper()
    for quantity, (unit, factor) in _AT2_UNITS.items():
        if quantity in upper:
            if not upper.rstrip().endswith(unit):
                raise ValueError(
                    f"{path}: expected {quantity} in {unit}, got {units_line.strip()!r}"
                )
            return quantity.lower(), factor
    raise ValueError(f"{path}: line 3 {units_line.strip()!r} names no known quantity")


def read_two_column(path: str | Path) -> GroundMotion:
    """Read a headerless two-column file: time (s) and acceleration (g).

    This is the layout of the FEMA P-695 far-field set. The time step must be
    uniform (within 0.1 %); the record is converted to m/s^2.
    """
    path = Path(path)
    try:
        data = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: not two numeric columns ({exc})") from exc
    if data.shape[1] != 2 or data.shape[0] < 2:
        raise ValueError(f"{path}: expected two columns (time s, acceleration g), got {data.shape}")
    steps = np.diff(data[:, 0])
    # Round away the float noise of the printed time column (0.01 read as 0.0099999...).
    dt_s = round(float(np.median(steps)), 9)
    if dt_s <= 0 or np.max(np.abs(steps - dt_s)) > 1e-3 * dt_s:
        raise ValueError(f"{path}: time column is not uniformly spaced")
    return GroundMotion(path.stem, dt_s, data[:, 1] * G_TO_M_S2)


def read_ground_motion(path: str | Path) -> GroundMotion:
    """Read a record by its form: PEER ``.AT2`` headers, else two columns."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"ground motion file {path} does not exist")
    first = path.read_text(encoding="latin-1")[:200]
    if first.startswith("PEER") or path.suffix.upper() in {".AT2", ".VT2", ".DT2"}:
        return read_at2(path)
    return read_two_column(path)


def pad_quiet(motion: GroundMotion, *, before_s: float, after_s: float) -> GroundMotion:
    """Add stillness (zeros) before and after a record."""
    n_before = round(before_s / motion.dt_s)
    n_after = round(after_s / motion.dt_s)
    values = np.concatenate([np.zeros(n_before), motion.values, np.zeros(n_after)])
    return GroundMotion(motion.name, motion.dt_s, values, motion.quantity)


def resample(motion: GroundMotion, fs: float) -> GroundMotion:
    """Band-limited resampling to ``fs`` Hz (polyphase, scipy ``resample_poly``)."""
    ratio = fs * motion.dt_s
    up_down = _rational(ratio)
    values = signal.resample_poly(motion.values, *up_down)
    return GroundMotion(motion.name, 1.0 / fs, values, motion.quantity)


def _rational(ratio: float) -> tuple[int, int]:
    from fractions import Fraction

    frac = Fraction(ratio).limit_denominator(1000)
    if abs(float(frac) - ratio) > 1e-9 * ratio:
        raise ValueError(f"resampling ratio {ratio} is not a simple fraction")
    return frac.numerator, frac.denominator


def arias_intensity_m_s(acc_m_s2: np.ndarray, fs: float) -> float:
    """Arias intensity I_A = pi/(2 g) * integral of a^2 dt, in m/s."""
    return math.pi / (2.0 * G_TO_M_S2) * float(np.trapezoid(acc_m_s2**2, dx=1.0 / fs))


def spectral_acceleration(
    acc_m_s2: np.ndarray, fs: float, period_s: float | np.ndarray, *, damping_ratio: float = 0.05
) -> np.ndarray:
    """Pseudo-spectral acceleration omega^2 * max|u| of a linear SDOF, m/s^2.

    The oscillator u'' + 2 zeta omega u' + omega^2 u = -a_g is solved exactly
    for ground acceleration linear between samples (scipy ``lsim`` with
    first-order hold, the Nigam-Jennings assumption). Returns an array the
    shape of ``period_s``.
    """
    periods = np.atleast_1d(np.asarray(period_s, dtype=float))
    if np.any(periods <= 0):
        raise ValueError(f"periods must be positive, got {periods}")
    t = np.arange(acc_m_s2.size) / fs
    out = np.empty(periods.size)
    for i, period in enumerate(periods):
        omega = 2.0 * math.pi / period
        system = signal.lti([-1.0], [1.0, 2.0 * damping_ratio * omega, omega**2])
        _, u, _ = signal.lsim(system, acc_m_s2, t)
        out[i] = omega**2 * np.max(np.abs(u))
    return out.reshape(np.shape(period_s))


@dataclass(frozen=True)
class CloughPenzien:
    """Clough-Penzien spectrum parameters (rad/s and damping ratios).

    Defaults are the firm-soil values of Kanai-Tajimi (omega_g = 15.6 rad/s,
    zeta_g = 0.6, as tabulated by Der Kiureghian & Neuenhofer 1992) with the
    Clough-Penzien high-pass at a tenth of omega_g, which removes the
    unbounded low-frequency displacement of the plain Kanai-Tajimi model.
    """

    omega_g: float = 15.6
    zeta_g: float = 0.6
    omega_f: float = 1.56
    zeta_f: float = 0.6


def saragoni_hart_envelope(
    t_s: np.ndarray, duration_s: float, *, eps: float = 0.2, eta: float = 0.05
) -> np.ndarray:
    """Saragoni-Hart envelope normalised to a peak of 1.

    ``e(t) = a (t/T)^b exp(-c t/T)`` with b, c chosen (Boore 2003, Eq. 26)
    so the peak falls at ``eps * T`` and the envelope has decayed to ``eta``
    of its peak at ``T``.
    """
    b = -eps * math.log(eta) / (1.0 + eps * (math.log(eps) - 1.0))
    c = b / eps
    a = (math.e / eps) ** b
    x = np.clip(t_s / duration_s, 0.0, None)
    return a * x**b * np.exp(-c * x)


def stochastic_ground_motion(
    *,
    duration_s: float = 30.0,
    fs: float = 100.0,
    pga_m_s2: float = 0.3 * G_TO_M_S2,
    seed: int = 0,
    spectrum: CloughPenzien | None = None,
    eps: float = 0.2,
    eta: float = 0.05,
    high_cut_hz: float = 25.0,
) -> GroundMotion:
    """A synthetic horizontal acceleration record, baseline-corrected.

    Gaussian white noise is passed through the Clough-Penzien filter (the
    Kanai-Tajimi soil filter in series with a second-order high-pass) and a
    zero-phase 4th-order Butterworth high-cut at ``high_cut_hz`` (the
    Kanai-Tajimi spectrum decays only as 1/f^2, while recorded motions lose
    their energy above 20-30 Hz to attenuation; PEER processing cuts there
    too), multiplied by a Saragoni-Hart envelope (a uniformly modulated process),
    then baseline-corrected so that the velocity and displacement at the end
    are zero, and finally scaled to ``pga_m_s2``. The baseline correction
    subtracts ``e(t) (c0 + c1 t)`` from the acceleration, with c0, c1 solved
    from the two end conditions; weighting by the envelope keeps the quiet
    tails quiet. Deterministic for ``seed``.
    """
    if duration_s <= 0 or fs <= 0 or pga_m_s2 <= 0:
        raise ValueError(
            f"duration_s, fs and pga_m_s2 must be positive, got {duration_s}, {fs}, {pga_m_s2}"
        )
    spectrum = spectrum or CloughPenzien()
    rng = np.random.default_rng(seed)
    n = round(duration_s * fs)
    t = np.arange(n) / fs
    noise = rng.standard_normal(n)
    filtered = clough_penzien_filter(noise, fs, spectrum)
    if high_cut_hz < 0.5 * fs:
        sos = signal.butter(4, high_cut_hz, fs=fs, output="sos")
        filtered = signal.sosfiltfilt(sos, filtered)
    envelope = saragoni_hart_envelope(t, duration_s, eps=eps, eta=eta)
    acc = _baseline_correct(filtered * envelope, envelope, fs)
    acc *= pga_m_s2 / np.max(np.abs(acc))
    return GroundMotion(f"stochastic-seed{seed}", 1.0 / fs, acc)


def clough_penzien_filter(noise: np.ndarray, fs: float, p: CloughPenzien) -> np.ndarray:
    # H(s) = (2 zg wg s + wg^2)/(s^2 + 2 zg wg s + wg^2) * s^2/(s^2 + 2 zf wf s + wf^2)
    num = np.polymul([2 * p.zeta_g * p.omega_g, p.omega_g**2], [1.0, 0.0, 0.0])
    den = np.polymul(
        [1.0, 2 * p.zeta_g * p.omega_g, p.omega_g**2], [1.0, 2 * p.zeta_f * p.omega_f, p.omega_f**2]
    )
    b, a = signal.bilinear(num, den, fs)
    return signal.lfilter(b, a, noise)


def _baseline_correct(acc: np.ndarray, weight: np.ndarray, fs: float) -> np.ndarray:
    """Remove ``weight*(c0 + c1 t)`` so trapezoid-integrated v(T) = d(T) = 0."""
    t = np.arange(acc.size) / fs

    def end_vel_disp(a: np.ndarray) -> np.ndarray:
        v = cumulative_trapezoid(a, dx=1.0 / fs, initial=0.0)
        d = cumulative_trapezoid(v, dx=1.0 / fs, initial=0.0)
        return np.array([v[-1], d[-1]])

    basis = [weight, weight * t]
    m = np.column_stack([end_vel_disp(b) for b in basis])
    coef = np.linalg.solve(m, end_vel_disp(acc))
    return acc - coef[0] * basis[0] - coef[1] * basis[1]
