"""Bench of step 2, synchronisation (seed §5.2.2, Figs. 5-4 and 5-5).

1. Warping amount W = K/(n+m) (seed Eq. 5-1) of DTW, DDTW, ADTW and MDTW
   aligning a sinusoid with the same sinusoid plus white noise (Fig. 5-4):
   the ideal is the diagonal, W = 0.5.
2. A simulated phone (Galaxy S7 sensor model, jitter, freezes and catch-up
   bursts, a clock offset) against its true floor motion (Fig. 5-5): after a
   cross-correlation shift, each DTW variant maps the phone onto the truth's
   time axis; the RMSE against the truth and the timing error of the path
   (against the true measurement instants) are reported.
3. Wall time of each method on two 12,000-sample records with w = 200.

Run: ``.venv/bin/python -m bench.sync`` (writes bench/results/sync.md/.png).
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy import signal

from bench.paths import DEFAULT_GROUND_MOTIONS, RESULTS_DIR
from clients.sim.building import shear_building, simulate_building
from clients.sim.groundmotion import stochastic_ground_motion
from clients.sim.sensor import ClockErrors, TimingModel, phone_model, record_phone
from pipeline.seedrepro import dtw as seed_dtw
from pipeline.timebase import correlation
from pipeline.units import STANDARD_GRAVITY_M_S2

METHODS = seed_dtw.DTW_METHODS


def warping_vs_noise(noise_levels, n=1000, seeds=5):
    """W of each method for sin vs sin + noise (noise sd relative to amplitude 1)."""
    t = np.arange(n)
    clean = np.sin(2 * np.pi * t / 200.0)
    out = {m: [] for m in METHODS}
    for level in noise_levels:
        for m in METHODS:
            values = []
            for seed in range(seeds):
                noisy = clean + level * np.random.default_rng(seed).standard_normal(n)
                values.append(seed_dtw.dtw(clean, noisy, method=m).warping_amount)
            out[m].append(float(np.mean(values)))
    return out


def _uniform(rec, fs, n):
    """Phone samples on a uniform grid of its own clock (NaN in gaps) + true time of each."""
    stamps = rec.time_s - rec.start_epoch_s
    order = np.argsort(stamps, kind="stable")
    stamps, acc, true = stamps[order], rec.acc_m_s2[order, 0], rec.true_time_s[order]
    keep = np.concatenate(([True], np.diff(stamps) > 0))
    stamps, acc, true = stamps[keep], acc[keep], true[keep]
    grid = np.arange(n) / fs
    out = np.interp(grid, stamps, acc, left=np.nan, right=np.nan)
    k = np.clip(np.searchsorted(stamps, grid), 1, stamps.size - 1)
    out[stamps[k] - stamps[k - 1] > 2.5 / fs] = np.nan
    return out, np.interp(grid, stamps, true)


def phone_vs_truth(seeds, window_samples=100):
    """RMSE (m/s^2) and timing error (samples) after xcorr + each DTW variant."""
    fs_sim, fs = 1000.0, 200.0
    building = shear_building([4.0] * 4, first_period_s=1.0)
    timing = TimingModel(freeze_rate_hz=0.2, freeze_max_s=0.5)  # a phone that freezes often
    rows = {k: {"rmse": [], "timing": []} for k in ("xcorr only", *METHODS)}
    example = None
    for seed in seeds:
        motion = stochastic_ground_motion(duration_s=30.0, fs=fs_sim, seed=seed, pga_m_s2=2.0)
        ground = np.concatenate([np.zeros(5000), motion.values, np.zeros(5000)])
        resp = simulate_building(building, ground, fs_sim)
        t = resp.t_s
        floor_acc = resp.floor_acc_m_s2[:, 2]
        force = np.column_stack(
            [floor_acc, np.zeros(t.size), np.full(t.size, STANDARD_GRAVITY_M_S2)]
        )
        rng = np.random.default_rng(seed)
        clock = ClockErrors(offset_s=0.15, rate_ppm=20.0)
        rec = record_phone(t, force, fs_sim, phone_model("galaxy-s7"), rng, start_epoch_s=0.0,
                           timing=timing, clock=clock)  # fmt: skip
        n = int((t[-1] - 0.5) * fs)
        phone, true_time = _uniform(rec, fs, n)
        # The truth as an ideal 200 Hz sensor would see it (same anti-alias band).
        sos = signal.butter(4, 80.0, fs=fs_sim, output="sos")
        truth = np.interp(np.arange(n) / fs, t, signal.sosfiltfilt(sos, floor_acc))
        phone = phone - np.nanmedian(phone[: int(4 * fs)])  # remove the bias
        lag = correlation.xcorr_lag(truth, phone, fs=fs, max_lag_s=1.0, band_hz=(0.2, 20.0))
        shifted = correlation.shift(phone, lag.lag_s, fs=fs)
        shifted_true = correlation.shift(true_time, lag.lag_s, fs=fs) * fs
        strong = slice(int(6 * fs), int(30 * fs))
        ok = np.isfinite(shifted)
        sel = np.zeros(n, bool)
        sel[strong] = True
        sel &= ok
        rows["xcorr only"]["rmse"].append(np.sqrt(np.mean((shifted[sel] - truth[sel]) ** 2)))
        rows["xcorr only"]["timing"].append(np.mean(np.abs(shifted_true[sel] - np.arange(n)[sel])))
        for m in METHODS:
            path = seed_dtw.dtw(truth, shifted, method=m, window_samples=window_samples)
            back = seed_dtw.warp_to(truth, shifted, path)
            good = sel & np.isfinite(back)
            rows[m]["rmse"].append(np.sqrt(np.mean((back[good] - truth[good]) ** 2)))
            # Timing: the true instant (truth's sample index) of the phone samples matched to i.
            matched_true = np.bincount(path.i, weights=np.nan_to_num(shifted_true[path.j]),
                                       minlength=n) / np.bincount(path.i, minlength=n)  # fmt: skip
            rows[m]["timing"].append(np.mean(np.abs(matched_true[good] - np.arange(n)[good])))
            if example is None and m == "mdtw":
                example = (path, shifted_true, n)
    return rows, example


def timing_12000(window_samples=200, repeats=3):
    rng = np.random.default_rng(0)
    sos = signal.butter(4, 0.1, output="sos")
    x = signal.sosfiltfilt(sos, rng.standard_normal(12_000))
    y = np.interp(np.arange(12_000) * 0.995, np.arange(12_000), x) + 0.01 * rng.standard_normal(
        12_000
    )
    out = {}
    for m in METHODS:
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            seed_dtw.dtw(x, y, method=m, window_samples=window_samples)
            best = min(best, time.perf_counter() - t0)
        out[m] = best
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--ground-motions",
        default=str(DEFAULT_GROUND_MOTIONS),
        help="PEER records (unused: this bench uses stochastic motions)",
    )
    parser.add_argument("--seeds", type=int, default=4)
    args = parser.parse_args(argv)

    noise_levels = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5]
    w_noise = warping_vs_noise(noise_levels)
    rows, example = phone_vs_truth(range(1, args.seeds + 1))
    times = timing_12000()
    has_dtai = importlib.util.find_spec("dtaidistance") is not None

    lines = ["# Step 2, synchronisation (seed §5.2.2)", ""]
    lines += [
        "## Warping amount W = K/(n+m) (seed Eq. 5-1, Fig. 5-4)",
        "",
        "sin(2 pi t/200), n = m = 1000, vs the same plus white noise of sd sigma "
        "(amplitude 1); no band; mean of 5 noise draws. Ideal: 0.5.",
        "",
        "| sigma | " + " | ".join(m.upper() for m in METHODS) + " |",
        "|---|" + "---|" * len(METHODS),
    ]
    for k, level in enumerate(noise_levels):
        lines.append(
            f"| {level:.2f} | " + " | ".join(f"{w_noise[m][k]:.3f}" for m in METHODS) + " |"
        )
    lines += [
        "",
        "## Simulated phone vs its truth (seed Fig. 5-5)",
        "",
        f"Galaxy S7 model on floor 2 of a 4-story shear building (T1 = 1 s), stochastic motion "
        f"PGA 2 m/s^2, seeds 1-{args.seeds}; freezes at 0.2 /s (0.05-0.5 s, catch-up bursts), "
        "clock offset 0.15 s, 20 ppm. Phone resampled on its own clock at 200 Hz (NaN in gaps); "
        "cross-correlation shift, then each DTW variant (w = 100 samples = 0.5 s) onto the "
        "truth's axis. RMSE over 6-30 s, m/s^2 (the phone's own noise is 0.10 m/s^2 rms); "
        "timing = mean |true instant of the matched phone samples - reference instant|, "
        "samples (1 sample = 5 ms). Resampling onto the grid averages neighbours, which "
        "lowers the white noise to about 0.08 m/s^2: an RMSE below that means the warp "
        "fits noise (DTW can match any sample in its band), so read the timing column.",
        "",
        "| alignment | RMSE m/s^2 | timing error, samples |",
        "|---|---|---|",
    ]
    for key, r in rows.items():
        lines.append(f"| {key} | {np.mean(r['rmse']):.4f} | {np.mean(r['timing']):.2f} |")
    lines += [
        "",
        "## Time of one banded DTW, two 12,000-sample records, w = 200 (numba-compiled)",
        "",
        "| method | " + " | ".join(m.upper() for m in METHODS) + " |",
        "|---|" + "---|" * len(METHODS),
        "| best of 3, s | " + " | ".join(f"{times[m]:.2f}" for m in METHODS) + " |",
        "",
    ]
    if not has_dtai:
        lines += [
            "dtaidistance is not installed: the comparison against its DTW "
            "(path and speed) needs it as a bench dependency.",
            "",
        ]
    table = "\n".join(lines)
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / "sync.md").write_text(table, encoding="utf-8")

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for m in METHODS:
        axes[0].plot(noise_levels, w_noise[m], marker="o", label=m.upper())
    axes[0].axhline(0.5, color="k", lw=0.8, ls=":")
    axes[0].set_xlabel("noise sd / amplitude")
    axes[0].set_ylabel("W = K/(n+m)")
    axes[0].set_title("Warping amount, sinusoid vs noisy copy")
    axes[0].legend()
    keys = list(rows)
    axes[1].bar(keys, [np.mean(rows[k]["rmse"]) for k in keys], color="tab:blue")
    axes[1].set_ylabel("RMSE vs truth, m/s^2")
    axes[1].set_title("Simulated phone after alignment")
    ax2 = axes[1].twinx()
    ax2.plot(keys, [np.mean(rows[k]["timing"]) for k in keys], "o-", color="tab:red")
    ax2.set_ylabel("timing error, samples", color="tab:red")
    path, true_idx, _ = example
    axes[2].plot(path.i / 200.0, (true_idx[path.j] - path.i) / 200.0 * 1000, lw=0.7)
    axes[2].set_xlabel("reference time, s")
    axes[2].set_ylabel("MDTW timing error, ms")
    axes[2].set_title("MDTW path vs true instants (seed 1)")
    fig.tight_layout()
    fig.savefig(RESULTS_DIR / "sync.png", dpi=110)
    print(table)


if __name__ == "__main__":
    main()
