"""Denoising RMSE of MODWPT, MODWT and Butterworth on simulated phone records (seed Fig. 3-7).

Run: ``.venv/bin/python -m bench.denoise [--seeds N] [--pga-g A] [--ground-motions DIR]
[--out-dir DIR]``.

Each record is a phone lying on a shaking surface: a stochastic Clough-Penzien ground motion
(``clients.sim.groundmotion.stochastic_ground_motion``, 30 s, PGA ``--pga-g``, seeds 0..N-1)
with 10 s of stillness before and after, at 1000 Hz, drives the SSDFM phone model
(``clients.sim.friction.simulate_ssdfm``) in the seed's two contacts (seed §3.6.1):

- sliding-dominant: bare phone on the surface, mu_s 0.216 / mu_k 0.164;
- sticking-dominant: phone in its shell, mu_s 0.362 / mu_k 0.273.

When ``--ground-motions`` holds the seed's two records (FEMA P-695 RSN1602 DUZCE/BOL000 for the
sliding case, RSN1111 KOBE/NIS000 for the sticking case) they are run too, at their recorded
PGA. The phone's absolute horizontal acceleration is recorded as a Samsung Galaxy S7
(``clients.sim.sensor.record_phone``: 200 Hz, 80 Hz causal anti-alias, white noise of
10.3 mg RMS from seed Table 4-1, 0.6 mm/s^2 quantisation) with a calibrated sensor (scale and
bias are the calibration step's job, and a constant bias would swamp every RMSE) and ideal
timing (even sampling; resampling is another step). The x axis is denoised.

RMSE (m/s^2) over the 30 s of shaking against two references:

- "vs truth": the phone's true acceleration at its measurement instants, the seed's Optotrak
  comparison. It includes what no denoiser can undo: the anti-alias filter's ~5 ms lag and its
  loss of content above 80 Hz, which is most of the raw record's error;
- "vs noise-free": the same recording with the noise switched off (same instants, filter and
  quantisation): what denoising is for, removing the noise and nothing else.

Methods: raw; MODWPT with the library defaults (db4, level 4, hard, 2.5 sigma, 0-12.5 Hz kept)
and sigma from the pre-event stillness (as the chain passes it), the same with sigma estimated
from the data (MAD), and with the universal threshold; MODWT with the same rule; zero-phase
order-4 Butterworth low-passes at 12.5, 25 and 40 Hz. The seed's MODWPT RMSEs (0.2320 sliding,
0.3832 sticking; measured phones against Optotrak) are shown for scale, not as a target: its
reference, phones and records differ. Writes ``denoise.md`` and ``denoise.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bench.paths import DEFAULT_GROUND_MOTIONS, RESULTS_DIR
from clients.sim.friction import Contact, simulate_ssdfm
from clients.sim.groundmotion import (
    GroundMotion,
    pad_quiet,
    read_ground_motion,
    resample,
    stochastic_ground_motion,
)
from clients.sim.sensor import SensorErrors, TimingModel, phone_model, record_phone
from pipeline.denoise import denoise_modwpt, denoise_modwt, lowpass_butterworth
from pipeline.units import G_TO_M_S2, STANDARD_GRAVITY_M_S2

FS_TRUTH = 1000.0
QUIET_S = 10.0
SHAKING_S = 30.0
PHONE = phone_model("galaxy-s7")
START_EPOCH_S = 1_700_000_000.0

CASES = {
    "sliding-dominant": (Contact(mu_s=0.216, mu_k=0.164), "RSN1602_DUZCE_BOL000.txt"),
    "sticking-dominant": (Contact(mu_s=0.362, mu_k=0.273), "RSN1111_KOBE_NIS000.txt"),
}
SEED_MODWPT_RMSE = {"sliding-dominant": 0.2320, "sticking-dominant": 0.3832}  # seed Fig. 3-7


@dataclass
class Record:
    """One simulated phone record: noisy reading, noise-free reading, truth, at 200 Hz."""

    label: str
    noisy: np.ndarray
    clean: np.ndarray
    truth: np.ndarray
    shaking: slice
    sliding_fraction: float
    pre_event_sigma_m_s2: float


def simulate_record(motion: GroundMotion, contact: Contact, seed: int, label: str) -> Record:
    padded = pad_quiet(motion, before_s=QUIET_S, after_s=QUIET_S)
    acc = padded.values
    response = simulate_ssdfm(acc, FS_TRUTH, contact)
    t_s = np.arange(acc.size) / FS_TRUTH
    force = np.column_stack(
        [response.acc_m_s2[:, 0], response.acc_m_s2[:, 1], np.full(t_s.size, STANDARD_GRAVITY_M_S2)]
    )
    options = dict(
        start_epoch_s=START_EPOCH_S, errors=SensorErrors.none(), timing=TimingModel.ideal()
    )
    noisy = record_phone(t_s, force, FS_TRUTH, PHONE, seed, **options)
    silent = dataclasses.replace(PHONE, noise_mean_square_mg2=0.0)
    clean = record_phone(t_s, force, FS_TRUTH, silent, seed, **options)
    if not np.array_equal(noisy.true_time_s, clean.true_time_s):
        raise RuntimeError("noise-free and noisy recordings drew different sample instants")
    t_phone = noisy.true_time_s
    truth = np.interp(t_phone, t_s, response.acc_m_s2[:, 0])
    shaking = (t_phone >= QUIET_S) & (t_phone < padded.duration_s - QUIET_S)
    first, last = np.flatnonzero(shaking)[[0, -1]]
    quiet = t_phone < QUIET_S - 1.0
    return Record(
        label=label,
        noisy=noisy.acc_m_s2[:, 0],
        clean=clean.acc_m_s2[:, 0],
        truth=truth,
        shaking=slice(int(first), int(last) + 1),
        sliding_fraction=response.sliding_fraction,
        pre_event_sigma_m_s2=float(np.std(noisy.acc_m_s2[quiet, 0])),
    )


Method = Callable[[Record], np.ndarray]
FS = PHONE.rate_hz
METHODS: dict[str, Method] = {
    "raw (no denoising)": lambda r: r.noisy,
    "MODWPT (default, sigma pre-event)": lambda r: denoise_modwpt(
        r.noisy, FS, noise_sigma_m_s2=r.pre_event_sigma_m_s2
    ),
    "MODWPT (default, sigma by MAD)": lambda r: denoise_modwpt(r.noisy, FS),
    "MODWPT (universal threshold)": lambda r: denoise_modwpt(
        r.noisy, FS, noise_sigma_m_s2=r.pre_event_sigma_m_s2, threshold_sigmas=None
    ),
    "MODWT (default, sigma pre-event)": lambda r: denoise_modwt(
        r.noisy, FS, noise_sigma_m_s2=r.pre_event_sigma_m_s2
    ),
    "MODWT (universal threshold)": lambda r: denoise_modwt(
        r.noisy, FS, noise_sigma_m_s2=r.pre_event_sigma_m_s2, threshold_sigmas=None
    ),
    "Butterworth 12.5 Hz": lambda r: lowpass_butterworth(r.noisy, FS, cutoff_hz=12.5),
    "Butterworth 25 Hz": lambda r: lowpass_butterworth(r.noisy, FS, cutoff_hz=25.0),
    "Butterworth 40 Hz": lambda r: lowpass_butterworth(r.noisy, FS, cutoff_hz=40.0),
}


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def score(records: list[Record]) -> dict[str, tuple[float, float]]:
    """Mean (vs truth, vs noise-free) RMSE of every method over ``records``."""
    out = {}
    for name, method in METHODS.items():
        pairs = []
        for r in records:
            y = method(r)[r.shaking]
            pairs.append((rmse(y, r.truth[r.shaking]), rmse(y, r.clean[r.shaking])))
        out[name] = tuple(np.mean(pairs, axis=0).tolist())
    return out


def build_records(args: argparse.Namespace) -> dict[str, dict[str, list[Record]]]:
    """{case: {"stochastic": [...], "PEER": [...]}}."""
    records: dict[str, dict[str, list[Record]]] = {}
    for case, (contact, peer_file) in CASES.items():
        stochastic = [
            simulate_record(
                stochastic_ground_motion(
                    duration_s=SHAKING_S, fs=FS_TRUTH, pga_m_s2=args.pga_g * G_TO_M_S2, seed=seed
                ),
                contact,
                seed=1000 + seed,
                label=f"stochastic seed {seed}",
            )
            for seed in range(args.seeds)
        ]
        records[case] = {"stochastic": stochastic, "PEER": []}
        path = args.ground_motions / "p695_far_field" / peer_file
        if path.is_file():
            motion = resample(read_ground_motion(path), FS_TRUTH)
            records[case]["PEER"].append(simulate_record(motion, contact, 7, motion.name))
        else:
            print(f"note: {path} not found; the PEER rows are left out")
    return records


def markdown(records, scores, args) -> str:
    groups = [
        (case, kind) for case in CASES for kind in ("stochastic", "PEER") if records[case][kind]
    ]
    head = [f"{case}, {kind}" for case, kind in groups]
    lines = [
        "# Denoising RMSE on simulated Galaxy S7 records (seed Fig. 3-7)",
        "",
        f"Command: `python -m bench.denoise --seeds {args.seeds} --pga-g {args.pga_g}`. "
        "RMSE in m/s^2 over the shaking, x axis, 200 Hz; stochastic columns are means over "
        f"{args.seeds} records of PGA {args.pga_g} g; PEER columns are the seed's records "
        "(DUZCE/BOL000 sliding, KOBE/NIS000 sticking) at recorded PGA.",
        "",
        "Each cell: **vs truth** (true phone acceleration) / vs noise-free phone record.",
        "",
        "| method | " + " | ".join(head) + " |",
        "|---|" + "---|" * len(head),
    ]
    for name in METHODS:
        cells = [f"{scores[g][name][0]:.4f} / {scores[g][name][1]:.4f}" for g in groups]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    seed_cells = [f"{SEED_MODWPT_RMSE[case]:.4f} (measured)" for case, _ in groups]
    lines.append("| seed MODWPT (Fig. 3-7) | " + " | ".join(seed_cells) + " |")
    frac = [f"{np.mean([r.sliding_fraction for r in records[c][k]]):.3f}" for c, k in groups]
    lines.append("| sliding fraction of samples | " + " | ".join(frac) + " |")
    return "\n".join(lines) + "\n"


def plot(records, scores, path: Path) -> None:
    cases = list(CASES)
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    names = list(METHODS)
    y = np.arange(len(names))
    for col, case in enumerate(cases):
        ax = axes[0, col]
        s = scores[(case, "stochastic")]
        ax.barh(y - 0.2, [s[n][0] for n in names], 0.4, label="vs truth")
        ax.barh(y + 0.2, [s[n][1] for n in names], 0.4, label="vs noise-free record")
        ax.axvline(SEED_MODWPT_RMSE[case], color="k", ls="--", lw=1, label="seed MODWPT")
        ax.set_yticks(y, names if col == 0 else [""] * len(names), fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("RMSE (m/s$^2$)")
        ax.set_title(f"{case} (stochastic, mean)")
        ax.legend(fontsize=8, loc="lower right")
        # A slip episode: the 1 s around the first sample with the largest truth jump.
        r = records[case]["stochastic"][0]
        k = r.shaking.start + int(np.argmax(np.abs(np.diff(r.truth[r.shaking]))))
        win = slice(max(k - 100, 0), k + 100)
        t = np.arange(win.start, win.stop) / FS
        ax = axes[1, col]
        ax.plot(t, r.noisy[win], color="0.75", lw=0.8, label="phone (noisy)")
        ax.plot(t, r.truth[win], "k", lw=1.2, label="truth")
        ax.plot(t, METHODS["MODWPT (default, sigma pre-event)"](r)[win], "C3", lw=1, label="MODWPT")
        ax.plot(t, METHODS["MODWT (default, sigma pre-event)"](r)[win], "C2", lw=0.8, label="MODWT")
        ax.plot(t, METHODS["Butterworth 12.5 Hz"](r)[win], "C0", lw=1, label="Butterworth 12.5 Hz")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("x acceleration (m/s$^2$)")
        ax.set_title(f"{case}: 1 s around a stick/slip jump")
        ax.legend(fontsize=7, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.13))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4, help="stochastic records per case")
    parser.add_argument("--pga-g", type=float, default=0.8, help="stochastic PGA, g")
    parser.add_argument("--ground-motions", type=Path, default=DEFAULT_GROUND_MOTIONS)
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = parser.parse_args(argv)
    if args.seeds < 1 or not args.pga_g > 0:
        raise ValueError(f"--seeds must be >= 1 and --pga-g > 0, got {args.seeds}, {args.pga_g}.")
    records = build_records(args)
    scores = {
        (case, kind): score(recs)
        for case, groups in records.items()
        for kind, recs in groups.items()
        if recs
    }
    table = markdown(records, scores, args)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "denoise.md").write_text(table, encoding="utf-8")
    plot(records, scores, args.out_dir / "denoise.png")
    print(table)


if __name__ == "__main__":
    main()
