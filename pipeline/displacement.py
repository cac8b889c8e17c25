"""Steps 5-6: the floors' accelerations to their displacements over the shaking window.

The high-passed ZUPT double integration (step 5, :mod:`pipeline.integrate`), the optional
filter over height (step 6a, :mod:`pipeline.height_filter`), the band under the high-pass
restored from the story shear (step 5b, :mod:`pipeline.shear`) and the spline over height
for floors without data (step 6, seed §5.2.4). :class:`Integration` fixes the choices once
for the estimate, so the band's recomputations (:mod:`pipeline.uncertainty`) make the same.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from pipeline import drift, integrate, shear
from pipeline.config import ChainConfig, DriftSettings, IntegrateSettings
from pipeline.floors import Columns, fused_stillness, still_records
from pipeline.height_filter import HeightFilter, fit_for_floors


@dataclass(frozen=True)
class Integration:
    """How floor accelerations become floor displacements in one assessment.

    ``fs`` Hz; ``window`` the shaking window; ``heights_m`` (stories,) story heights;
    ``corner_hz`` the high-pass corner (None: no high-pass); ``height`` step 6a's filter of
    the measured floors, when on; ``like`` the estimate's step 5b restoration, whose
    per-story choices the band's recomputations repeat (None for the estimate itself);
    ``settings`` step 6's settings; ``still_acc_m_s2`` (m, n_floors) the floors in stillness
    (:func:`pipeline.floors.still_records`), the noise models' data.
    """

    fs: float
    window: integrate.ShakingWindow
    heights_m: np.ndarray
    corner_hz: float | None
    settings: DriftSettings
    still_acc_m_s2: np.ndarray
    height: HeightFilter | None = None
    like: shear.Restored | None = None

    def with_corner(self, corner_hz: float) -> Integration:
        return replace(self, corner_hz=corner_hz)


def floor_displacements(
    floor_acc: np.ndarray,
    measured: np.ndarray,
    plan: Integration,
    floor_info: list[dict] | None = None,
) -> tuple[drift.FloorDisplacements, shear.Restored | None]:
    """Steps 5-6 on the ``measured`` floors: every floor's displacement over the window.

    ``floor_acc`` (n, n_floors) on the building grid. The high-passed ZUPT integration
    (step 5), smoothed over height by ``plan.height`` when it covers exactly the
    ``measured`` floors, the band under the high-pass restored from the story shear where
    ``drift.restore_low_band`` is on (step 5b; each story's restored drift is carried up to
    the floors above it), and floors without data filled over height (step 6). Returns
    the :class:`drift.FloorDisplacements` and the :class:`shear.Restored` (None when nothing
    was restored). With ``floor_info`` each measured floor's entry gets the velocity the
    ZUPT removed.
    """
    window, fs, corner, heights = plan.window, plan.fs, plan.corner_hz, plan.heights_m
    cols = np.flatnonzero(measured)
    n = window.end - window.start
    disp = np.full((n, measured.size), np.nan)
    vel = np.full((n, measured.size), np.nan)
    if cols.size:
        result = integrate.integrate_zupt(floor_acc[:, cols], fs, window, highpass_hz=corner)
        disp[:, cols], vel[:, cols] = result.disp_m, result.vel_m_s
        height = plan.height
        if height is not None and height.floors == tuple(cols):
            disp[:, cols], vel[:, cols] = height.apply(result.disp_m), height.apply(result.vel_m_s)
        if floor_info is not None:
            for c, v in zip(cols, np.atleast_1d(result.terminal_velocity_m_s), strict=True):
                floor_info[c]["zupt_terminal_velocity_m_s"] = round(float(v), 5)
    filled = drift.fill_missing_floors(disp, measured, heights)
    params = plan.settings
    if corner is None or not params.restore_low_band or cols.size < 2:
        return filled, None
    # the same spline over height fills the accelerations and velocities of empty floors
    acc = drift.fill_missing_floors(floor_acc[window.start : window.end], measured, heights).disp_m
    vel = drift.fill_missing_floors(vel, measured, heights).disp_m
    story = np.diff(filled.disp_m, axis=1)
    restored = shear.restore_low_band(
        story,
        np.diff(vel, axis=1),
        acc,
        fs,
        corner,
        flow_fraction=params.flow_fraction,
        min_r2=params.restore_min_r2,
        min_plastic_cut=params.restore_min_plastic_cut,
        min_ductility=params.restore_min_ductility,
        like=plan.like,
    )
    added = np.nan_to_num(restored.drift_m - story)
    moved = filled.disp_m.copy()
    moved[:, 1:] += np.cumsum(added, axis=1)
    return drift.FloorDisplacements(disp_m=moved, floor_source=filled.floor_source), restored


def story_drift(floor_acc: np.ndarray, measured: np.ndarray, plan: Integration) -> np.ndarray:
    """(samples, stories) IDR of :func:`floor_displacements` over the window."""
    filled, _ = floor_displacements(floor_acc, measured, plan)
    return drift.story_drift_ratios(filled.disp_m, plan.heights_m)


def peak_story_drift(
    floor_acc: Sequence[np.ndarray], measured: np.ndarray, plans: Sequence[Integration]
) -> np.ndarray:
    """(stories,) peak length of the IDR vector, one component per building axis
    (``floor_acc`` and ``plans`` one per axis; one axis: peak |IDR|)."""
    return drift.peak_length(
        [story_drift(a, measured, p) for a, p in zip(floor_acc, plans, strict=True)]
    )


def highpass_corner(
    floor_acc: np.ndarray,
    still_acc: np.ndarray,
    window: integrate.ShakingWindow,
    fs: float,
    settings: IntegrateSettings,
    first_mode_hz: float | None = None,
) -> float | None:
    """The building's high-pass corner (Hz) per ``integrate.highpass``: "snr", a number,
    or None; ``floor_acc`` (n, k) the measured floors, bottom to top, ``still_acc`` (m, k)
    the same floors in stillness.

    With "snr" the corner comes from the story DRIFT accelerations
    a_k - a_(k-1) of adjacent measured floors: the ground motion's long
    periods, common to all floors, cancel there, and what is left is the
    structure's response and the floors' independent noise, whose density is
    measured in their stillness. The corner is capped at
    ``corner_cap_f1_fraction`` of the first-mode frequency (``first_mode_hz``, else from
    the top-over-bottom transfer function, :func:`first_mode`), so that mode is never
    filtered.
    """
    setting = settings.highpass
    if setting is None:
        return None
    if setting != "snr":
        return float(setting)
    if floor_acc.shape[1] < 2:
        return integrate.CORNER_BOUNDS_HZ[0]
    drift_acc = np.diff(floor_acc, axis=1)
    psd = integrate.low_band_noise_psd(np.diff(still_acc, axis=1), fs)
    corner = integrate.snr_corner_hz(drift_acc, fs, window, psd)
    f1 = first_mode(floor_acc, window, fs) if first_mode_hz is None else first_mode_hz
    return float(min(corner, settings.corner_cap_f1_fraction * f1))


def first_mode(floor_acc: np.ndarray, window: integrate.ShakingWindow, fs: float) -> float:
    """The first mode (Hz) from the shaking window of the lowest and highest of
    ``floor_acc``'s columns (:func:`pipeline.integrate.first_mode_hz`)."""
    w = slice(window.start, window.end)
    return integrate.first_mode_hz(floor_acc[w, 0], floor_acc[w, -1], fs)


def integration_plan(
    floor_acc: np.ndarray,
    phone_still: list[np.ndarray],
    columns: Columns,
    measured: np.ndarray,
    window: integrate.ShakingWindow,
    heights_m: np.ndarray,
    cfg: ChainConfig,
    first_mode_hz: float | None = None,
) -> Integration:
    """How steps 5-6 integrate one axis's fused floors ``floor_acc`` (n, n_floors): their
    stillness (the records before the window, or, where the records start shaking, the
    phones' own still samples ``phone_still`` fused, :func:`pipeline.floors.fused_stillness`),
    the high-pass corner (capped by ``first_mode_hz``, else this axis's own first mode)
    and step 6a's filter."""
    fs = columns.fs
    still = still_records(floor_acc, window)
    if still.shape[0] < (cfg.pre_event.end_s - cfg.pre_event.start_s) * fs:
        # the records start shaking (uploads from the phones' triggers): noise windows
        still = fused_stillness(phone_still, columns, measured.size)
    corner = None
    if measured.any():
        corner = highpass_corner(
            floor_acc[:, measured], still[:, measured], window, fs, cfg.integrate, first_mode_hz
        )
    plan = Integration(fs, window, heights_m, corner, cfg.drift, still)
    return replace(plan, height=_height_filter(floor_acc, measured, plan))


def _height_filter(
    floor_acc: np.ndarray, measured: np.ndarray, plan: Integration
) -> HeightFilter | None:
    """Step 6a where ``drift.height_filter`` is on and there is a corner
    (:func:`pipeline.height_filter.fit_for_floors`)."""
    if plan.corner_hz is None or not plan.settings.height_filter:
        return None
    return fit_for_floors(
        floor_acc,
        plan.still_acc_m_s2,
        measured,
        plan.window,
        plan.fs,
        plan.corner_hz,
        seed=plan.settings.band_seed,
    )
