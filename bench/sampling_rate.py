"""RMS position error of double-integrated stationary noise vs sampling rate.

Seed §3.3.2 and Fig. 3-1, after Thong et al. (2002): a stationary Galaxy S5
is double-integrated over 3.0 s; how does the RMS position error depend on
the sampling rate, for anti-alias cut-offs of 50, 100 and 200 Hz?

Noise model. The accelerometer's noise is white with a fixed one-sided
density G0 (m/s^2)^2/Hz, a property of the sensor; G0 is set so that the
Galaxy S5 as catalogued (seed Table 4-1: RMS sqrt(416.16) mg = 0.200 m/s^2,
100 Hz, white up to its 50 Hz Nyquist) shows its measured RMS:
G0 = sigma^2 / 50 Hz. That noise is made at a 40 kHz base rate (continuous
time for these purposes), low-passed by a 4th-order Butterworth at the
cut-off, and sampled at fs by taking every (40 kHz / fs)-th value, with no
further filtering, so rates below twice the cut-off alias. Each sampled
record is integrated twice with the trapezoidal rule from rest, and the
position at t = 3.0 s is the error. Monte-Carlo over many records is checked
against the exact Gaussian variance, w' R w, where w are the weights of the
double trapezoid and R the filtered noise's autocovariance at the sample
lags.

The other normalisation, the filtered noise's RMS fixed at 0.200 m/s^2 for
every cut-off, is reported too; it is the first scaled per cut-off.

Run: ``.venv/bin/python -m bench.sampling_rate [--trials 2000] [--seed 1]``
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from scipy import integrate, signal

from bench.paths import RESULTS_DIR
from clients.sim.sensor import phone_model

BASE_FS_HZ = 40_000.0
INTEGRATION_TIME_S = 3.0
WARMUP_S = 0.5
CUTOFFS_HZ = (50.0, 100.0, 200.0)
FILTER_ORDER = 4
MC_RATES_HZ = (50, 80, 100, 125, 160, 200, 250, 400, 500, 800, 1000, 1250, 1600, 2000)
"""Monte-Carlo sampling rates: log-spaced from 50 to 2000 Hz, each dividing 40 kHz."""


def double_trapezoid_weights(n: int, dt_s: float) -> np.ndarray:
    """Weights w with p(T) = sum_i w_i a_i for two cumulative trapezoids from rest.

    v_k = dt (a_0/2 + a_1 + ... + a_{k-1} + a_k/2), p = trapezoid of v; w is
    the transpose of that linear map applied to the last unit vector.
    """

    def adjoint(y: np.ndarray) -> np.ndarray:
        # Transpose of the cumulative trapezoid with v_0 = 0.
        tail = np.concatenate((np.cumsum(y[::-1])[::-1][1:], [0.0]))  # sum_{i>j} y_i
        out = dt_s * (0.5 * y + tail)
        out[0] = dt_s * 0.5 * y[1:].sum()
        return out

    last = np.zeros(n)
    last[-1] = 1.0
    return adjoint(adjoint(last))


def filter_sos(cutoff_hz: float) -> np.ndarray:
    return signal.butter(FILTER_ORDER, cutoff_hz, fs=BASE_FS_HZ, output="sos")


def base_autocovariance(cutoff_hz: float, base_sd: float) -> np.ndarray:
    """Autocovariance of base-rate white noise (sd ``base_sd``) after the low-pass, by lag."""
    length = round(0.5 * BASE_FS_HZ)  # the impulse response has died out well before 0.5 s
    impulse = np.zeros(length)
    impulse[0] = 1.0
    h = signal.sosfilt(filter_sos(cutoff_hz), impulse)
    acf = signal.correlate(h, h, mode="full", method="fft")[length - 1 :]
    return base_sd**2 * acf


def exact_rms_m(acov: np.ndarray, fs: float) -> float:
    """Exact RMS of p(T) for noise with base-lag autocovariance ``acov`` sampled at fs."""
    n = round(INTEGRATION_TIME_S * fs) + 1
    w = double_trapezoid_weights(n, 1.0 / fs)
    lags = np.arange(n) * (BASE_FS_HZ / fs)
    r = np.interp(lags, np.arange(acov.size), acov, right=0.0)
    ww = signal.correlate(w, w, mode="full", method="fft")[n - 1 :]
    return math.sqrt(r[0] * ww[0] + 2.0 * np.dot(r[1:], ww[1:]))


def monte_carlo_rms_m(
    base_sd: float, trials: int, rng: np.random.Generator, batch: int = 50
) -> dict[float, dict[int, float]]:
    """Monte-Carlo RMS of p(T), m, per cut-off and sampling rate (same noise for all)."""
    warm = round(WARMUP_S * BASE_FS_HZ)
    n_base = warm + round(INTEGRATION_TIME_S * BASE_FS_HZ) + 1
    sums = {fc: dict.fromkeys(MC_RATES_HZ, 0.0) for fc in CUTOFFS_HZ}
    done = 0
    while done < trials:
        k = min(batch, trials - done)
        white = base_sd * rng.standard_normal((k, n_base))
        for fc in CUTOFFS_HZ:
            filtered = signal.sosfilt(filter_sos(fc), white, axis=-1)[:, warm:]
            for fs in MC_RATES_HZ:
                step = round(BASE_FS_HZ / fs)
                a = filtered[:, ::step]
                v = integrate.cumulative_trapezoid(a, dx=1.0 / fs, axis=-1, initial=0.0)
                p = integrate.trapezoid(v, dx=1.0 / fs, axis=-1)
                sums[fc][fs] += float(np.sum(p**2))
        done += k
    return {fc: {fs: math.sqrt(s / trials) for fs, s in row.items()} for fc, row in sums.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=2000, help="Monte-Carlo records")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = parser.parse_args(argv)
    if args.trials < 10:
        raise ValueError(f"--trials must be at least 10, got {args.trials}.")

    s5 = phone_model("galaxy-s5")
    sigma = s5.noise_rms_m_s2
    density = sigma**2 / (s5.rate_hz / 2.0)  # one-sided G0, (m/s^2)^2/Hz
    base_sd = math.sqrt(density * BASE_FS_HZ / 2.0)
    floor_m = math.sqrt(density * INTEGRATION_TIME_S**3 / 6.0)  # continuous white limit

    # Self-check of the weights against scipy's integrators.
    probe = np.random.default_rng(0).standard_normal(301)
    v = integrate.cumulative_trapezoid(probe, dx=0.01, initial=0.0)
    by_weights = double_trapezoid_weights(301, 0.01) @ probe
    if abs(by_weights - integrate.trapezoid(v, dx=0.01)) > 1e-12:
        raise RuntimeError("double_trapezoid_weights disagrees with scipy's trapezoids.")

    started = time.perf_counter()
    acovs = {fc: base_autocovariance(fc, base_sd) for fc in CUTOFFS_HZ}
    filtered_rms = {fc: math.sqrt(acovs[fc][0]) for fc in CUTOFFS_HZ}
    to_fixed_rms = {fc: sigma / filtered_rms[fc] for fc in CUTOFFS_HZ}
    dense_rates = np.geomspace(50.0, 2000.0, 60)
    exact = {fc: {fs: exact_rms_m(acovs[fc], fs) for fs in MC_RATES_HZ} for fc in CUTOFFS_HZ}
    exact_dense = {fc: np.array([exact_rms_m(acovs[fc], f) for f in dense_rates]) for fc in acovs}
    mc = monte_carlo_rms_m(base_sd, args.trials, np.random.default_rng(args.seed))
    elapsed_s = time.perf_counter() - started

    mc_rel_sd = 1.0 / math.sqrt(2.0 * args.trials)
    worst = max(abs(mc[fc][fs] / exact[fc][fs] - 1.0) for fc in CUTOFFS_HZ for fs in MC_RATES_HZ)

    def mm(x: float) -> str:
        return f"{1000.0 * x:.1f}"

    lines = [
        "# RMS position error of double-integrated stationary noise vs sampling rate",
        "",
        "Seed §3.3.2 / Fig. 3-1 (after Thong et al. 2002), Galaxy S5 noise, integration time "
        f"{INTEGRATION_TIME_S} s, trapezoidal double integration from rest, error = position "
        f"at {INTEGRATION_TIME_S} s. Command: `.venv/bin/python -m bench.sampling_rate "
        f"--trials {args.trials} --seed {args.seed}` ({elapsed_s:.0f} s on this machine's CPU).",
        "",
        "Noise model: white with a fixed one-sided density G0 = sigma^2 / 50 Hz = "
        f"{density:.3g} (m/s^2)^2/Hz ({math.sqrt(density) * 1e3:.1f} mm/s^2/sqrt(Hz)), i.e. the "
        f"S5's catalogue RMS sigma = {sigma:.3f} m/s^2 (sqrt(416.16) mg, seed Table 4-1) seen "
        f"white up to its 50 Hz Nyquist. Made at {BASE_FS_HZ / 1000:.0f} kHz, low-passed by a "
        f"{FILTER_ORDER}th-order Butterworth at the cut-off, then sampled at fs by decimation "
        "without further filtering (so fs below twice the cut-off aliases). "
        f"Monte-Carlo over {args.trials} records (relative standard error of an RMS about "
        f"{100 * mc_rel_sd:.1f} %) agrees with the exact Gaussian variance w'Rw to within "
        f"{100 * worst:.1f} % at every point. Continuous-time white limit sqrt(G0 T^3 / 6) = "
        f"{mm(floor_m)} mm.",
        "",
        "## Fixed noise density (the sensor's property): RMS position error, mm",
        "",
        "| fs (Hz) | fc = 50 Hz MC | exact | fc = 100 Hz MC | exact | fc = 200 Hz MC | exact |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for fs in MC_RATES_HZ:
        cells = " | ".join(f"{mm(mc[fc][fs])} | {mm(exact[fc][fs])}" for fc in CUTOFFS_HZ)
        lines.append(f"| {fs} | {cells} |")
    lines += [
        "",
        "## Filtered RMS fixed at sigma for every cut-off (for contrast): exact, mm",
        "",
        "Filtered RMS under the fixed density: "
        + ", ".join(f"fc {fc:.0f} Hz: {filtered_rms[fc]:.3f} m/s^2" for fc in CUTOFFS_HZ)
        + "; this table rescales each cut-off to sigma = "
        f"{sigma:.3f} m/s^2.",
        "",
        "| fs (Hz) | fc = 50 Hz | fc = 100 Hz | fc = 200 Hz |",
        "| ---: | ---: | ---: | ---: |",
    ]
    for fs in MC_RATES_HZ:
        cells = " | ".join(mm(to_fixed_rms[fc] * exact[fc][fs]) for fc in CUTOFFS_HZ)
        lines.append(f"| {fs} | {cells} |")

    def drop(fc: float, lo: int, hi: int) -> str:
        return f"{round(100 * (1 - exact[fc][hi] / exact[fc][lo]), 1) + 0.0:.1f} %"

    lines += [
        "",
        "## Reading the curves",
        "",
        "- Below about twice the cut-off the samples are nearly uncorrelated, and the double "
        "sum of n independent samples grows like sigma_f sqrt(dt T^3 / 3), so the error falls "
        "as 1/sqrt(fs). Once fs is well above twice the cut-off the samples are strongly "
        "correlated, the sum converges to the continuous double integral, and the error "
        f"flattens at sqrt(G0 T^3 / 6) = {mm(floor_m)} mm whatever the cut-off (the low-pass has "
        "unit gain at the low frequencies that double integration amplifies).",
        "- Going from 1000 Hz to 2000 Hz lowers the error by "
        + ", ".join(f"{drop(fc, 1000, 2000)} (fc {fc:.0f} Hz)" for fc in CUTOFFS_HZ)
        + "; from 200 Hz to 1000 Hz by "
        + ", ".join(f"{drop(fc, 200, 1000)} (fc {fc:.0f} Hz)" for fc in CUTOFFS_HZ)
        + ". So yes: beyond about 1000 Hz there is little left to gain, as the seed found; in "
        "this model the knee is sharper and earlier, at about twice the cut-off (100, 200 and "
        "400 Hz), because a record sampled at 2 x ENBW already carries the full noise density.",
        "- With a fixed noise density a lower cut-off passes less noise power "
        "(sigma_f^2 = G0 x ENBW), so at any rate where aliasing matters it gives a smaller "
        "error, and the three curves meet at high rates: the ordering of seed Fig. 3-1. The "
        "seed credits the stronger correlation between samples; correlation alone (at a "
        "fixed RMS) raises the error, so it is the smaller noise power that lowers it. If "
        "instead the filtered RMS is held fixed for every cut-off (second table), "
        "the ordering reverses at high rates (a lower cut-off concentrates the same power at "
        "the low frequencies, which double integration amplifies), so the seed's finding "
        "implies the density, not the RMS, was held fixed.",
        "- For phones: the seed concludes 200 Hz phones are not good enough, which holds when "
        "the anti-alias cut-off sits well above Nyquist (fc = 200 Hz column). A phone whose "
        "on-chip filter is at about 0.4 x its rate (the model in clients/sim/sensor.py: 40 Hz "
        "for the S5) samples at 2.5 x the cut-off and is already at the continuous limit; "
        "there the remedy is a lower noise density or a shorter integration, not a faster rate.",
        "- Scale: the error is linear in sigma. All numbers use Table 4-1 read as mg^2; "
        "seed Table 3-1 measured sigma = 0.021-0.033 m/s^2 for the same S5, about ten times "
        "less, which would divide every number here by about ten.",
    ]
    text = "\n".join(lines) + "\n"
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "sampling_rate.md").write_text(text, encoding="utf-8")
    print(text)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    colours = dict(zip(CUTOFFS_HZ, ("tab:blue", "tab:orange", "tab:green"), strict=True))
    for ax, fixed_rms in zip(axes, (False, True), strict=True):
        for fc in CUTOFFS_HZ:
            k = to_fixed_rms[fc] if fixed_rms else 1.0
            ax.loglog(
                dense_rates,
                1e3 * k * exact_dense[fc],
                color=colours[fc],
                label=f"fc = {fc:.0f} Hz (exact)",
            )
            if not fixed_rms:
                ax.loglog(
                    MC_RATES_HZ,
                    [1e3 * mc[fc][f] for f in MC_RATES_HZ],
                    "o",
                    color=colours[fc],
                    ms=4,
                    label=f"fc = {fc:.0f} Hz (Monte-Carlo)",
                )
        if not fixed_rms:
            ax.axhline(1e3 * floor_m, color="grey", ls="--", lw=1, label="continuous limit")
        ax.set_xlabel("sampling rate (Hz)")
        ax.set_title("filtered RMS fixed" if fixed_rms else "noise density fixed (Galaxy S5)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel(f"RMS position error at {INTEGRATION_TIME_S:.0f} s (mm)")
    fig.tight_layout()
    fig.savefig(args.out_dir / "sampling_rate.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
