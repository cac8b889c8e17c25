"""Sticking-velocity error of SSDFM and LuGre on random 2-D cosine bases (seed §2.2.3).

Run: ``.venv/bin/python -m bench.friction_models [--cases N] [--seed S] [--out DIR]``.

Each case is a base moving with velocity ``V_i cos(omega_i t)`` on each horizontal axis, V_i
uniform in 0.1-3 m/s and omega_i uniform in 0.2 pi-3 pi rad/s (seed §2.2), under a 1 kg block
with mu_s = 0.45, mu_k = 0.4, K = 50,000 N/m, C = 191 N s/m, sampled every 0.1 ms. The block starts
moving with the base. The seed's error is "the deviation of the block's velocity from the
base's at the first slip-to-stick transition", normalised by the base velocity amplitude.

This bench makes the transition instant independent of either model: the exact rigid-Coulomb
solution (stick while |a| <= mu_s g, Coulomb sliding otherwise) is integrated with scipy's DOP853
at tight tolerance from the analytic base motion, which gives the first stop time t*. Each
model is then run on samples placed so that t* is a sample instant, and

- error "at t*":  |v_rel(t*)| / max(V_x, V_y), how far the model's block is from rest on the
  base when the exact block comes to rest;
- error "t* +/- 10 ms": the largest deviation of the model's relative velocity from the exact
  one within 10 ms either side of t* (cut at the next exact slip onset), normalised the same
  way; it is symmetric in early and late stops and includes the first moments of sticking.

Both are fitted with a two-parameter Weibull law (e0 = 0) as the seed does: median ranks
(Bernard), a straight line through ln ln(1/R) against ln e, theta from its zero crossing, b its
slope. The script also times SSDFM on 100 s records at 1000 Hz (the scenario generator's use).
Writes ``friction_models.md`` and ``friction_models.png`` to ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, signal, special
from scipy.integrate import solve_ivp

from bench.paths import RESULTS_DIR
from clients.sim.friction import Contact, simulate_lugre, simulate_ssdfm
from pipeline.units import STANDARD_GRAVITY_M_S2

DT_S = 1.0e-4
MU_S, MU_K = 0.45, 0.4
VEL_RANGE_M_S = (0.1, 3.0)
OMEGA_RANGE_RAD_S = (0.2 * math.pi, 3.0 * math.pi)
HORIZON_S = 10.0
WINDOW_S = 0.01
METRICS = ("at t*", "t* +/- 10 ms")

SEED_TABLE = {  # seed Tables 2-1 and 2-2, and the 95 % points read from Fig. 2-7
    "SSDFM": {"theta": 1.98e-3, "b": 0.713, "mean": 2.02e-3, "std": 3.67e-3,
              "min": 1.13e-5, "max": 5.87e-2, "p95": 0.010},
    "LuGre": {"theta": 3.44e-3, "b": 0.777, "mean": 3.98e-3, "std": 5.18e-3,
              "min": 1.29e-5, "max": 7.66e-2, "p95": 0.014},
}  # fmt: skip

MODELS = {
    "SSDFM": lambda acc, fs, c: simulate_ssdfm(acc, fs, c, max_step_s=DT_S),
    "SSDFM stop anchor": lambda acc, fs, c: simulate_ssdfm(
        acc, fs, c, max_step_s=DT_S, preload_spring=False
    ),
    "LuGre": lambda acc, fs, c: simulate_lugre(acc, fs, c, max_step_s=DT_S),
    "LuGre sigma2=0": lambda acc, fs, c: simulate_lugre(
        acc, fs, c, sigma2_per_kg=0.0, max_step_s=DT_S
    ),
}


@dataclass(frozen=True)
class Case:
    vel_amp_m_s: np.ndarray  # (2,)
    omega_rad_s: np.ndarray  # (2,)

    def acc(self, t_s: np.ndarray | float) -> np.ndarray:
        """Base acceleration, m/s^2, shape (..., 2)."""
        t = np.asarray(t_s, dtype=float)[..., None]
        return -self.vel_amp_m_s * self.omega_rad_s * np.sin(self.omega_rad_s * t)


@dataclass(frozen=True)
class Reference:
    """Exact rigid-Coulomb motion up to the first stop."""

    t_on_s: float  # first slip onset
    t_stop_s: float  # first stop, t*
    t_seg_s: float  # start of the slide that ends at t* (after any pass through rest)
    vel_rel: object  # callable: t (array, s) -> (n, 2) relative velocity on [t_seg_s, t_stop_s]


def coulomb_reference(case: Case, mu_s: float, mu_k: float) -> Reference | None:
    """First slip onset and first stop of a rigid Coulomb block, or None within HORIZON_S."""
    g = STANDARD_GRAVITY_M_S2
    limit = mu_s * g

    def excess(t: float) -> float:
        return float(np.hypot(*case.acc(t))) - limit

    grid = np.arange(0.0, HORIZON_S, 1e-3)
    over = np.hypot(*case.acc(grid).T) > limit
    if not over.any():
        return None
    i = int(np.argmax(over))
    t_on = optimize.brentq(excess, grid[i - 1], grid[i], xtol=1e-14) if i > 0 else 0.0

    # Sliding in polar form: speed s = |v_rel| and direction angle phi. The speed is smooth and
    # crosses zero linearly at a stop, which an event locates reliably (the Cartesian form is
    # discontinuous there and a large step can jump straight over the stop).
    def rhs(t: float, y: np.ndarray) -> list[float]:
        ax, ay = case.acc(t)
        c, s = math.cos(y[1]), math.sin(y[1])
        return [-mu_k * g - (ax * c + ay * s), (ax * s - ay * c) / y[0]]

    def at_rest(t: float, y: np.ndarray) -> float:
        # 1 nm/s: the stop is then 1e-10 s away, and the direction equation (1/s) stays tame.
        return y[0] - 1e-9

    at_rest.terminal = True
    at_rest.direction = -1.0

    t = t_on
    while t < t_on + HORIZON_S:
        # Leave rest along the micro-slip direction (block lags the base acceleration).
        a = case.acc(t)
        a_norm = math.hypot(*a)
        eps = 1e-8
        y0 = [(a_norm - mu_k * g) * eps, math.atan2(-a[1], -a[0])]
        sol = solve_ivp(
            rhs,
            (t + eps, t_on + HORIZON_S),
            y0,
            method="DOP853",
            rtol=1e-11,
            atol=1e-14,
            events=at_rest,
            dense_output=True,
        )
        if sol.t_events[0].size == 0:
            return None
        t_e = float(sol.t_events[0][0])
        if math.hypot(*case.acc(t_e)) <= limit:

            def vel_rel(tt: np.ndarray, sol=sol) -> np.ndarray:
                speed, phi = sol.sol(tt)
                return np.stack([speed * np.cos(phi), speed * np.sin(phi)], axis=1)

            return Reference(t_on, t_e, t, vel_rel)
        t = t_e  # passes through rest with |a| above the static limit: slides on
    return None


def next_onset(case: Case, t_from: float, limit: float, span: float) -> float:
    grid = np.arange(t_from, t_from + span, 1e-5)
    over = np.hypot(*case.acc(grid).T) > limit
    return float(grid[np.argmax(over)]) if over.any() else t_from + span


def run_case(case: Case, ref: Reference) -> dict[str, tuple[float, float]]:
    """Both errors for every model; samples are placed so that sample k is exactly t*."""
    contact = Contact(MU_S, MU_K)
    fs = 1.0 / DT_S
    t_stop = ref.t_stop_s
    k = math.ceil(t_stop / DT_S)
    t_next = next_onset(case, t_stop, MU_S * STANDARD_GRAVITY_M_S2, WINDOW_S)
    n_after = max(1, math.floor((t_next - t_stop) / DT_S))
    n_before = min(round(WINDOW_S / DT_S), math.floor((t_stop - ref.t_seg_s) / DT_S))
    t = t_stop + (np.arange(k + n_after + 1) - k) * DT_S
    acc = case.acc(t)
    v_ref = np.zeros((n_before + n_after + 1, 2))
    v_ref[:n_before] = ref.vel_rel(t[k - n_before : k])  # block at rest from t* on
    v_norm = float(np.max(case.vel_amp_m_s))
    out = {}
    for name, model in MODELS.items():
        vel = model(acc, fs, contact).vel_rel_m_s
        at = math.hypot(*vel[k]) / v_norm
        near = np.max(np.hypot(*(vel[k - n_before :] - v_ref).T)) / v_norm
        out[name] = (at, float(near))
    return out


def weibull_fit(errors: np.ndarray) -> dict[str, float]:
    """Two-parameter Weibull (e0 = 0) by median-rank regression, as seed §2.2.3."""
    e = np.sort(errors[errors > 0])
    n = e.size
    rank = (np.arange(1, n + 1) - 0.3) / (n + 0.4)
    x, y = np.log(e), np.log(np.log(1.0 / (1.0 - rank)))
    b, c0 = np.polyfit(x, y, 1)
    theta = math.exp(-c0 / b)
    g1, g2 = special.gamma(1 + 1 / b), special.gamma(1 + 2 / b)
    return {
        "theta": theta,
        "b": float(b),
        "w_mean": theta * g1,
        "w_std": theta * math.sqrt(g2 - g1 * g1),
        "mean": float(np.mean(errors)),
        "std": float(np.std(errors, ddof=1)),
        "min": float(np.min(errors)),
        "max": float(np.max(errors)),
        "p95": theta * math.log(20.0) ** (1 / b),
        "r2": float(np.corrcoef(x, y)[0, 1] ** 2),
    }


def timing(seconds: float = 100.0, fs: float = 1000.0) -> list[tuple[float, float, float, float]]:
    """SSDFM wall time on 100 s, 2-D band-limited (0.2-10 Hz) records of rising intensity."""
    rng = np.random.default_rng(7)
    sos = signal.butter(4, [0.2, 10.0], btype="band", fs=fs, output="sos")
    noise = signal.sosfiltfilt(sos, rng.standard_normal((round(seconds * fs), 2)), axis=0)
    rows = []
    for peak_g in (0.5, 1.0, 2.0, 3.0):
        acc = noise * peak_g * STANDARD_GRAVITY_M_S2 / np.max(np.hypot(*noise.T))
        start = time.perf_counter()
        r = simulate_ssdfm(acc, fs, Contact(MU_S, MU_K))
        rows.append((peak_g, time.perf_counter() - start, r.sliding_fraction, r.peak_slip_m))
    return rows


def draw_cases(n: int, seed: int) -> tuple[list[tuple[Case, Reference]], int]:
    rng = np.random.default_rng(seed)
    cases, rejected = [], 0
    while len(cases) < n:
        case = Case(rng.uniform(*VEL_RANGE_M_S, size=2), rng.uniform(*OMEGA_RANGE_RAD_S, size=2))
        ref = coulomb_reference(case, MU_S, MU_K)
        if ref is None:
            rejected += 1
            continue
        cases.append((case, ref))
    return cases, rejected


def fmt(v: float) -> str:
    return f"{v:.2E}"


def write_outputs(
    results: dict[str, dict[str, np.ndarray]],
    fits: dict[str, dict[str, dict[str, float]]],
    n_cases: int,
    rejected: int,
    seed: int,
    elapsed_s: float,
    timing_rows: list[tuple[float, float, float, float]],
    out_dir: Path,
) -> str:
    lines = [
        "# Friction models: normalised sticking-velocity error (seed §2.2.3)",
        "",
        f"`python -m bench.friction_models --cases {n_cases} --seed {seed}`: {n_cases} random "
        f"2-D cosine bases ({rejected} draws that never slip, or never stop within "
        f"{HORIZON_S:.0f} s, redrawn), dt = 0.1 ms, mu_s = {MU_S}, mu_k = {MU_K}, "
        f"K = 50,000 N/m, C = 191 N s/m, 20 sub-steps; LuGre sigma0 = 50,000, "
        f"sigma1 = sqrt(sigma0), sigma2 = 0.4 (and 0), v_s = 1 mm/s. Run time {elapsed_s:.0f} s.",
        "",
        "Weibull columns: e0 = 0, theta and b from median-rank regression of ln ln(1/R) on "
        "ln e; W-mean and W-std from the fitted law; mean, std, min, max of the sample; "
        "e95 = error at 95 % probability (seed Fig. 2-7).",
        "",
        "| source | metric | theta | b | W-mean | W-std | mean | std | min | max | e95 | R^2 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for model, seed_row in SEED_TABLE.items():
        lines.append(
            f"| seed {model} | (seed) | {fmt(seed_row['theta'])} | {fmt(seed_row['b'])} | "
            f"- | - | {fmt(seed_row['mean'])} | {fmt(seed_row['std'])} | "
            f"{fmt(seed_row['min'])} | {fmt(seed_row['max'])} | {seed_row['p95']:.3f} | - |"
        )
    for metric in METRICS:
        for model, per_metric in fits.items():
            f = per_metric[metric]
            lines.append(
                f"| {model} | {metric} | {fmt(f['theta'])} | {fmt(f['b'])} | "
                f"{fmt(f['w_mean'])} | {fmt(f['w_std'])} | {fmt(f['mean'])} | {fmt(f['std'])} | "
                f"{fmt(f['min'])} | {fmt(f['max'])} | {f['p95']:.2E} | {f['r2']:.3f} |"
            )
    lines += [
        "",
        "SSDFM wall time on a 100 s, 2-D, 0.2-10 Hz band-limited record at fs = 1000 Hz "
        "(one internal step per sample), mu_s = 0.45:",
        "",
        "| peak base acc (g) | wall time (s) | sliding fraction | peak slip (m) |",
        "|---|---|---|---|",
    ]
    lines += [f"| {p:.1f} | {t:.2f} | {s:.3f} | {d:.3f} |" for p, t, s, d in timing_rows]
    lines += ["", *_discussion(fits, rejected, n_cases)]
    table = "\n".join(lines) + "\n"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "friction_models.md").write_text(table)
    _plot(results, fits, out_dir / "friction_models.png")
    return table


def _discussion(fits: dict[str, dict[str, dict[str, float]]], rejected: int, n: int) -> list[str]:
    at, near = METRICS

    def f(model: str, metric: str, key: str = "mean") -> str:
        return fmt(fits[model][metric][key])

    return [
        "## Reading the numbers",
        "",
        f"- LuGre with the seed's parameters, read at t*: theta {f('LuGre', at, 'theta')} "
        f"(seed 3.44E-03), b {fits['LuGre'][at]['b']:.2f} (0.78), mean {f('LuGre', at)} "
        f"(3.98E-03), 95 % point {fits['LuGre'][at]['p95']:.3f} (0.014). At full size these "
        "are of the seed's order, which suggests that reading the error at the exact "
        "transition instant is close to what the seed did.",
        f"- SSDFM is better, as in the seed, but by more: mean {f('SSDFM', at)} at t* against "
        "the seed's 2.02E-03. What is left is the compliance of the sticking spring at slip "
        "onset: the stuck block already moves at about jerk / K relative to the base (the base "
        "jerk is omega^2 V, so ~omega^2 / K <= 1.8E-03 normalised) and carries that offset "
        "through the slide, so it stops slightly early or late. Here the stuck phase is "
        "integrated exactly and the stop is interpolated inside the 1/20 sub-step; the seed "
        "says only 'Runge-Kutta' with a sign test, and timing error of that kind is the likely "
        "(unverified) reason its figure is larger.",
        f"- The spring anchor matters after the stop, not at it. Anchored at the stop point, as "
        f"Eq. 2-13 is written ('SSDFM stop anchor'), friction drops to the damper force and the "
        f"block slides back while the spring loads: within 10 ms of t* the error is "
        f"{f('SSDFM stop anchor', near)} against {f('SSDFM', near)} with the default anchor, "
        "which starts the spring carrying the base acceleration. At t* itself they read "
        f"{f('SSDFM', at)} and {f('SSDFM stop anchor', at)}.",
        f"- LuGre without its viscous term is worse at t* ({f('LuGre sigma2=0', at)}), not "
        "better: under a slowly rising force its bristles creep into the Stribeck range and "
        "the block breaks away near mu_k g instead of mu_s g, entering the slide with extra "
        "relative velocity; sigma2 |v| then decelerates the slide and partly cancels that. The "
        "seed's LuGre figure contains both effects.",
        f"- SSDFM's at-t* errors are not Weibull (R^2 {fits['SSDFM'][at]['r2']:.2f}): a block "
        "that stops just before t* is at rest there to rounding, so the sample mixes near-zero "
        "values with the compliance offsets; use its sample statistics, not theta and b. The "
        "seed's own SSDFM Weibull mean, theta Gamma(1 + 1/b) = 2.46E-03, differs from its "
        "tabulated 2.02E-03, so its Table 2-2 means look like sample means; both kinds are "
        "listed here.",
        f"- {rejected} of {rejected + n} draws were redrawn: with a peak base acceleration "
        "below mu_s g the block never slips, and in 2-D a block whose base acceleration stays "
        "above mu_k g slides on without its relative velocity passing through zero. The seed "
        "does not say how it handled such cases.",
        "- Timing: SSDFM costs most when the block slides a fraction of the time (many "
        "transitions, each resolved in 1/20 sub-steps); the scenario generator's use (100-150 s "
        "at 1000 Hz per phone) stays near or under a second per phone.",
    ]


def _plot(results, fits, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    colors = {"SSDFM": "tab:blue", "SSDFM stop anchor": "tab:cyan", "LuGre": "tab:red",
              "LuGre sigma2=0": "tab:orange"}  # fmt: skip
    for row, metric in enumerate(METRICS):
        ax_rel, ax_prob = axes[row]
        for model, per_metric in results.items():
            e = np.sort(per_metric[metric][per_metric[metric] > 0])
            n = e.size
            rank = (np.arange(1, n + 1) - 0.3) / (n + 0.4)
            f = fits[model][metric]
            ax_rel.plot(np.log(e), np.log(np.log(1 / (1 - rank))), ".", ms=3, color=colors[model])
            xs = np.linspace(np.log(e[0]), np.log(e[-1]), 50)
            ax_rel.plot(xs, f["b"] * (xs - math.log(f["theta"])), color=colors[model],
                        label=f"{model}: theta={f['theta']:.2e}, b={f['b']:.2f}")  # fmt: skip
            grid = np.logspace(np.log10(e[0]), np.log10(e[-1]), 200)
            prob = 100 * (1 - np.exp(-((grid / f["theta"]) ** f["b"])))
            ax_prob.semilogx(grid, prob, color=colors[model], label=model)
            ax_prob.semilogx(e, 100 * rank, ".", ms=2, color=colors[model])
        ax_rel.set_xlabel("ln(normalised sticking-velocity error)")
        ax_rel.set_ylabel("ln ln(1/R)")
        ax_rel.set_title(f"Reliability (seed Fig. 2-6), error {metric}")
        ax_rel.axhline(0.0, color="0.7", lw=0.8)
        ax_rel.legend(fontsize=8)
        ax_prob.set_xlabel("normalised sticking-velocity error")
        ax_prob.set_ylabel("P = 100 (1 - R)  [%]")
        ax_prob.set_title(f"Probability (seed Fig. 2-7), error {metric}")
        ax_prob.axhline(95.0, color="0.7", lw=0.8, ls="--")
        ax_prob.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=300, help="number of random cases (300)")
    parser.add_argument("--seed", type=int, default=20190601, help="random seed")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="output dir")
    args = parser.parse_args(argv)
    if args.cases < 3:
        raise SystemExit("--cases must be at least 3 for a Weibull fit.")

    start = time.perf_counter()
    cases, rejected = draw_cases(args.cases, args.seed)
    results = {name: {metric: [] for metric in METRICS} for name in MODELS}
    for case, ref in cases:
        for name, errors in run_case(case, ref).items():
            for metric, error in zip(METRICS, errors, strict=True):
                results[name][metric].append(error)
    arrays = {m: {k: np.asarray(v) for k, v in d.items()} for m, d in results.items()}
    fits = {m: {k: weibull_fit(v) for k, v in d.items()} for m, d in arrays.items()}
    elapsed = time.perf_counter() - start
    timing_rows = timing()
    print(write_outputs(arrays, fits, args.cases, rejected, args.seed, elapsed, timing_rows,
                        args.out))  # fmt: skip


if __name__ == "__main__":
    main()
