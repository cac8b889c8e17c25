"""Tests of the OpenSees shear building against closed forms, scipy and invariants."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg

import clients.sim.building as building_module
from clients.sim.building import (
    ShearBuilding,
    approximate_period_s,
    building_from_json,
    elf_exponent,
    modal_periods,
    rayleigh_coefficients,
    shear_building,
    simulate_building,
)
from pipeline.units import STANDARD_GRAVITY_M_S2

CONTRACT_EXAMPLE = {
    "building_id": "b17",
    "name": "Example Hall",
    "story_heights_m": [4.57, 3.96, 3.96, 3.96],
    "structure_type": "steel-moment-frame",
    "location": {"lat": 34.05, "lon": -118.25},
}
FS = 1000.0


def _elastic(b: ShearBuilding) -> ShearBuilding:
    """The same building with a yield force no test motion reaches."""
    return dataclasses.replace(b, story_yield_force_n=tuple(1e15 for _ in b.story_heights_m))


def _scipy_periods_s(b: ShearBuilding) -> np.ndarray:
    k = np.asarray(b.story_stiffness_n_m)
    stiffness = np.diag(k + np.append(k[1:], 0.0)) - np.diag(k[1:], 1) - np.diag(k[1:], -1)
    omega2 = scipy.linalg.eigh(stiffness, np.diag(b.floor_mass_kg), eigvals_only=True)
    return np.sort(2.0 * np.pi / np.sqrt(omega2))[::-1]


def _chopra_harmonic_disp_m(t_s, amp_m_s2, omega_exc, omega_n, zeta):
    """Exact u(t) from rest of u'' + 2 zeta wn u' + wn^2 u = -A sin(w t) (Chopra §3.2)."""
    r = omega_exc / omega_n
    ust = -amp_m_s2 / omega_n**2  # p0 / k with p0 = -m A
    den = (1.0 - r**2) ** 2 + (2.0 * zeta * r) ** 2
    c = ust * (1.0 - r**2) / den
    d = ust * (-2.0 * zeta * r) / den
    omega_d = omega_n * math.sqrt(1.0 - zeta**2)
    a = -d  # u(0) = 0
    b = (zeta * omega_n * a - c * omega_exc) / omega_d  # u'(0) = 0
    decay = np.exp(-zeta * omega_n * t_s)
    return (
        decay * (a * np.cos(omega_d * t_s) + b * np.sin(omega_d * t_s))
        + c * np.sin(omega_exc * t_s)
        + d * np.cos(omega_exc * t_s)
    )


# --- periods ---------------------------------------------------------------------------


def test_default_period_is_asce7_upper_limit_of_steel_moment_frames():
    # 1.4 * 0.0724 * 16.45^0.8 worked by hand: 16.45^0.8 = 9.396, Ta = 0.6803 s.
    assert approximate_period_s(16.45) == pytest.approx(0.9524, abs=5e-4)
    b = building_from_json(CONTRACT_EXAMPLE)
    assert b.first_period_s == pytest.approx(0.9524, abs=5e-4)
    assert modal_periods(b)[0] == pytest.approx(b.first_period_s, rel=1e-9)


@pytest.mark.parametrize(
    ("heights", "target_s"), [([4.57, 3.96, 3.96, 3.96], 1.67), ([4.5] + [3.8] * 9, 2.2)]
)
def test_tuned_first_period_equals_target_and_scipy_eigen(heights, target_s):
    b = shear_building(heights, first_period_s=target_s)
    periods = modal_periods(b)
    assert periods[0] == pytest.approx(target_s, rel=1e-9)
    # The OpenSees eigen solve agrees with scipy's on the same K and M.
    np.testing.assert_allclose(periods, _scipy_periods_s(b), rtol=1e-8)


def test_one_story_period_closed_form():
    b = shear_building([3.5], first_period_s=0.4, floor_mass_kg=2.0e5)
    (k,) = b.story_stiffness_n_m
    assert k == pytest.approx(4.0 * math.pi**2 * 2.0e5 / 0.4**2, rel=1e-9)
    assert modal_periods(b)[0] == pytest.approx(2.0 * math.pi * math.sqrt(2.0e5 / k), rel=1e-9)


def test_stiffness_shape_gives_near_uniform_first_mode_drift_ratios():
    heights = [4.57, 3.96, 3.96, 3.96]
    b = shear_building(heights, first_period_s=1.0)
    k = np.asarray(b.story_stiffness_n_m)
    stiffness = np.diag(k + np.append(k[1:], 0.0)) - np.diag(k[1:], 1) - np.diag(k[1:], -1)
    _, modes = scipy.linalg.eigh(stiffness, np.diag(b.floor_mass_kg))
    drift_ratio = np.diff(np.concatenate([[0.0], modes[:, 0]])) / np.asarray(heights)
    assert drift_ratio.max() / drift_ratio.min() < 1.15
    # Uniform default strength and stiffness shape: one yield drift ratio for all stories.
    np.testing.assert_allclose(b.yield_drift_ratio, b.yield_drift_ratio[0], rtol=1e-12)


# --- strength --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("period_s", "k"), [(0.3, 1.0), (0.5, 1.0), (1.5, 1.5), (2.5, 2.0), (4.0, 2.0)]
)
def test_elf_exponent(period_s, k):
    assert elf_exponent(period_s) == pytest.approx(k)


@pytest.mark.parametrize("period_s", [0.4, 1.5, 3.0])
def test_elf_story_strengths_match_formula(period_s):
    masses = [3.0e5, 2.5e5, 2.0e5]
    heights = [4.0, 3.5, 3.5]
    b = shear_building(
        heights, first_period_s=period_s, floor_mass_kg=masses, base_shear_coefficient=0.2
    )
    k = {0.4: 1.0, 1.5: 1.5, 3.0: 2.0}[period_s]
    elevation = [4.0, 7.5, 11.0]
    w = [m * STANDARD_GRAVITY_M_S2 for m in masses]
    base = 0.2 * sum(w)
    wh = [wi * hi**k for wi, hi in zip(w, elevation, strict=True)]
    forces = [base * x / sum(wh) for x in wh]
    expected = [forces[0] + forces[1] + forces[2], forces[1] + forces[2], forces[2]]
    np.testing.assert_allclose(b.story_yield_force_n, expected, rtol=1e-12)
    assert b.base_shear_coefficient == pytest.approx(0.2, rel=1e-12)


def test_yield_drift_ratio_sets_strength_and_wins():
    heights = [4.0, 3.5, 3.5]
    b = shear_building(heights, yield_drift_ratio=[0.01, 0.008, 0.006], base_shear_coefficient=0.9)
    np.testing.assert_allclose(b.yield_drift_ratio, [0.01, 0.008, 0.006], rtol=1e-12)
    expected = np.asarray(b.story_stiffness_n_m) * [0.01, 0.008, 0.006] * np.asarray(heights)
    np.testing.assert_allclose(b.story_yield_force_n, expected, rtol=1e-12)


def test_mass_scales_forces_not_drift():
    t = np.arange(4000) / FS
    ag = 6.0 * np.sin(2 * np.pi * t / 0.5) * np.exp(-(((t - 1.5) / 0.7) ** 2))
    light = shear_building([4.0, 3.5], first_period_s=0.5, floor_mass_kg=1.0e5)
    heavy = shear_building([4.0, 3.5], first_period_s=0.5, floor_mass_kg=8.0e5)
    r_light = simulate_building(light, ag, FS)
    r_heavy = simulate_building(heavy, ag, FS)
    assert r_light.max_peak_idr > light.yield_drift_ratio[0]  # the comparison includes yielding
    np.testing.assert_allclose(r_heavy.story_drift_ratio, r_light.story_drift_ratio, atol=1e-9)
    np.testing.assert_allclose(
        r_heavy.story_shear_n, 8.0 * r_light.story_shear_n, rtol=1e-6, atol=1.0
    )


# --- time history against closed forms -------------------------------------------------


def test_elastic_one_story_matches_chopra_harmonic_solution():
    period_s, zeta, h = 0.5, 0.05, 3.5
    b = _elastic(shear_building([h], first_period_s=period_s, damping_ratio=zeta))
    omega_n = 2.0 * math.pi / period_s
    omega_exc = 2.0 * math.pi * 1.3
    t = np.arange(int(10 * FS)) / FS
    ag = 1.5 * np.sin(omega_exc * t)
    r = simulate_building(b, ag, FS)
    u_ref = _chopra_harmonic_disp_m(t, 1.5, omega_exc, omega_n, zeta)
    u = r.story_drift_ratio[:, 0] * h
    # Newmark's average-acceleration rule lengthens the period by (wn dt)^2 / 12, a phase
    # lag of wn t (wn dt)^2 / 12 rad by time t: 1.7e-3 of the amplitude at 10 s. Twice it.
    dt = 1.0 / FS
    tol = 2.0 * omega_n * t[-1] * (omega_n * dt) ** 2 / 12.0
    assert np.max(np.abs(u - u_ref)) <= tol * np.max(np.abs(u_ref))
    np.testing.assert_allclose(r.floor_disp_m[:, 1], u, rtol=0, atol=1e-15)


def test_substepped_coarse_record_matches_chopra_solution():
    # A 200 Hz record stepped at 1 ms inside: sub-steps interpolate the ground motion
    # linearly, an error (w dt)^2 / 8 = 2e-4 of the forcing at 1.3 Hz and 5 ms.
    period_s, zeta, h, fs = 0.5, 0.05, 3.5, 200.0
    b = _elastic(shear_building([h], first_period_s=period_s, damping_ratio=zeta))
    omega_exc = 2.0 * math.pi * 1.3
    t = np.arange(int(10 * fs)) / fs
    r = simulate_building(b, 1.5 * np.sin(omega_exc * t), fs, max_step_s=1e-3)
    u_ref = _chopra_harmonic_disp_m(t, 1.5, omega_exc, 2.0 * math.pi / period_s, zeta)
    assert r.t_s.shape == t.shape
    assert np.max(np.abs(r.story_drift_ratio[:, 0] * h - u_ref)) <= 4e-3 * np.max(np.abs(u_ref))


def test_record_starting_mid_shaking_matches_chopra_step_response():
    # A ground acceleration already at A at t = 0: the model starts from rest with the
    # consistent relative acceleration -A; u = -A/wn^2 [1 - e^(-z wn t)(cos wd t +
    # z/sqrt(1-z^2) sin wd t)] (Chopra §4.3 with damping).
    period_s, zeta, h, amp = 0.5, 0.05, 3.5, 2.0
    b = _elastic(shear_building([h], first_period_s=period_s, damping_ratio=zeta))
    t = np.arange(int(3 * FS)) / FS
    r = simulate_building(b, np.full(t.size, amp), FS)
    wn = 2.0 * math.pi / period_s
    wd = wn * math.sqrt(1.0 - zeta**2)
    u_ref = -(amp / wn**2) * (
        1.0
        - np.exp(-zeta * wn * t)
        * (np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t))
    )
    # Starting from a zero relative acceleration instead would err by about wn dt / 2
    # = 6e-3 of the peak; the tolerance is well below that.
    assert np.max(np.abs(r.story_drift_ratio[:, 0] * h - u_ref)) <= 1e-3 * np.max(np.abs(u_ref))
    assert r.floor_acc_m_s2[0, 1] == pytest.approx(0.0, abs=1e-12)  # at rest: a_abs = 0


def test_absolute_acceleration_satisfies_one_story_equation_of_motion():
    # m a_abs = -f_s - c u'. OpenSees nodeAccel is relative under UniformExcitation;
    # reporting it unchanged (or adding a_g twice) would miss by the ground motion.
    b = _elastic(shear_building([3.5], first_period_s=0.5, floor_mass_kg=3.0e5))
    t = np.arange(int(8 * FS)) / FS
    ag = 2.0 * np.sin(2 * np.pi * 1.1 * t) + 1.2 * np.sin(2 * np.pi * 3.7 * t + 0.4)
    r = simulate_building(b, ag, FS)
    dt = 1.0 / FS
    u = r.floor_disp_m[:, 1]
    a_abs = r.floor_acc_m_s2[:, 1]
    np.testing.assert_array_equal(r.floor_acc_m_s2[:, 0], ag)
    np.testing.assert_array_equal(r.floor_disp_m[:, 0], 0.0)
    # Spring force from OpenSees is k u (elastic) and carries no damping.
    (k,) = b.story_stiffness_n_m
    np.testing.assert_allclose(r.story_shear_n[:, 0], k * u, rtol=1e-9, atol=1e-6)
    alpha_m, beta_k = rayleigh_coefficients(b)
    (m,) = b.floor_mass_kg
    c = alpha_m * m + beta_k * k
    assert c == pytest.approx(2 * 0.05 * m * 2 * math.pi / 0.5, rel=1e-9)
    v = (u[2:] - u[:-2]) / (2 * dt)
    residual = m * a_abs[1:-1] + r.story_shear_n[1:-1, 0] + c * v
    assert np.max(np.abs(residual)) <= 2e-3 * np.max(np.abs(m * a_abs))
    # Second check: a_abs = u'' + a_g by finite differences of the displacement.
    a_fd = (u[2:] - 2 * u[1:-1] + u[:-2]) / dt**2 + ag[1:-1]
    assert np.max(np.abs(a_fd - a_abs[1:-1])) <= 2e-3 * np.max(np.abs(a_abs))
    assert np.max(np.abs(ag)) > 0.5 * np.max(np.abs(a_abs))  # the check can tell a_g apart


def test_absolute_acceleration_of_yielding_multistory_building():
    b = shear_building([4.0, 3.5, 3.5], first_period_s=0.6)
    t = np.arange(int(12 * FS)) / FS
    ag = 6.0 * np.sin(2 * np.pi * t / 0.6) * np.exp(-(((t - 4.0) / 2.0) ** 2))
    r = simulate_building(b, ag, FS)
    assert np.all(r.peak_idr > b.yield_drift_ratio)  # every story yields
    dt = 1.0 / FS
    u = r.floor_disp_m
    # Newmark's average-acceleration rule ties displacement and relative acceleration by
    # u[n+1] - 2 u[n] + u[n-1] = dt^2 (a[n+1] + 2 a[n] + a[n-1]) / 4 exactly, yielding or
    # not; with a = a_abs - a_g this checks the returned accelerations are absolute.
    a_rel = r.floor_acc_m_s2[:, 1:] - ag[:, None]
    lhs = (u[2:, 1:] - 2 * u[1:-1, 1:] + u[:-2, 1:]) / dt**2
    rhs = (a_rel[2:] + 2 * a_rel[1:-1] + a_rel[:-2]) / 4
    scale = np.max(np.abs(r.floor_acc_m_s2[:, 1:]))
    assert np.max(np.abs(lhs - rhs)) <= 1e-6 * scale
    assert np.max(np.abs(ag)) > 0.3 * scale  # a_g is not negligible against the floors
    drift = np.diff(u, axis=1) / np.asarray(b.story_heights_m)
    np.testing.assert_allclose(r.story_drift_ratio, drift, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.peak_idr, np.max(np.abs(drift), axis=0), rtol=1e-12)
    # Total base shear: the floors' inertia forces balance the story-1 spring + damping.
    inertia = -(r.floor_acc_m_s2[:, 1:] @ np.asarray(b.floor_mass_kg))
    assert np.max(np.abs(inertia)) > 0.5 * b.story_yield_force_n[0]


# --- yielding ---------------------------------------------------------------------------


@pytest.mark.parametrize("heights", [[3.5], [4.0, 3.5, 3.5]])
def test_yielding_caps_story_shear_at_bilinear_envelope(heights):
    b = shear_building(heights, first_period_s=0.6, hardening_ratio=0.05)
    t = np.arange(int(10 * FS)) / FS
    ag = 0.8 * STANDARD_GRAVITY_M_S2 * np.sin(2 * np.pi * t / 0.6)
    r = simulate_building(b, ag, FS)
    mu = r.peak_idr / b.yield_drift_ratio
    assert np.all(mu[0] > 3.0)
    fy = np.asarray(b.story_yield_force_n)
    envelope = fy * (1.0 + b.hardening_ratio * (np.maximum(mu, 1.0) - 1.0))
    peak_shear = np.max(np.abs(r.story_shear_n), axis=0)
    assert np.all(peak_shear <= envelope * (1.0 + 1e-9))
    assert peak_shear[0] >= fy[0]
    elastic = simulate_building(_elastic(b), ag, FS)
    assert np.max(np.abs(elastic.story_shear_n[:, 0])) > 2.0 * peak_shear[0]
    if len(heights) == 1:
        # Base shear including damping: |m a_abs| <= envelope + c_max |u'|_max.
        (m,) = b.floor_mass_kg
        alpha_m, beta_k = rayleigh_coefficients(b)
        c_max = alpha_m * m + beta_k * b.story_stiffness_n_m[0]
        u = r.floor_disp_m[:, 1]
        v_max = np.max(np.abs(np.diff(u))) * FS
        base = np.max(np.abs(m * r.floor_acc_m_s2[:, 1]))
        assert base <= envelope[0] + 1.01 * c_max * v_max
        assert base > fy[0]


def test_damping_uses_committed_tangent_stiffness():
    # Newmark holds m a_abs + f_s + (a0 m + a1 K_t) u' = 0 at every step, with K_t the
    # story's tangent at the last converged state: k while elastic, b k on the yield
    # branch, read here from the slope of f_s against u over the step. Initial-stiffness
    # damping (a1 k throughout) would leave residuals of several % while yielding.
    b = shear_building([3.5], first_period_s=0.6, hardening_ratio=0.05)
    t = np.arange(int(10 * FS)) / FS
    r = simulate_building(b, 0.8 * STANDARD_GRAVITY_M_S2 * np.sin(2 * np.pi * t / 0.6), FS)
    assert r.peak_idr[0] > 5.0 * b.yield_drift_ratio[0]
    (m,), (k,) = b.floor_mass_kg, b.story_stiffness_n_m
    alpha_m, beta_k = rayleigh_coefficients(b)
    u, f, a = r.floor_disp_m[:, 1], r.story_shear_n[:, 0], r.floor_acc_m_s2[:, 1]
    v = (u[2:] - u[:-2]) * FS / 2.0
    du = np.diff(u)
    slope = np.diff(f) / np.where(du == 0.0, 1.0, du)
    scale = np.max(np.abs(m * a))
    for stiffness, bound in ((slope[:-1], 1e-4), (np.full(v.size, k), None)):
        residual = np.abs(m * a[1:-1] + f[1:-1] + (alpha_m * m + beta_k * stiffness) * v) / scale
        if bound is None:
            assert np.median(residual) > 1e-2
        else:
            # Samples where the story switches branch within a step (about 1 %) excepted.
            assert np.percentile(residual, 98) < bound


def test_residual_drift_definition():
    t = np.arange(int(30 * FS)) / FS
    pulse = np.where(t < 0.6, 8.0 * np.sin(2 * np.pi * t / 0.6), 0.0)
    b = shear_building([4.0, 3.5, 3.5], first_period_s=0.6)
    r = simulate_building(b, pulse, FS)
    # 29 s of quiet already inside the record: the tail's mean equals the final drift.
    assert np.all(np.abs(r.residual_idr) > 0.2 * b.yield_drift_ratio)
    np.testing.assert_allclose(r.residual_idr, r.story_drift_ratio[-1], rtol=1e-4)
    # A short record ending mid-vibration: the tail still finds the same permanent offset.
    short = simulate_building(b, pulse[: int(2 * FS)], FS)
    np.testing.assert_allclose(short.residual_idr, r.residual_idr, rtol=1e-3)
    # Elastic: nothing permanent.
    elastic = simulate_building(_elastic(b), pulse[: int(2 * FS)], FS)
    assert np.all(np.abs(elastic.residual_idr) < 1e-3 * elastic.peak_idr)


# --- numerics and state ----------------------------------------------------------------


def test_calls_do_not_leak_state_and_input_is_not_mutated():
    rng = np.random.default_rng(7)
    ag = 4.0 * rng.standard_normal(3000)
    ag_copy = ag.copy()
    a = shear_building([4.0, 3.5], first_period_s=0.5)
    other = shear_building([3.0] * 5, first_period_s=0.9, hardening_ratio=0.0)
    first = simulate_building(a, ag, FS)
    simulate_building(other, 2.0 * ag, FS)
    modal_periods(other)
    again = simulate_building(a, ag, FS)
    np.testing.assert_array_equal(first.floor_acc_m_s2, again.floor_acc_m_s2)
    np.testing.assert_array_equal(first.residual_idr, again.residual_idr)
    np.testing.assert_array_equal(ag, ag_copy)
    with pytest.raises(ValueError):
        first.floor_acc_m_s2[0, 0] = 1.0  # results are read-only


def test_fallback_path_gives_the_same_answer(monkeypatch):
    # One Newton iteration is enough for an elastic step but never for one that crosses
    # the yield point, so every yield event goes through the fallback.
    b = shear_building([4.0, 3.5], first_period_s=0.5)
    t = np.arange(int(6 * FS)) / FS
    ag = 7.0 * np.sin(2 * np.pi * t / 0.5) * np.exp(-(((t - 2.0) / 1.0) ** 2))
    normal = simulate_building(b, ag, FS)
    monkeypatch.setattr(building_module, "_NEWTON_MAX_ITER", 1)
    forced = simulate_building(b, ag, FS)
    assert normal.n_fallback_steps == 0
    assert forced.n_fallback_steps > 0
    np.testing.assert_allclose(forced.story_drift_ratio, normal.story_drift_ratio, atol=1e-9)
    np.testing.assert_allclose(forced.residual_idr, normal.residual_idr, atol=1e-9)


@pytest.mark.parametrize(
    ("acc", "fs"),
    [(np.zeros((10, 2)), 100.0), (np.array([0.0]), 100.0), (np.array([0.0, np.nan]), 100.0),
     (np.zeros(10), 0.0), (np.zeros(10), float("inf"))],
)  # fmt: skip
def test_simulate_rejects_bad_input(acc, fs):
    with pytest.raises(ValueError):
        simulate_building(shear_building([3.5]), acc, fs)


# --- building.json ---------------------------------------------------------------------


def test_building_from_json_reads_contract_example_with_defaults():
    b = building_from_json(CONTRACT_EXAMPLE)
    assert b.story_heights_m == (4.57, 3.96, 3.96, 3.96)
    assert b.floor_mass_kg == (building_module.DEFAULT_FLOOR_MASS_KG,) * 4
    assert b.hardening_ratio == 0.02
    assert b.damping_ratio == 0.05
    assert b.base_shear_coefficient == pytest.approx(0.25, rel=1e-12)


def test_building_from_json_reads_optional_keys():
    doc = dict(
        CONTRACT_EXAMPLE,
        first_period_s=1.67,
        floor_mass_kg=[4e5, 4e5, 3.5e5, 3e5],
        base_shear_coefficient=0.3,
        hardening_ratio=0.03,
        damping_ratio=0.02,
    )
    b = building_from_json(doc)
    assert modal_periods(b)[0] == pytest.approx(1.67, rel=1e-9)
    assert b.floor_mass_kg == (4e5, 4e5, 3.5e5, 3e5)
    assert b.base_shear_coefficient == pytest.approx(0.3, rel=1e-12)
    assert (b.hardening_ratio, b.damping_ratio) == (0.03, 0.02)
    with_drift = building_from_json(dict(doc, yield_drift_ratio=0.008))
    np.testing.assert_allclose(with_drift.yield_drift_ratio, 0.008, rtol=1e-12)
    assert with_drift.floor_mass_kg == b.floor_mass_kg
    uniform = building_from_json(dict(CONTRACT_EXAMPLE, floor_mass_kg=2e5))
    assert uniform.floor_mass_kg == (2e5,) * 4


@pytest.mark.parametrize(
    ("change", "word"),
    [
        ({"story_heights_m": None}, "story_heights_m"),
        ({"story_heights_m": []}, "story_heights_m"),
        ({"story_heights_m": [4.0, -3.0]}, "story"),
        ({"story_heights_m": [4.0, "3.5"]}, "story_heights_m"),
        ({"first_period_s": 0.0}, "first_period_s"),
        ({"first_period_s": "1.2"}, "first_period_s"),
        ({"first_period_s": 45.0}, "first_period_s"),
        ({"floor_mass_kg": [1e5, 1e5]}, "floor_mass_kg"),
        ({"floor_mass_kg": -1.0}, "floor_mass_kg"),
        ({"base_shear_coefficient": True}, "base_shear_coefficient"),
        ({"base_shear_coefficient": float("nan")}, "base_shear_coefficient"),
        ({"yield_drift_ratio": 0.5}, "yield_drift_ratio"),
        ({"hardening_ratio": 1.0}, "hardening_ratio"),
        ({"hardening_ratio": -0.1}, "hardening_ratio"),
        ({"damping_ratio": 1.2}, "damping_ratio"),
    ],
)
def test_building_from_json_rejects_bad_values(change, word):
    doc = dict(CONTRACT_EXAMPLE)
    doc.update(change)
    if change.get("story_heights_m", 0) is None:
        del doc["story_heights_m"]
    with pytest.raises(ValueError, match=word):
        building_from_json(doc)


def test_the_y_frame_has_its_own_period():
    x_frame = building_from_json(CONTRACT_EXAMPLE)
    y_frame = building_from_json(CONTRACT_EXAMPLE, axis="y")
    ratio = modal_periods(y_frame)[0] / modal_periods(x_frame)[0]
    assert ratio == pytest.approx(building_module.PERIOD_RATIO_Y, rel=1e-9)
    assert y_frame.floor_mass_kg == x_frame.floor_mass_kg
    # Same strength (the ELF shears of a longer period), softer: the y frame yields later.
    assert np.all(y_frame.yield_drift_ratio > x_frame.yield_drift_ratio)
    given = building_from_json(dict(CONTRACT_EXAMPLE, first_period_y_s=1.9), axis="y")
    assert modal_periods(given)[0] == pytest.approx(1.9, rel=1e-9)
    # The x frame never reads the y key.
    assert building_from_json(dict(CONTRACT_EXAMPLE, first_period_y_s=1.9)) == x_frame


@pytest.mark.parametrize("value", [-1.0, 0.0, 25.0, "1.2", True])
def test_the_y_frame_rejects_a_bad_period(value):
    with pytest.raises(ValueError, match="first_period_y_s"):
        building_from_json(dict(CONTRACT_EXAMPLE, first_period_y_s=value), axis="y")
    with pytest.raises(ValueError, match="axis"):
        building_from_json(CONTRACT_EXAMPLE, axis="z")
