"""A phone accelerometer and its clock, as the simulator records them.

The truth handed in is the phone-frame specific force (what an ideal
accelerometer would read, gravity included) sampled densely and evenly. This
module turns it into what a real phone would have written (contract §1):

1. an on-chip anti-alias low-pass (``anti_alias_sos``);
2. the phone's own, slightly irregular measurement instants (``TimingModel``);
3. the MEMS error model of seed Eq. 3-2, ã = (1 + S) a + B + n per axis, with
   the deterministic errors drawn like the seed's Galaxy S5 calibration
   (seed Eq. 3-11) and the noise level of seed Table 4-1;
4. saturation at the model's range and quantisation to its resolution;
5. stamps on the phone's clock: offset and rate error against true time,
   freezes with catch-up bursts (seed §5.2.2), rare repeated and backwards
   stamps.

Every delivered sample keeps the true time at which it was measured, so the
scenario generator can derive labels (sliding, drift) for exactly that sample.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from pipeline.contract import CSV_HEADER
from pipeline.units import MILLI_G_TO_M_S2, MM_TO_M

__all__ = [
    "ANTI_ALIAS_CUTOFF_FRACTION",
    "ANTI_ALIAS_ORDER",
    "CATALOGUE",
    "GALAXY_S5_EQ_3_11",
    "ClockErrors",
    "PhoneModel",
    "Recording",
    "SensorErrors",
    "TimingModel",
    "anti_alias_sos",
    "draw_clock_errors",
    "draw_sensor_errors",
    "phone_model",
    "record_phone",
    "write_contract_csv",
]

ANTI_ALIAS_ORDER = 4
"""Order of the Butterworth anti-alias low-pass applied before sampling."""

ANTI_ALIAS_CUTOFF_FRACTION = 0.4
"""Anti-alias -3 dB cut-off as a fraction of the phone's output rate.

MEMS accelerometers in phones filter digitally on chip with a bandwidth a
little below Nyquist (for example about 0.4 x ODR in the common "normal"
filter modes), which is what this mimics: 80 Hz for a 200 Hz phone.
"""


# --------------------------------------------------------------------------
# Device catalogue (seed Table 4-1)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class PhoneModel:
    """One smartphone model as listed in seed Table 4-1.

    ``noise_mean_square_mg2`` is the table's "MS amplitude of noise (mg)"
    column, a mean square (so in mg^2); the RMS the phone shows lying still
    is its square root (``noise_rms_m_s2``, converted to m/s^2): 10.3 mg for
    the Galaxy S7, as seed §5.3.1 states. Note that seed Table 3-1 measured a
    stationary sigma of 0.021-0.033 m/s^2 (2-3 mg) for the Galaxy S5, about a
    tenth of this reading (sqrt(416.16) = 20.4 mg); read as (mm/s^2)^2 the
    two tables would agree. We follow the seed's stated mg, which makes the
    simulated phones pessimistic (noisier than Table 3-1's measurement).
    ``range_m_s2`` is the full-scale range (saturation at +/- range) and
    ``resolution_m_s2`` the quantisation step (the table gives mm/s^2).
    """

    name: str
    rate_hz: float
    noise_mean_square_mg2: float
    range_m_s2: float
    resolution_m_s2: float
    label: str = ""

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"Phone model {self.name!r}: rate_hz must be > 0, got {self.rate_hz}.")
        if not (self.noise_mean_square_mg2 >= 0 and math.isfinite(self.noise_mean_square_mg2)):
            raise ValueError(
                f"Phone model {self.name!r}: noise_mean_square_mg2 must be >= 0, "
                f"got {self.noise_mean_square_mg2}."
            )
        if not (self.range_m_s2 > 0 and math.isfinite(self.range_m_s2)):
            raise ValueError(
                f"Phone model {self.name!r}: range_m_s2 must be > 0, got {self.range_m_s2}."
            )
        if not (0 < self.resolution_m_s2 < self.range_m_s2):
            raise ValueError(
                f"Phone model {self.name!r}: resolution_m_s2 must be > 0 and below the range, "
                f"got {self.resolution_m_s2}."
            )

    @property
    def noise_rms_m_s2(self) -> float:
        """RMS of the stationary noise per axis, m/s^2 (sqrt of the table's mean square)."""
        return math.sqrt(self.noise_mean_square_mg2) * MILLI_G_TO_M_S2

    @property
    def anti_alias_cutoff_hz(self) -> float:
        """-3 dB cut-off of the on-chip anti-alias filter, Hz."""
        return ANTI_ALIAS_CUTOFF_FRACTION * self.rate_hz


def _table_4_1(
    name: str, label: str, rate_hz: float, ms_mg2: float, range_m_s2: float, res_mm_s2: float
) -> PhoneModel:
    return PhoneModel(
        name=name,
        rate_hz=rate_hz,
        noise_mean_square_mg2=ms_mg2,
        range_m_s2=range_m_s2,
        resolution_m_s2=res_mm_s2 * MM_TO_M,
        label=label,
    )


CATALOGUE: dict[str, PhoneModel] = {
    m.name: m
    for m in (
        _table_4_1("galaxy-s7", "Samsung Galaxy S7", 200.0, 106.09, 19.6, 0.599),
        _table_4_1("galaxy-s5", "Samsung Galaxy S5", 100.0, 416.16, 19.6, 0.599),
        _table_4_1("lg-g5", "LG G5", 100.0, 268.96, 156.9, 0.958),
        _table_4_1("nexus-6p", "Nexus 6P", 100.0, 338.56, 156.9, 0.958),
        _table_4_1("nexus-5x", "Nexus 5X", 100.0, 930.25, 39.2, 1.200),
    )
}
"""The five phones of seed Table 4-1, keyed by contract model name."""


def phone_model(name: str) -> PhoneModel:
    """Look up a catalogue model by its contract name (e.g. ``"galaxy-s7"``)."""
    try:
        return CATALOGUE[name]
    except KeyError:
        known = ", ".join(sorted(CATALOGUE))
        raise ValueError(f"Unknown phone model {name!r}; known models are: {known}.") from None


# --------------------------------------------------------------------------
# Deterministic sensor errors (seed Eq. 3-2, 3-11)
# --------------------------------------------------------------------------

BIAS_MAGNITUDE_RANGE_M_S2 = (0.08, 0.18)
"""Range of |B| drawn per axis, m/s^2 (seed Eq. 3-11: 0.102, 0.166, 0.145)."""

SCALE_MAGNITUDE_RANGE = (0.008, 0.022)
"""Range of |S| drawn per axis (seed Eq. 3-11 diagonal: 0.015, 0.017, 0.011)."""


def _as_axis_vector(value: object, what: str) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be three finite numbers (x, y, z), got {value!r}.")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class SensorErrors:
    """Deterministic errors of one accelerometer for one recording (seed Eq. 3-2).

    ``scale`` is S + dS per axis (dimensionless), ``bias_m_s2`` is B + dB per
    axis in m/s^2; the residual terms dS, dB of Eq. 3-2 are zero-mean from
    one recording to the next, so for a single recording they are folded into
    the drawn values. Cross-axis terms are ignored, as the seed does for MEMS.
    """

    scale: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        scale = _as_axis_vector(self.scale, "SensorErrors.scale")
        if np.any(scale <= -1.0):
            raise ValueError(f"SensorErrors.scale must stay above -1 per axis, got {scale}.")
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "bias_m_s2", _as_axis_vector(self.bias_m_s2, "SensorErrors.bias"))

    @classmethod
    def none(cls) -> SensorErrors:
        """A perfectly calibrated sensor (S = 0, B = 0); noise still comes from the model."""
        return cls(np.zeros(3), np.zeros(3))

    def apply(self, acc_m_s2: np.ndarray) -> np.ndarray:
        """Return (1 + S) a + B for acceleration rows (n, 3) in m/s^2 (seed Eq. 3-2, no noise)."""
        return (1.0 + self.scale) * np.asarray(acc_m_s2, dtype=float) + self.bias_m_s2

    def calibrate(self, acc_m_s2: np.ndarray) -> np.ndarray:
        """Invert the errors: (ã - B) / (1 + S), m/s^2 (seed Eq. 3-12)."""
        return (np.asarray(acc_m_s2, dtype=float) - self.bias_m_s2) / (1.0 + self.scale)

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-ready form for a truth file."""
        return {"scale": self.scale.tolist(), "bias_m_s2": self.bias_m_s2.tolist()}


GALAXY_S5_EQ_3_11 = SensorErrors(
    scale=np.array([0.015, 0.017, 0.011]), bias_m_s2=np.array([-0.102, 0.166, 0.145])
)
"""The seed's measured Galaxy S5 scale factors and biases (seed Eq. 3-11 diagonal)."""


def draw_sensor_errors(rng: np.random.Generator) -> SensorErrors:
    """Draw per-axis scale and bias errors with magnitudes like seed Eq. 3-11.

    Each axis gets |B| uniform in ``BIAS_MAGNITUDE_RANGE_M_S2`` and |S| uniform
    in ``SCALE_MAGNITUDE_RANGE``, each with a random sign.
    """
    bias = rng.uniform(*BIAS_MAGNITUDE_RANGE_M_S2, size=3) * rng.choice([-1.0, 1.0], size=3)
    scale = rng.uniform(*SCALE_MAGNITUDE_RANGE, size=3) * rng.choice([-1.0, 1.0], size=3)
    return SensorErrors(scale=scale, bias_m_s2=bias)


# --------------------------------------------------------------------------
# Timing and clock model (seed §5.2.2)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class TimingModel:
    """How a phone's samples are timed, lost and stamped.

    Measurement instants (true time): a regular grid at the nominal rate times
    (1 + e), e ~ N(0, ``rate_error_sd``) per recording (the sensor's own
    oscillator), plus per-sample jitter N(0, ``instant_jitter_sd_s``).

    Freezes (seed §5.2.2, after Akhavian and Behzadan 2016): a Poisson
    process of ``freeze_rate_hz`` with durations log-uniform in
    [``freeze_min_s``, ``freeze_max_s``]. While frozen nothing is delivered;
    the chip's FIFO keeps only the newest ``fifo_capacity_s`` of samples, the
    older ones are lost. When the freeze ends the kept samples are delivered
    at once, each stamp at least ``burst_spacing_s`` after the previous one
    (the compressed catch-up burst); normal delivery resumes after the queue
    drains.

    Stamps: phone clock at the measurement instant plus N(0,
    ``stamp_jitter_sd_s``) (both jitters are clipped to +/- 0.2 periods, so
    stamps stay in order unless a glitch is asked for). Per sample, with
    probability ``duplicate_prob`` the stamp repeats the previous one, and with
    probability ``backwards_prob`` it lies up to ``backwards_max_s`` before it.

    Phone clock: true time + offset + rate error. The offset is
    N(0, ``clock_offset_sd_s``) for an NTP-synced phone, and with probability
    ``clock_outlier_prob`` uniform in +/- ``clock_outlier_max_s`` instead; the
    rate error is N(0, ``clock_rate_sd_ppm``) parts per million.
    """

    rate_error_sd: float = 0.002
    instant_jitter_sd_s: float = 0.0002
    stamp_jitter_sd_s: float = 0.0005
    freeze_rate_hz: float = 1.0 / 30.0
    freeze_min_s: float = 0.05
    freeze_max_s: float = 0.5
    fifo_capacity_s: float = 0.1
    burst_spacing_s: float = 0.0002
    duplicate_prob: float = 2e-4
    backwards_prob: float = 1e-4
    backwards_max_s: float = 0.01
    clock_offset_sd_s: float = 0.020
    clock_outlier_prob: float = 0.1
    clock_outlier_max_s: float = 1.0
    clock_rate_sd_ppm: float = 20.0

    def __post_init__(self) -> None:
        for name in (
            "rate_error_sd",
            "instant_jitter_sd_s",
            "stamp_jitter_sd_s",
            "freeze_rate_hz",
            "freeze_min_s",
            "freeze_max_s",
            "fifo_capacity_s",
            "clock_offset_sd_s",
            "clock_outlier_max_s",
            "clock_rate_sd_ppm",
        ):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"TimingModel.{name} must be finite and >= 0, got {value}.")
        for name in ("duplicate_prob", "backwards_prob", "clock_outlier_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(
                    f"TimingModel.{name} must be a probability in [0, 1], got {value}."
                )
        if self.rate_error_sd >= 0.05:
            raise ValueError(
                f"TimingModel.rate_error_sd must be below 0.05, got {self.rate_error_sd}."
            )
        if self.freeze_rate_hz > 0 and not 0 < self.freeze_min_s <= self.freeze_max_s:
            raise ValueError(
                "TimingModel needs 0 < freeze_min_s <= freeze_max_s when freezes are on, got "
                f"freeze_min_s={self.freeze_min_s}, freeze_max_s={self.freeze_max_s}."
            )
        if not 1e-5 <= self.burst_spacing_s:
            raise ValueError(
                "TimingModel.burst_spacing_s must be >= 1e-5 s so 6-decimal stamps stay distinct, "
                f"got {self.burst_spacing_s}."
            )
        if self.backwards_prob > 0 and not self.backwards_max_s >= 2e-4:
            raise ValueError(
                f"TimingModel.backwards_max_s must be >= 2e-4 s, got {self.backwards_max_s}."
            )

    @classmethod
    def ideal(cls) -> TimingModel:
        """Exact nominal grid, no freezes or glitches, and a perfect clock."""
        return cls(
            rate_error_sd=0.0,
            instant_jitter_sd_s=0.0,
            stamp_jitter_sd_s=0.0,
            freeze_rate_hz=0.0,
            duplicate_prob=0.0,
            backwards_prob=0.0,
            clock_offset_sd_s=0.0,
            clock_outlier_prob=0.0,
            clock_rate_sd_ppm=0.0,
        )


@dataclass(frozen=True)
class ClockErrors:
    """A phone clock against true time: phone = true + offset_s + rate_ppm * 1e-6 * t."""

    offset_s: float = 0.0
    rate_ppm: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offset_s) and math.isfinite(self.rate_ppm)):
            raise ValueError(
                f"ClockErrors must be finite, got offset_s={self.offset_s}, "
                f"rate_ppm={self.rate_ppm}."
            )

    def phone_time_s(self, true_time_s: np.ndarray) -> np.ndarray:
        """Phone clock reading (s, relative to the recording's epoch) at true times (s)."""
        return self.offset_s + (1.0 + self.rate_ppm * 1e-6) * np.asarray(true_time_s, dtype=float)


def draw_clock_errors(rng: np.random.Generator, timing: TimingModel | None = None) -> ClockErrors:
    """Draw a phone's clock offset and rate error from the mixture in ``TimingModel``."""
    timing = TimingModel() if timing is None else timing
    if rng.random() < timing.clock_outlier_prob:
        offset_s = rng.uniform(-timing.clock_outlier_max_s, timing.clock_outlier_max_s)
    else:
        offset_s = rng.normal(0.0, timing.clock_offset_sd_s)
    rate_ppm = rng.normal(0.0, timing.clock_rate_sd_ppm)
    return ClockErrors(offset_s=float(offset_s), rate_ppm=float(rate_ppm))


# --------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Recording:
    """What one simulated phone wrote, plus the truth behind it.

    ``time_s`` (m,) are the phone's stamps in UNIX epoch seconds, in the order
    written (not evenly spaced, possibly with rare repeats or backward steps);
    ``acc_m_s2`` (m, 3) the readings in the phone frame, gravity included;
    ``true_time_s`` (m,) the true measurement instant of each row, relative to
    the truth's time axis (strictly increasing). ``freezes_s`` (k, 2) lists the
    freezes as [start, end) in true relative time; ``n_lost`` counts samples
    measured but never delivered.
    """

    time_s: np.ndarray
    acc_m_s2: np.ndarray
    true_time_s: np.ndarray
    model: PhoneModel
    start_epoch_s: float
    errors: SensorErrors
    clock: ClockErrors
    sample_period_s: float
    freezes_s: np.ndarray
    n_lost: int
    n_duplicate_stamps: int
    n_backwards_stamps: int

    @property
    def clock_offset_s(self) -> float:
        """Phone clock minus true clock at the start of the recording, s."""
        return self.clock.offset_s

    def truth_dict(self) -> dict[str, object]:
        """JSON-ready description of the drawn errors and timing, for a truth file."""
        return {
            "model": self.model.name,
            "nominal_rate_hz": self.model.rate_hz,
            "actual_rate_hz": 1.0 / self.sample_period_s,
            "start_epoch_s": self.start_epoch_s,
            "clock_offset_s": self.clock.offset_s,
            "clock_rate_ppm": self.clock.rate_ppm,
            "sensor_errors": self.errors.to_dict(),
            "noise_rms_m_s2": self.model.noise_rms_m_s2,
            "anti_alias": {
                "type": "butterworth-causal",
                "order": ANTI_ALIAS_ORDER,
                "cutoff_hz": self.model.anti_alias_cutoff_hz,
            },
            "freezes_s": self.freezes_s.tolist(),
            "n_samples": int(self.time_s.size),
            "n_lost": self.n_lost,
            "n_duplicate_stamps": self.n_duplicate_stamps,
            "n_backwards_stamps": self.n_backwards_stamps,
        }


def anti_alias_sos(model: PhoneModel, fs: float) -> np.ndarray:
    """Second-order sections of the phone's anti-alias low-pass at input rate ``fs`` (Hz).

    A causal Butterworth of order ``ANTI_ALIAS_ORDER`` with its -3 dB point at
    ``model.anti_alias_cutoff_hz``. Being causal, it delays slow motion by
    about one output sample (5.1 ms at 200 Hz, 10.3 ms at 100 Hz), as an
    on-chip filter does.
    """
    return signal.butter(ANTI_ALIAS_ORDER, model.anti_alias_cutoff_hz, fs=fs, output="sos")


def _freeze_windows(
    rng: np.random.Generator, timing: TimingModel, t0_s: float, t1_s: float
) -> np.ndarray:
    """Merged freeze intervals [start, end) inside [t0_s, t1_s], true time, s."""
    if timing.freeze_rate_hz <= 0 or t1_s <= t0_s:
        return np.zeros((0, 2))
    count = rng.poisson(timing.freeze_rate_hz * (t1_s - t0_s))
    starts = np.sort(rng.uniform(t0_s, t1_s, size=count))
    durations = np.exp(
        rng.uniform(math.log(timing.freeze_min_s), math.log(timing.freeze_max_s), size=count)
    )
    merged: list[list[float]] = []
    for start, dur in zip(starts.tolist(), durations.tolist(), strict=True):
        if merged and start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], start + dur)
        else:
            merged.append([start, start + dur])
    return np.array(merged, dtype=float).reshape(-1, 2)


def _check_truth(t_s: object, specific_force_m_s2: object, fs: float) -> tuple[np.ndarray, ...]:
    t = np.asarray(t_s, dtype=float)
    acc = np.asarray(specific_force_m_s2, dtype=float)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive sampling rate in Hz, got {fs}.")
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s must be a 1-D array of at least 2 times, got shape {t.shape}.")
    if acc.shape != (t.size, 3):
        raise ValueError(
            f"specific_force_m_s2 must have shape ({t.size}, 3) to match t_s, got {acc.shape}."
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(acc))):
        raise ValueError("t_s and specific_force_m_s2 must be finite everywhere.")
    dt = np.diff(t)
    if np.any(np.abs(dt * fs - 1.0) > 1e-3):
        raise ValueError(
            f"t_s must be evenly spaced at 1/fs = {1.0 / fs:.6g} s; "
            f"spacing ranges from {dt.min():.6g} to {dt.max():.6g} s."
        )
    return t, acc


def record_phone(
    t_s: np.ndarray,
    specific_force_m_s2: np.ndarray,
    fs: float,
    model: PhoneModel,
    rng: np.random.Generator | int,
    *,
    start_epoch_s: float,
    errors: SensorErrors | None = None,
    timing: TimingModel | None = None,
    clock: ClockErrors | None = None,
) -> Recording:
    """Record dense truth the way a phone of ``model`` would (seed Eq. 3-2, §5.2.2).

    Parameters
    ----------
    t_s : (n,) true times, s, relative, evenly spaced at 1/fs.
    specific_force_m_s2 : (n, 3) phone-frame specific force, m/s^2, gravity
        included (a phone lying flat reads +g on z).
    fs : sampling rate of the truth, Hz; at least twice the phone's rate
        (the simulator passes about 1000 Hz).
    model : the phone (``phone_model("galaxy-s7")``).
    rng : numpy Generator (or an int seed); the result is a pure function of it.
    start_epoch_s : UNIX epoch seconds of true time 0; stamps are
        ``start_epoch_s`` plus the phone's clock.
    errors : deterministic sensor errors; drawn with ``draw_sensor_errors``
        when None (pass ``SensorErrors.none()`` for a calibrated sensor).
    timing : the timing/clock model; ``TimingModel()`` defaults when None.
    clock : the phone clock's errors; drawn from ``timing`` when None.

    The truth is low-passed by the anti-alias filter, interpolated linearly at
    the phone's true measurement instants, put through ã = (1 + S) a + B + n
    with n ~ N(0, model.noise_rms_m_s2) white per axis and per sample,
    clipped at +/- range and quantised to the resolution.
    """
    t, acc = _check_truth(t_s, specific_force_m_s2, fs)
    if not math.isfinite(start_epoch_s):
        raise ValueError(f"start_epoch_s must be a finite epoch time, got {start_epoch_s}.")
    if fs < 2.0 * model.rate_hz:
        raise ValueError(
            f"fs = {fs} Hz is too low to record a {model.rate_hz} Hz phone; "
            f"give the truth at {2.0 * model.rate_hz} Hz or more."
        )
    rng = np.random.default_rng(rng)
    timing = TimingModel() if timing is None else timing
    errors = draw_sensor_errors(rng) if errors is None else errors
    clock = draw_clock_errors(rng, timing) if clock is None else clock

    # Measurement instants on the sensor's own (slightly off-nominal) grid.
    period_s = (1.0 + timing.rate_error_sd * rng.standard_normal()) / model.rate_hz
    t_first = t[0] + rng.uniform(0.0, period_s)
    n_grid = math.floor((t[-1] - t_first) / period_s) + 1
    jitter_cap_s = 0.2 * period_s
    instants = t_first + period_s * np.arange(n_grid)
    instants += np.clip(
        timing.instant_jitter_sd_s * rng.standard_normal(n_grid), -jitter_cap_s, jitter_cap_s
    )
    instants = np.clip(instants, t[0], t[-1])

    # Freezes: withhold, lose the oldest beyond the FIFO, release at the end.
    freezes = _freeze_windows(rng, timing, float(t[0]), float(t[-1]))
    available_true_s = instants.copy()
    keep = np.ones(n_grid, dtype=bool)
    for start, end in freezes:
        frozen = (instants >= start) & (instants < end)
        keep &= ~(frozen & (instants < end - timing.fifo_capacity_s))
        available_true_s[frozen] = end
    n_lost = int(n_grid - np.count_nonzero(keep))
    true_time = instants[keep]
    available_true_s = available_true_s[keep]
    in_burst = available_true_s > true_time
    m = true_time.size

    # Stamps: phone clock when the sample becomes available, then a delivery
    # queue that cannot emit faster than one sample per burst_spacing_s:
    # s_k = max(a_k, s_{k-1} + d), solved as a running maximum.
    stamp_jitter = np.clip(
        timing.stamp_jitter_sd_s * rng.standard_normal(m), -jitter_cap_s, jitter_cap_s
    )
    avail = clock.phone_time_s(available_true_s) + np.where(in_burst, 0.0, stamp_jitter)
    steps = timing.burst_spacing_s * np.arange(m)
    stamps = np.maximum.accumulate(avail - steps) + steps

    # Rare glitches, never on neighbouring rows so each one is a single step.
    u = rng.random(m)
    duplicate = u < timing.duplicate_prob
    backwards = (u >= timing.duplicate_prob) & (u < timing.duplicate_prob + timing.backwards_prob)
    duplicate[0] = backwards[0] = False
    glitch = duplicate | backwards
    isolated = glitch.copy()
    isolated[1:] &= ~glitch[:-1]
    duplicate &= isolated
    backwards &= isolated
    back_step_s = rng.uniform(1e-4, timing.backwards_max_s, size=m) if m else np.zeros(0)
    previous = np.concatenate(([0.0], stamps[:-1]))
    stamps = np.where(duplicate, previous, stamps)
    stamps = np.where(backwards, previous - back_step_s, stamps)

    # Values: anti-alias low-pass (started in steady state so gravity does
    # not ring), sampled at the true instants, then seed Eq. 3-2.
    sos = anti_alias_sos(model, fs)
    zi = signal.sosfilt_zi(sos)[:, :, np.newaxis] * acc[0]
    filtered, _ = signal.sosfilt(sos, acc, axis=0, zi=zi)
    sampled = np.column_stack([np.interp(true_time, t, filtered[:, k]) for k in range(3)])
    noise = model.noise_rms_m_s2 * rng.standard_normal((m, 3))
    measured = errors.apply(sampled) + noise
    full_scale = math.floor(model.range_m_s2 / model.resolution_m_s2) * model.resolution_m_s2
    measured = np.clip(measured, -full_scale, full_scale)
    measured = np.round(measured / model.resolution_m_s2) * model.resolution_m_s2 + 0.0

    return Recording(
        time_s=start_epoch_s + stamps,
        acc_m_s2=measured,
        true_time_s=true_time,
        model=model,
        start_epoch_s=float(start_epoch_s),
        errors=errors,
        clock=clock,
        sample_period_s=period_s,
        freezes_s=freezes,
        n_lost=n_lost,
        n_duplicate_stamps=int(np.count_nonzero(duplicate)),
        n_backwards_stamps=int(np.count_nonzero(backwards)),
    )


def write_contract_csv(path: str | os.PathLike[str], recording: Recording) -> None:
    """Write a recording as a contract §1 CSV (header, then one row per sample).

    Stamps carry 6 decimals (1 us); accelerations 9 significant digits, far
    finer than any catalogue resolution, so quantised values read back as
    multiples of the resolution.
    """
    time_s = np.asarray(recording.time_s, dtype=float)
    acc = np.asarray(recording.acc_m_s2, dtype=float)
    if acc.shape != (time_s.size, 3):
        raise ValueError(f"Recording acc_m_s2 must have shape ({time_s.size}, 3), got {acc.shape}.")
    rows = zip(time_s.tolist(), *(acc[:, k].tolist() for k in range(3)), strict=True)
    body = "".join(f"{ts:.6f},{ax:.9g},{ay:.9g},{az:.9g}\n" for ts, ax, ay, az in rows)
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write(CSV_HEADER + "\n")
        f.write(body)
