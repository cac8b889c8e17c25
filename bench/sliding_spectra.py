"""Sliding spectra and PESL curves of a phone on the ground and on a roof (seed §2.4.3, §2.5).

Run: ``.venv/bin/python -m bench.sliding_spectra [--ground-motions DIR] [--quick]``.

Seed §2.5: the 22 horizontal components of the FEMA P-695 far-field set (seed Table 2-3) are
scaled so that Sa(T1 = 1.67 s, 5 %) takes 7 values from 0.04 g to 0.55 g (0.07, 0.26 and 0.55 g
are the 50 %, 10 % and 2 % in 50 years hazard levels of the seed's 4-story steel frame). A block
(the phone) with critical acceleration A_c = mu_s g (seed Eq. 2-16) rides on the motion; the
probability of exceeding the slip limit (PESL) is P(slip > 0.02 m | Sa), fitted with a lognormal
curve (seed Table 2-5, Fig. 2-17). Here:

- Friction: SSDFM (``clients.sim.friction.simulate_ssdfm``, seed §2.1.2), one horizontal
  component at a time as the seed's x and y spectra, no vertical motion, mu_k = mu_s / 1.125
  (the seed's 0.45/0.40 pair of §2.2.3), at 1000 Hz (the record resampled up, band-limited).
- Scaling: each component on its own, so that its own Sa(T1) is the level.
- Settings. "ground": the block on the scaled ground motion itself (the seed's setting, as we
  read §2.5: its sliding spectra are of "the horizontal ground motions"). "roof": the block on
  the roof of a nonlinear 4-story shear building (``clients.sim.building``, story heights
  4.57, 3.96, 3.96, 3.96 m, tuned to T1 = 1.67 s, default ELF strength Cy = 0.25, 5 % Rayleigh
  damping) driven by the same scaled record; the block sees the roof's absolute acceleration.
  "ground, P-695 set scaling" (at the four PESL A_c only): the block on the ground, the records
  scaled as FEMA P-695 §A.8 scales a set, which the seed says it followed: each pair
  normalised by its PGV (NM = median PGV_PEER / PGV_PEER, PGV_PEER the geometric mean of the
  pair's two PGVs), then one factor for the whole set so that the MEDIAN Sa(T1) of the 22
  components is the level; single components then spread around it.
- Each record gets 10 s of stillness after it, so the building's free vibration and the
  block's last slide end inside the run.
- Slip measures. "seed": the seed's definition, the difference between the absolute values of
  the peak displacements of block and base, read as | max|u_block| - max|u_base| | with u_base
  the double-integrated base acceleration and u_block = u_base + relative slip (the signed
  difference is kept too); "peak": the peak relative slip max|u_block - u_base|.
- Fit: maximum likelihood on the binomial counts (Baker 2015; the method of the FEMA P-58
  curve-fit tool), ``clients.sim.fragility.fit_lognormal_fragility``.
- Sliding spectra: peak slip against A_c on a grid of 0.05 to 0.5 g (step 0.05; the seed's
  Fig. 2-15 uses 0.025); "Safe Gulf paradox" cases (Gazetas et al. 2009) are those where the
  peak slip grows with A_c between grid neighbours (by more than 10 % and 1 mm).

Writes ``sliding_spectra.md`` and ``sliding_spectra.png`` to ``--out-dir`` (``--quick``: a
subset, written as ``sliding_spectra_quick.*``) and prints the table.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import cumulative_trapezoid

from bench.paths import DEFAULT_GROUND_MOTIONS, RESULTS_DIR
from clients.sim.building import ShearBuilding, shear_building, simulate_building
from clients.sim.fragility import FragilityFit, fit_lognormal_fragility
from clients.sim.friction import Contact, simulate_ssdfm
from clients.sim.groundmotion import (
    GroundMotion,
    pad_quiet,
    read_ground_motion,
    resample,
    spectral_acceleration,
)
from pipeline.units import STANDARD_GRAVITY_M_S2

RECORD_SET = "p695_far_field"

FIRST_PERIOD_S = 1.67
DAMPING_RATIO = 0.05
SA_LEVELS_G = (0.04, 0.07, 0.12, 0.26, 0.35, 0.45, 0.55)
HAZARD_LEVELS = {0.07: "50 % in 50 yr", 0.26: "10 % in 50 yr", 0.55: "2 % in 50 yr"}
PESL_AC_G = (0.2, 0.3, 0.4, 0.5)
AC_GRID_G = tuple(round(0.05 * k, 3) for k in range(1, 11))
MU_S_OVER_MU_K = 1.125
SLIP_LIMIT_M = 0.02
STORY_HEIGHTS_M = (4.57, 3.96, 3.96, 3.96)
FRICTION_FS = 1000.0
QUIET_AFTER_S = 10.0
SETTINGS = ("ground", "roof", "ground-p695")
SETTING_NAMES = {
    "ground": "ground",
    "roof": "roof",
    "ground-p695": "ground, P-695 set scaling",
}
MEASURES = ("seed", "peak")
MEASURE_NAMES = {
    "seed": "| max|u_block| - max|u_base| | (seed's definition)",
    "peak": "max|u_block - u_base| (peak relative slip)",
}
PARADOX_RATIO = 1.10
PARADOX_MIN_M = 1.0e-3
QUICK_COMPONENTS = 6  # the first three pairs
QUICK_SA_G = (0.07, 0.26, 0.55)

SEED_TABLE_2_5 = {  # seed Table 2-5: % of the 22 components over 0.02 m, by Sa(T1) in g
    0.04: (0, 0, 0, 0),
    0.07: (0, 0, 0, 0),
    0.12: (9, 0, 0, 0),
    0.26: (45, 18, 0, 0),
    0.35: (82, 36, 18, 18),
    0.45: (91, 55, 18, 18),
    0.55: (100, 64, 5, 36),
}


@dataclass(frozen=True)
class Task:
    component: int
    sa_g: float  # the Sa(T1) level, g (for P-695 set scaling: the set's median)
    setting: str
    factor: float  # amplitude factor applied to the record
    ac_g: tuple[float, ...]


@dataclass(frozen=True)
class Outcome:
    """One record at one Sa level in one setting, over the task's A_c values (slips in m)."""

    task: Task
    slip_seed_m: np.ndarray
    slip_signed_m: np.ndarray
    slip_peak_m: np.ndarray
    peak_base_acc_m_s2: float
    peak_base_disp_m: float
    max_peak_idr: float

    def slip_m(self, measure: str, ac_g: float) -> float:
        k = self.task.ac_g.index(ac_g)
        return float((self.slip_seed_m if measure == "seed" else self.slip_peak_m)[k])


# ---------------------------------------------------------------------------------------------
# Scaling


def pair_keys(records: list[GroundMotion]) -> list[str]:
    """The record (RSN) of each component, from its file name ("RSN1111_KOBE_NIS000")."""
    keys = []
    for r in records:
        match = re.match(r"RSN(\d+)_", r.name)
        if match is None:
            raise ValueError(f"Component {r.name!r} does not start with RSN<number>_.")
        keys.append(match.group(1))
    return keys


def record_factors(sa_m_s2: np.ndarray, level_g: float) -> np.ndarray:
    """Per-component factors that give each component Sa(T1) = level_g."""
    return level_g * STANDARD_GRAVITY_M_S2 / sa_m_s2


def p695_set_factors(
    records: list[GroundMotion], sa_m_s2: np.ndarray, level_g: float
) -> np.ndarray:
    """FEMA P-695 §A.8 set scaling: PGV normalisation of each pair, then one factor for all.

    NM_pair = median_pairs(PGV_PEER) / PGV_PEER,pair with PGV_PEER the geometric mean of the
    two components' PGV; the set factor makes the median over the components of NM * Sa(T1)
    equal to level_g.
    """
    keys = pair_keys(records)
    pgv = np.array(
        [np.max(np.abs(cumulative_trapezoid(r.values, dx=r.dt_s, initial=0.0))) for r in records]
    )
    pairs = sorted(set(keys))
    pgv_pair = {
        k: math.sqrt(np.prod([pgv[i] for i, kk in enumerate(keys) if kk == k])) for k in pairs
    }
    median_pgv = float(np.median(list(pgv_pair.values())))
    nm = np.array([median_pgv / pgv_pair[k] for k in keys])
    set_factor = level_g * STANDARD_GRAVITY_M_S2 / float(np.median(nm * sa_m_s2))
    return set_factor * nm


# ---------------------------------------------------------------------------------------------
# One run


_WORKER: dict = {}


def _init_worker(records: list[GroundMotion], building: ShearBuilding, fs: float) -> None:
    _WORKER.update(records=records, building=building, fs=fs)


def base_motion(
    record: GroundMotion, factor: float, setting: str, building: ShearBuilding
) -> tuple[GroundMotion, float]:
    """The surface under the block (scaled ground or roof, absolute, m/s^2) and the max IDR."""
    ground = pad_quiet(record.scaled(factor), before_s=0.0, after_s=QUIET_AFTER_S)
    if setting != "roof":
        return ground, math.nan
    response = simulate_building(building, ground.values, ground.fs)
    roof = GroundMotion(f"{record.name}-roof", ground.dt_s, response.floor_acc_m_s2[:, -1])
    return roof, response.max_peak_idr


def slips(
    base_acc_m_s2: np.ndarray, fs: float, ac_g: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Seed-measure, signed and peak slips (m) of a block at each A_c, and the peak base disp.

    The base displacement is the base acceleration integrated twice from rest (trapezoid);
    the block's is the base's plus the SSDFM relative displacement.
    """
    dt_s = 1.0 / fs
    base_disp_m = cumulative_trapezoid(
        cumulative_trapezoid(base_acc_m_s2, dx=dt_s, initial=0.0), dx=dt_s, initial=0.0
    )
    peak_base_m = float(np.max(np.abs(base_disp_m)))
    signed, peak = np.empty(len(ac_g)), np.empty(len(ac_g))
    for i, a in enumerate(ac_g):
        contact = Contact(mu_s=a, mu_k=a / MU_S_OVER_MU_K)
        rel_m = simulate_ssdfm(base_acc_m_s2, fs, contact).disp_rel_m[:, 0]
        signed[i] = np.max(np.abs(base_disp_m + rel_m)) - peak_base_m
        peak[i] = np.max(np.abs(rel_m))
    return np.abs(signed), signed, peak, peak_base_m


def run_task(task: Task) -> Outcome:
    record = _WORKER["records"][task.component]
    base, idr = base_motion(record, task.factor, task.setting, _WORKER["building"])
    fast = resample(base, _WORKER["fs"])
    seed, signed, peak, peak_disp = slips(fast.values, fast.fs, task.ac_g)
    return Outcome(task, seed, signed, peak, base.peak, peak_disp, idr)


# ---------------------------------------------------------------------------------------------
# Summaries


def select(outcomes: list[Outcome], setting: str, sa_g: float | None = None) -> list[Outcome]:
    return [
        o for o in outcomes if o.task.setting == setting and (sa_g is None or o.task.sa_g == sa_g)
    ]


def exceedance_counts(
    outcomes: list[Outcome], setting: str, measure: str, sa_levels, ac_g: float
) -> np.ndarray:
    """Number of components over the slip limit at each Sa level, for one A_c."""
    return np.array(
        [
            sum(o.slip_m(measure, ac_g) > SLIP_LIMIT_M for o in select(outcomes, setting, sa))
            for sa in sa_levels
        ],
        dtype=float,
    )


def paradox_cases(
    outcomes: list[Outcome], setting: str, min_ac_g: float = 0.0
) -> list[tuple[Outcome, int]]:
    """(outcome, i) where the peak slip at A_c[i+1] exceeds that at A_c[i] (A_c[i] >= min)."""
    found = []
    for o in select(outcomes, setting):
        s, ac = o.slip_peak_m, o.task.ac_g
        for i in range(s.size - 1):
            if ac[i] < min_ac_g - 1e-9:
                continue
            if s[i + 1] > PARADOX_RATIO * s[i] and s[i + 1] - s[i] > PARADOX_MIN_M:
                found.append((o, i))
                break
    return found


def fit_all(outcomes: list[Outcome], n: int, sa_levels: tuple[float, ...]) -> dict:
    """Lognormal MLE fits per (setting, measure) and A_c, and of the seed's own Table 2-5."""
    fits: dict = {"seed-table": {}}
    seed_sa = np.array(list(SEED_TABLE_2_5))
    for i, a in enumerate(PESL_AC_G):
        z = np.array([round(SEED_TABLE_2_5[s][i] / 100.0 * 22) for s in SEED_TABLE_2_5])
        fits["seed-table"][a] = fit_lognormal_fragility(seed_sa, np.full(seed_sa.size, 22.0), z)
    x, trials = np.array(sa_levels), np.full(len(sa_levels), float(n))
    for setting in SETTINGS:
        for measure in MEASURES:
            fits[f"{setting}-{measure}"] = {
                a: fit_lognormal_fragility(
                    x, trials, exceedance_counts(outcomes, setting, measure, sa_levels, a)
                )
                for a in PESL_AC_G
            }
    return fits


def _pct(count: float, n: int) -> str:
    return f"{100.0 * count / n:.0f}%"


def _fit_text(fit: FragilityFit) -> str:
    if fit.status == "no-exceedance":
        return "none exceed"
    if fit.status in ("separated", "quasi-separated"):
        return f"{fit.theta:.3f} / 0 ({fit.status})"
    extra = "" if fit.status == "ok" else f" ({fit.status})"
    return f"{fit.theta:.3f} / {fit.beta:.2f}{extra}"


def _median_g(values: list[float]) -> float:
    return float(np.median(values)) / STANDARD_GRAVITY_M_S2


def markdown(
    outcomes: list[Outcome],
    fits: dict,
    names: list[str],
    sa_levels: tuple[float, ...],
    ac_grid: tuple[float, ...],
    building: ShearBuilding,
    args: argparse.Namespace,
    runtime_s: float,
    sa_spread: dict[float, float],
) -> str:
    n = len(names)
    n_ssdfm = sum(len(o.task.ac_g) for o in outcomes)
    lines = [
        "# Sliding spectra and PESL curves (seed §2.4.3, §2.5, Table 2-5, Fig. 2-17)",
        "",
        f"{n} horizontal components of {RECORD_SET}, each scaled to Sa(T1 = {FIRST_PERIOD_S} s, "
        f"5 %) = {', '.join(f'{s:g}' for s in sa_levels)} g; SSDFM block, mu_k = mu_s / "
        f"{MU_S_OVER_MU_K}, one component at a time, no vertical motion, at "
        f"{args.friction_fs:g} Hz; {QUIET_AFTER_S:g} s of stillness after each record. "
        f"Slip limit {SLIP_LIMIT_M} m. Roof: 4-story shear building, story heights "
        f"{', '.join(f'{h:g}' for h in STORY_HEIGHTS_M)} m, T1 = {FIRST_PERIOD_S} s, "
        f"Cy = {building.base_shear_coefficient:.2f} (yield drift "
        f"{100 * building.yield_drift_ratio[0]:.2f} %), hardening "
        f"{building.hardening_ratio:g}, 5 % Rayleigh damping, OpenSees. "
        f"Runtime {runtime_s:.0f} s with {args.processes} processes ({len(outcomes)} record "
        f"runs, {n_ssdfm} SSDFM runs). Run: `.venv/bin/python -m bench.sliding_spectra"
        f"{' --quick' if args.quick else ''}`.",
        "",
    ]
    if args.quick:
        lines += ["**Quick run (a subset): not the full reproduction.**", ""]

    lines += [
        "## What the block stands on (medians over the components)",
        "",
        "| Sa(T1), g | ground PGA, g | roof PFA, g | roof PFA / PGA | roof max story IDR | "
        "P-695 set scaling: PGA, g | ... sd of ln Sa(T1) |",
        "|---|---|---|---|---|---|---|",
    ]
    for sa in sa_levels:
        ground, roof = select(outcomes, "ground", sa), select(outcomes, "roof", sa)
        p695 = select(outcomes, "ground-p695", sa)
        ratio = [
            r.peak_base_acc_m_s2 / g.peak_base_acc_m_s2 for r, g in zip(roof, ground, strict=True)
        ]
        lines.append(
            f"| {sa:g} | {_median_g([o.peak_base_acc_m_s2 for o in ground]):.3f} | "
            f"{_median_g([o.peak_base_acc_m_s2 for o in roof]):.3f} | {np.median(ratio):.2f} | "
            f"{100 * np.median([o.max_peak_idr for o in roof]):.2f} % | "
            f"{_median_g([o.peak_base_acc_m_s2 for o in p695]):.3f} | {sa_spread[sa]:.2f} |"
        )
    lines.append("")

    for setting in SETTINGS:
        for measure in MEASURES:
            lines += [
                f"## PESL, {SETTING_NAMES[setting]}, slip = {MEASURE_NAMES[measure]}",
                "",
                "Fraction of the components over the limit, and (the seed's Table 2-5).",
                "",
                "| Sa(T1), g | " + " | ".join(f"A_c = {a:g} g" for a in PESL_AC_G) + " | hazard |",
                "|---|" + "---|" * (len(PESL_AC_G) + 1),
            ]
            counts = {
                a: exceedance_counts(outcomes, setting, measure, sa_levels, a) for a in PESL_AC_G
            }
            for j, sa in enumerate(sa_levels):
                cells = [
                    f"{_pct(counts[a][j], n)} ({SEED_TABLE_2_5[sa][i]}%)"
                    for i, a in enumerate(PESL_AC_G)
                ]
                lines.append(
                    f"| {sa:g} | " + " | ".join(cells) + f" | {HAZARD_LEVELS.get(sa, '')} |"
                )
            lines.append("")

    keys = ["seed-table"] + [f"{s}-{m}" for s in SETTINGS for m in MEASURES]
    heads = ["seed Table 2-5"] + [f"{SETTING_NAMES[s]}, {m}" for s in SETTINGS for m in MEASURES]
    lines += [
        "## Fitted lognormal PESL curves (maximum likelihood): median theta (g) / beta",
        "",
        "The seed's column refits the counts behind its Table 2-5 (percent x 22, rounded). "
        "'seed' and 'peak' are the two slip measures. A (quasi-)separated fit is the MLE's "
        "limit, a step (beta -> 0): the empirical fractions jump from 0 to 1 between two levels.",
        "",
        "| A_c, g | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(heads),
    ]
    for a in PESL_AC_G:
        lines.append(f"| {a:g} | " + " | ".join(_fit_text(fits[k][a]) for k in keys) + " |")
    lines.append("")
    lines += differences(outcomes, fits, names, sa_levels, ac_grid)
    return "\n".join(lines)


def differences(
    outcomes: list[Outcome],
    fits: dict,
    names: list[str],
    sa_levels: tuple[float, ...],
    ac_grid: tuple[float, ...],
) -> list[str]:
    """The 'differences from the seed' section, with this run's numbers filled in."""
    n = len(names)
    top = sa_levels[-1]
    mid = 0.26 if 0.26 in sa_levels else sa_levels[len(sa_levels) // 2]

    def count(setting: str, measure: str, a: float, sa: float) -> str:
        k = sa_levels.index(sa)
        return _pct(exceedance_counts(outcomes, setting, measure, sa_levels, a)[k], n)

    def betas(key: str) -> str:
        return ", ".join(
            f"{fits[key][a].beta:.2f}" if math.isfinite(fits[key][a].beta) else "-"
            for a in PESL_AC_G
        )

    lines = ["## Differences from the seed, and why", ""]
    # Signed vs absolute reading of the seed's measure, at the PESL A_c values.
    parts = []
    for setting in ("ground", "roof"):
        over = negative = 0
        for o in select(outcomes, setting):
            for a in PESL_AC_G:
                k = o.task.ac_g.index(a)
                over += o.slip_seed_m[k] > SLIP_LIMIT_M
                negative += o.slip_signed_m[k] < -SLIP_LIMIT_M
        parts.append(f"{setting}: {negative} of {over}")
    lines.append(
        "- **The seed's slip measure is not the slip.** It compares the peak excursions of "
        "block and base, so a block that slides away and back can score little, a block "
        "that slides against the base's largest excursion scores negative, and the score "
        "need not fall as A_c rises. Of the exceedances of the seed measure at A_c = "
        f"0.2-0.5 g, these are blocks whose peak excursion is more than {SLIP_LIMIT_M} m "
        f"*smaller* than the base's (counted by the absolute reading used here, not by a "
        f"signed one): {'; '.join(parts)}. The peak relative slip exceeds the limit more "
        "often (tables above)."
    )
    lines.append(
        f"- **The seed's non-monotone column.** Its A_c = 0.4 g column falls from 18 % at "
        f"0.45 g to 5 % at 0.55 g, below the 36 % of A_c = 0.5 g; a lognormal fitted to it has "
        f"an implausible median and dispersion (fit table). Here, ground at {top:g} g: seed "
        f"measure {count('ground', 'seed', 0.4, top)} at 0.4 g and "
        f"{count('ground', 'seed', 0.5, top)} at 0.5 g; peak slip "
        f"{count('ground', 'peak', 0.4, top)} and {count('ground', 'peak', 0.5, top)}."
    )
    lines.append(
        "- **Scaling.** The seed says it scaled 'following the scaling method in FEMA P-695', "
        "which scales a whole set to a median Sa, so single components sit above and below the "
        "level (the spread column of the first table); we scale each component to the level "
        "(the brief's reading) and show P-695 set scaling on the ground beside it. Fitted beta "
        f"(A_c = 0.2, 0.3, 0.4, 0.5 g), peak slip: per component {betas('ground-peak')}; set "
        f"scaling {betas('ground-p695-peak')}; seed measure: per component "
        f"{betas('ground-seed')}; set scaling {betas('ground-p695-seed')}; the seed's table "
        f"{betas('seed-table')}. P-695 set scaling first normalises each pair's PGV, and a "
        "rigid block's slip grows with PGV^2 / A_c (Newmark 1965), so it spreads the slip "
        "demand less than giving every component one Sa(1.67 s) does."
    )
    gaps = []
    for setting in SETTINGS:
        for measure in MEASURES:
            diff = [
                abs(
                    100.0 * exceedance_counts(outcomes, setting, measure, sa_levels, a)[j] / n
                    - SEED_TABLE_2_5[sa][i]
                )
                for i, a in enumerate(PESL_AC_G)
                for j, sa in enumerate(sa_levels)
            ]
            gaps.append(f"{SETTING_NAMES[setting]}, {measure}: {np.mean(diff):.1f}")
    lines.append(
        f"- **Which reading is closest to the seed.** Mean |ours - Table 2-5| over the "
        f"{len(PESL_AC_G) * len(sa_levels)} cells, percentage points: {'; '.join(gaps)}."
    )
    roof_top = select(outcomes, "roof", top)
    lines.append(
        f"- **Ground vs roof.** The seed puts the block on the scaled ground motion (as we read "
        f"§2.5), although the Sa(T1) levels belong to a building. On the roof of a 4-story frame "
        f"the motion is amplified while the frame is elastic (median roof PFA / PGA "
        f"{_ratio(outcomes, sa_levels[0]):.2f} at {sa_levels[0]:g} g) and narrow-band near "
        f"T1 = 1.67 s, so each excursion above A_c lasts long and slides far. At the top levels "
        f"the frame yields (median max story IDR "
        f"{100 * np.median([o.max_peak_idr for o in roof_top]):.1f} % at {top:g} g, beyond a "
        f"steel frame's collapse-prevention drift), and the roof PFA saturates near "
        f"{_median_g([o.peak_base_acc_m_s2 for o in roof_top]):.2f} g. The seed concludes that "
        f"a phone with mu = 0.4 keeps its slip below 0.02 m at the 10 % in 50 yr level; at "
        f"{mid:g} g, A_c = 0.4 g, the fraction over the limit is here "
        f"{count('ground', 'seed', 0.4, mid)} (ground, seed measure), "
        f"{count('ground', 'peak', 0.4, mid)} (ground, peak slip), "
        f"{count('roof', 'seed', 0.4, mid)} (roof, seed measure) and "
        f"{count('roof', 'peak', 0.4, mid)} (roof, peak slip)."
    )
    for setting in ("ground", "roof"):
        all_cases = paradox_cases(outcomes, setting)
        high = paradox_cases(outcomes, setting, min_ac_g=0.2)
        examples = sorted(high, key=lambda c: c[0].slip_peak_m[c[1]] - c[0].slip_peak_m[c[1] + 1])
        text = "; ".join(
            f"{names[o.task.component]} at {o.task.sa_g:g} g: {100 * o.slip_peak_m[i]:.1f} cm "
            f"at A_c = {ac_grid[i]:g} g -> {100 * o.slip_peak_m[i + 1]:.1f} cm at "
            f"{ac_grid[i + 1]:g} g"
            for o, i in examples[:3]
        )
        lines.append(
            f"- **Safe Gulf paradox, {setting}.** The peak slip rises with A_c (by > "
            f"{100 * (PARADOX_RATIO - 1):.0f} % and > {1000 * PARADOX_MIN_M:g} mm between grid "
            f"neighbours) in {len(all_cases)} of {len(select(outcomes, setting))} (component, Sa) "
            f"spectra, {len(high)} of them at A_c >= 0.2 g"
            + (f", e.g. {text}" if text else "")
            + ". Slips of successive pulses can cancel under a weak grip and add up under a "
            "stronger one (Gazetas et al. 2009)."
        )
    lines.append(
        "- **Friction model and mu_k.** The seed does not give mu_k for §2.5; we use "
        "mu_k = mu_s / 1.125 (its §2.2.3 pair). A lower mu_k slides further once slip starts."
    )
    lines.append(
        "- **Stuck floor of the spectra.** A block that never slides still shows about "
        "5e-5 m of relative displacement in the plot: the deflection A / K of the SSDFM's "
        "sticking spring (K/m = 50,000 s^-2)."
    )
    lines.append(
        "- **Seed's site.** The seed names Seattle but gives latitude 34.049, longitude "
        "-118.252 (downtown Los Angeles); we take its Sa(T1) levels as given."
    )
    lines.append("")
    return lines


def _ratio(outcomes: list[Outcome], sa: float) -> float:
    ground, roof = select(outcomes, "ground", sa), select(outcomes, "roof", sa)
    return float(
        np.median(
            [r.peak_base_acc_m_s2 / g.peak_base_acc_m_s2 for r, g in zip(roof, ground, strict=True)]
        )
    )


def plot(outcomes, fits, n, sa_levels, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spectra_sa = [s for s in (0.26, 0.55) if s in sa_levels] or [sa_levels[-1]]
    fig, axes = plt.subplots(3, 2, figsize=(11, 12.5), squeeze=False)
    for r, setting in enumerate(("ground", "roof")):
        for c, sa in enumerate(spectra_sa[:2]):
            ax = axes[r, c]
            for o in select(outcomes, setting, sa):
                ax.semilogy(o.task.ac_g, np.maximum(o.slip_peak_m, 1e-5), "-", lw=0.8, alpha=0.7)
            ax.axhline(SLIP_LIMIT_M, color="k", ls="--", lw=1, label="0.02 m limit")
            ax.set_ylim(1e-5, None)
            ax.set_xlabel("A_c = mu_s g, g")
            ax.set_ylabel("peak relative slip, m")
            ax.set_title(f"Sliding spectra, {setting}: Sa(T1) = {sa:g} g, {n} components")
            ax.title.set_fontsize(10)
            ax.legend(loc="upper right", fontsize=8)
    sa_fine = np.geomspace(0.02, 1.0, 200)
    seed_sa = np.array(list(SEED_TABLE_2_5))
    for c, setting in enumerate(("ground", "roof")):
        ax = axes[2, c]
        for i, a in enumerate(PESL_AC_G):
            color = f"C{i}"
            for measure, ls, marker in (("seed", "-", "o"), ("peak", ":", "s")):
                fit = fits[f"{setting}-{measure}"][a]
                counts = exceedance_counts(outcomes, setting, measure, sa_levels, a)
                label = f"A_c = {a:g} g" if measure == "seed" else None
                if fit.status != "no-exceedance":
                    ax.plot(sa_fine, fit.probability(sa_fine), ls, color=color, label=label)
                ax.plot(
                    sa_levels,
                    counts / n,
                    marker,
                    color=color,
                    ms=4,
                    mfc=color if measure == "seed" else "none",
                )
            ax.plot(seed_sa, [SEED_TABLE_2_5[s][i] / 100 for s in seed_sa], "x", color=color, ms=7)
        ax.set_xscale("log")
        ax.set_xlabel("Sa(T1 = 1.67 s), g")
        ax.set_ylabel("P(slip > 0.02 m)")
        ax.set_title(f"PESL, {setting}: -/o seed measure, :/s peak slip, x seed Table 2-5")
        ax.title.set_fontsize(9)
        ax.legend(fontsize=8, loc="upper left")
        ax.set_ylim(-0.02, 1.02)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_records(folder: Path) -> list[GroundMotion]:
    if not folder.is_dir():
        raise ValueError(f"--ground-motions folder {folder.parent} has no {RECORD_SET}/ inside.")
    paths = sorted(folder.glob("RSN*.txt"))
    if len(paths) != 22:
        raise ValueError(
            f"Expected the 22 components of {RECORD_SET} in {folder}, found {len(paths)}."
        )
    return [read_ground_motion(p) for p in paths]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ground-motions", type=Path, default=DEFAULT_GROUND_MOTIONS)
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument("--friction-fs", type=float, default=FRICTION_FS, help="Hz (1000)")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument(
        "--quick", action="store_true", help=f"{QUICK_COMPONENTS} components, Sa {QUICK_SA_G}"
    )
    args = parser.parse_args(argv)
    if not 100.0 <= args.friction_fs <= 20_000.0 or args.processes < 1:
        raise ValueError(
            f"--friction-fs must be 100-20000 Hz and --processes >= 1, got "
            f"{args.friction_fs}, {args.processes}."
        )
    t_start = time.perf_counter()
    records = load_records(args.ground_motions / RECORD_SET)
    sa_levels, ac_grid = SA_LEVELS_G, AC_GRID_G
    if args.quick:
        records, sa_levels, ac_grid = records[:QUICK_COMPONENTS], QUICK_SA_G, PESL_AC_G
    names = [r.name for r in records]
    sa_m_s2 = np.array(
        [
            float(
                spectral_acceleration(r.values, r.fs, FIRST_PERIOD_S, damping_ratio=DAMPING_RATIO)
            )
            for r in records
        ]
    )
    building = shear_building(list(STORY_HEIGHTS_M), first_period_s=FIRST_PERIOD_S)
    tasks, sa_spread = [], {}
    for sa in sa_levels:
        own = record_factors(sa_m_s2, sa)
        p695 = p695_set_factors(records, sa_m_s2, sa)
        sa_spread[sa] = float(np.std(np.log(p695 * sa_m_s2)))
        for i in range(len(records)):
            tasks.append(Task(i, sa, "roof", float(own[i]), ac_grid))
            tasks.append(Task(i, sa, "ground", float(own[i]), ac_grid))
            tasks.append(Task(i, sa, "ground-p695", float(p695[i]), PESL_AC_G))
    # Roof tasks first: they are the slowest, so the processes finish together.
    tasks.sort(key=lambda t: (t.setting != "roof", len(t.ac_g) < len(ac_grid), -t.sa_g))
    init = (records, building, args.friction_fs)
    with multiprocessing.Pool(args.processes, initializer=_init_worker, initargs=init) as pool:
        outcomes = list(pool.imap_unordered(run_task, tasks, chunksize=1))
    outcomes.sort(key=lambda o: (o.task.setting, o.task.component, o.task.sa_g))
    runtime_s = time.perf_counter() - t_start

    fits = fit_all(outcomes, len(records), sa_levels)
    table = markdown(
        outcomes, fits, names, sa_levels, ac_grid, building, args, runtime_s, sa_spread
    )
    stem = "sliding_spectra_quick" if args.quick else "sliding_spectra"
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"{stem}.md").write_text(table, encoding="utf-8")
    plot(outcomes, fits, len(records), sa_levels, args.out_dir / f"{stem}.png")
    print(table)


if __name__ == "__main__":
    main()
