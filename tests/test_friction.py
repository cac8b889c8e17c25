"""Tests for clients.sim.friction (seed Ch. 2 friction models).

Reference values come from closed forms (rigid Coulomb block under a rectangular pulse), from
invariants of the physics (friction never exceeds static friction; the sliding plateau), from an
independent integrator (scipy Radau for LuGre) and from the other model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import solve_ivp

from clients.sim.friction import (
    SLIDING_SPEED_M_S,
    STICK_STIFFNESS_PER_KG,
    Contact,
    SlidingResponse,
    simulate_lugre,
    simulate_ssdfm,
    simulate_stacked,
)
from pipeline.units import STANDARD_GRAVITY_M_S2 as G

FS = 1000.0
CONTACT = Contact(mu_s=0.45, mu_k=0.4)


def harmonic_2d(peak_m_s2: float, seconds: float, fs: float = FS) -> np.ndarray:
    """Elliptical 2-D base acceleration (1.1 Hz and 1.7 Hz), scaled to a peak magnitude."""
    t = np.arange(round(seconds * fs)) / fs
    acc = np.stack([np.sin(2 * np.pi * 1.1 * t), 0.7 * np.sin(2 * np.pi * 1.7 * t + 0.5)], axis=1)
    return acc * peak_m_s2 / np.max(np.hypot(acc[:, 0], acc[:, 1]))


def random_2d(peak_m_s2: float, seconds: float, band_hz=(0.2, 5.0), seed: int = 3) -> np.ndarray:
    """Band-limited 2-D Gaussian noise scaled to a peak magnitude."""
    rng = np.random.default_rng(seed)
    sos = signal.butter(4, band_hz, btype="band", fs=FS, output="sos")
    acc = signal.sosfiltfilt(sos, rng.standard_normal((round(seconds * FS), 2)), axis=0)
    return acc * peak_m_s2 / np.max(np.hypot(acc[:, 0], acc[:, 1]))


def pulse(amp_m_s2: float, width_s: float, seconds: float, start_s: float = 0.1) -> np.ndarray:
    acc = np.zeros(round(seconds * FS))
    i0 = round(start_s * FS)
    acc[i0 : i0 + round(width_s * FS)] = amp_m_s2
    return acc


def interior(mask: np.ndarray, margin: int) -> np.ndarray:
    """Samples of ``mask`` that have ``margin`` True samples on each side."""
    out = mask.copy()
    for k in range(1, margin + 1):
        out[k:] &= mask[:-k]
        out[:-k] &= mask[k:]
    out[:margin] = False
    out[-margin:] = False
    return out


# ----------------------------------------------------------------------------------------------
# Configuration errors


@pytest.mark.parametrize(("mu_s", "mu_k"), [(0.3, 0.4), (0.4, 0.0), (0.4, -0.1), (math.nan, 0.2)])
def test_contact_rejects_bad_coefficients(mu_s, mu_k):
    with pytest.raises(ValueError, match="mu"):
        Contact(mu_s=mu_s, mu_k=mu_k)


def test_contact_accepts_equal_coefficients_and_reports_limits():
    c = Contact(mu_s=0.3, mu_k=0.3)
    assert c.critical_acc_m_s2 == pytest.approx(0.3 * G)
    assert c.sliding_acc_m_s2 == pytest.approx(0.3 * G)


@pytest.mark.parametrize("model", [simulate_ssdfm, simulate_lugre])
def test_models_reject_bad_input(model):
    acc = np.zeros((100, 2))
    with pytest.raises(ValueError, match="shape"):
        model(np.zeros((100, 3)), FS, CONTACT)
    with pytest.raises(ValueError, match="non-finite"):
        model(np.full(100, np.nan), FS, CONTACT)
    with pytest.raises(ValueError, match="fs"):
        model(acc, 0.0, CONTACT)
    with pytest.raises(ValueError, match="at least 2"):
        model(np.zeros(1), FS, CONTACT)
    with pytest.raises(ValueError, match="Contact"):
        model(acc, FS, (0.45, 0.4))
    with pytest.raises(ValueError, match="shape"):
        model(acc, FS, CONTACT, base_acc_z_m_s2=np.zeros(99))
    with pytest.raises(ValueError, match="leave the surface"):
        model(acc, FS, CONTACT, base_acc_z_m_s2=np.full(100, -1.2 * G))
    with pytest.raises(ValueError, match="max_step_s"):
        model(acc, FS, CONTACT, max_step_s=0.0)


def test_stacked_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        simulate_stacked(np.zeros((10, 3)), FS, CONTACT, CONTACT)
    with pytest.raises(ValueError, match="n_substeps"):
        simulate_stacked(np.zeros(10), FS, CONTACT, CONTACT, n_substeps=0)


# ----------------------------------------------------------------------------------------------
# Output shape, immutability


def test_output_sampled_at_input_instants_and_inputs_untouched():
    acc = harmonic_2d(6.0, 3.0)
    acc_z = np.full(acc.shape[0], 0.5)
    before, before_z = acc.copy(), acc_z.copy()
    r = simulate_ssdfm(acc, FS, CONTACT, base_acc_z_m_s2=acc_z)
    np.testing.assert_array_equal(acc, before)
    np.testing.assert_array_equal(acc_z, before_z)
    assert isinstance(r, SlidingResponse)
    n = acc.shape[0]
    assert r.t_s.shape == (n,) and r.acc_m_s2.shape == (n, 2)
    assert r.vel_rel_m_s.shape == (n, 2) and r.disp_rel_m.shape == (n, 2)
    np.testing.assert_allclose(r.t_s, np.arange(n) / FS)
    np.testing.assert_array_equal(r.sliding, r.rel_speed_m_s > SLIDING_SPEED_M_S)
    assert not r.acc_m_s2.flags.writeable


def test_one_dimensional_input_is_the_x_axis():
    acc = pulse(6.0, 0.3, 1.0)
    r1 = simulate_ssdfm(acc, FS, CONTACT)
    r2 = simulate_ssdfm(np.stack([acc, np.zeros_like(acc)], axis=1), FS, CONTACT)
    np.testing.assert_array_equal(r1.vel_rel_m_s, r2.vel_rel_m_s)
    assert np.all(r1.vel_rel_m_s[:, 1] == 0.0)


# ----------------------------------------------------------------------------------------------
# Below the static limit the block never slides


@pytest.mark.parametrize(
    "acc",
    [harmonic_2d(0.95 * CONTACT.critical_acc_m_s2, 20.0),
     random_2d(0.93 * CONTACT.critical_acc_m_s2, 20.0)],
    ids=["harmonic", "random"],
)  # fmt: skip
def test_ssdfm_never_slides_below_static_limit(acc):
    # 0.93-0.95 mu_s g is above mu_k g, so a model that broke away at kinetic friction fails.
    r = simulate_ssdfm(acc, FS, CONTACT)
    assert not r.sliding.any()
    assert not r.model_sliding.any()
    # Stuck means the block moves with the base: its relative speed is only the compliance of
    # the sticking spring (about jerk / K) and it feels the base acceleration.
    jerk = np.max(np.hypot(*np.diff(acc, axis=0).T)) * FS
    assert r.peak_rel_speed_m_s < 2.0 * jerk / STICK_STIFFNESS_PER_KG
    # (after 50 ms: the spring starts in static equilibrium and needs a few ms to pick up a base
    # acceleration that is already changing at t = 0)
    np.testing.assert_allclose(r.acc_m_s2[50:], acc[50:], atol=0.02 * CONTACT.critical_acc_m_s2)


def test_downward_vertical_acceleration_lowers_the_static_limit():
    # z up: a floor accelerating downward at 3 m/s^2 unloads the block (N = g - 3), so a base
    # acceleration of 0.8 mu_s g that is safe on a still floor makes it slide.
    acc = harmonic_2d(0.8 * CONTACT.critical_acc_m_s2, 5.0)
    assert not simulate_ssdfm(acc, FS, CONTACT).sliding.any()
    down = np.full(acc.shape[0], -3.0)
    assert simulate_ssdfm(acc, FS, CONTACT, base_acc_z_m_s2=down).sliding.any()
    up = np.full(acc.shape[0], +3.0)
    assert not simulate_ssdfm(1.2 * acc, FS, CONTACT, base_acc_z_m_s2=up).sliding.any()


# ----------------------------------------------------------------------------------------------
# The sliding plateau (seed Eq. 3-15, 3-16)


@pytest.mark.parametrize("acc_z", [0.0, 2.5])
def test_ssdfm_plateau_is_mu_k_times_normal_acceleration(acc_z):
    acc = harmonic_2d(2.0 * CONTACT.critical_acc_m_s2, 10.0)
    r = simulate_ssdfm(acc, FS, CONTACT, base_acc_z_m_s2=np.full(acc.shape[0], acc_z))
    inside = interior(r.sliding, margin=20)
    assert inside.sum() > 1000
    plateau = np.hypot(r.acc_m_s2[inside, 0], r.acc_m_s2[inside, 1])
    np.testing.assert_allclose(plateau, CONTACT.mu_k * (G + acc_z), rtol=0.01)


def test_lugre_plateau_without_viscous_term():
    acc = harmonic_2d(2.0 * CONTACT.critical_acc_m_s2, 6.0)[:, 0]
    r = simulate_lugre(acc, FS, CONTACT, sigma2_per_kg=0.0)
    inside = interior(r.sliding, margin=20)
    assert inside.sum() > 500
    np.testing.assert_allclose(np.abs(r.acc_m_s2[inside, 0]), CONTACT.mu_k * G, rtol=0.01)


def test_friction_never_exceeds_static_friction():
    acc = random_2d(1.5 * CONTACT.critical_acc_m_s2, 20.0, band_hz=(0.2, 8.0))
    r = simulate_ssdfm(acc, FS, CONTACT)
    assert r.sliding.any()
    force = np.hypot(r.acc_m_s2[:, 0], r.acc_m_s2[:, 1])
    assert np.max(force) <= CONTACT.critical_acc_m_s2 * 1.001


# ----------------------------------------------------------------------------------------------
# Closed form: rectangular pulse from rest


@pytest.mark.parametrize(
    "model",
    [simulate_ssdfm, lambda a, fs, c: simulate_lugre(a, fs, c, sigma2_per_kg=0.0)],
    ids=["ssdfm", "lugre"],
)
def test_rectangular_pulse_matches_coulomb_closed_form(model):
    amp, width, start = 6.0, 1.0, 0.1
    r = model(pulse(amp, width, 3.0, start), FS, CONTACT)
    slide_acc = CONTACT.mu_k * G
    v_peak = (amp - slide_acc) * width
    t_stop = width + v_peak / slide_acc  # measured from the pulse start
    slip = 0.5 * v_peak * t_stop  # area of the relative-velocity triangle

    v = r.vel_rel_m_s[:, 0]  # the block lags the base: relative velocity is negative
    i_peak = int(np.argmin(v))
    assert -v[i_peak] == pytest.approx(v_peak, rel=0.01)
    assert r.t_s[i_peak] - start == pytest.approx(width, abs=2e-3)
    stopped = i_peak + int(np.argmax(v[i_peak:] >= 0.0))
    assert r.t_s[stopped] - start == pytest.approx(t_stop, abs=5e-3)
    assert -r.disp_rel_m[-1, 0] == pytest.approx(slip, rel=0.01)
    # After the stop the block rests on the base.
    assert np.max(np.abs(v[stopped + 50 :])) < 1e-3


def _rotation(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


# The two tests below are for SSDFM, the scenario generator's model: the seed's LuGre applies
# its Stribeck curve per component (Eq. 2-8), so it is not exactly isotropic.


def test_constant_force_of_known_direction_slides_the_block_along_it():
    # Base acceleration a along 30 deg, |a| > mu_s g, for 1 s: in the base's frame a constant
    # force -m a, so the block slides straight along -a with relative acceleration
    # (|a| - mu_k g), then decelerates at mu_k g and stops (rigid Coulomb, closed form).
    amp, width, start, direction = 6.0, 1.0, 0.1, 30.0
    unit = _rotation(direction)[:, 0]
    acc = pulse(amp, width, 3.0, start)[:, None] * unit
    r = simulate_ssdfm(acc, FS, CONTACT)
    along = -(r.vel_rel_m_s @ unit)  # speed along -a
    across = r.vel_rel_m_s @ np.array([-unit[1], unit[0]])
    pushing = (r.t_s > start + 0.02) & (r.t_s < start + width)
    slope = np.polyfit(r.t_s[pushing], along[pushing], 1)[0]
    assert slope == pytest.approx(amp - CONTACT.mu_k * G, rel=1e-3)
    v_peak = (amp - CONTACT.mu_k * G) * width
    assert np.max(along) == pytest.approx(v_peak, rel=0.01)
    assert np.max(np.abs(across)) < 1e-6 * v_peak
    t_stop = width + v_peak / (CONTACT.mu_k * G)
    slip = -(r.disp_rel_m[-1] @ unit)
    assert slip == pytest.approx(0.5 * v_peak * t_stop, rel=0.01)


@pytest.mark.parametrize("direction", [90.0, 37.0])
def test_motion_along_one_direction_reproduces_the_one_dimensional_run(direction):
    # Friction is isotropic: a record along any horizontal direction gives the 1-D response
    # along that direction, nothing across it.
    acc = random_2d(1.5 * CONTACT.critical_acc_m_s2, 6.0)[:, 0]
    one = simulate_ssdfm(acc, FS, CONTACT)
    rot = _rotation(direction)
    two = simulate_ssdfm(acc[:, None] * rot[:, 0], FS, CONTACT)
    assert one.sliding.any() and not one.sliding.all()
    back = two.vel_rel_m_s @ rot  # into the record's own axes
    np.testing.assert_allclose(back[:, 0], one.vel_rel_m_s[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(back[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(two.disp_rel_m @ rot[:, 0], one.disp_rel_m[:, 0], atol=1e-9)
    np.testing.assert_allclose(two.acc_m_s2 @ rot[:, 0], one.acc_m_s2[:, 0], atol=1e-7)
    np.testing.assert_array_equal(two.sliding, one.sliding)


# ----------------------------------------------------------------------------------------------
# Continuity and step-size convergence


def test_relative_motion_is_continuous_across_transitions():
    fs = 5000.0
    t = np.arange(round(8.0 * fs)) / fs
    acc = np.stack([6.0 * np.sin(2 * np.pi * 1.3 * t), 2.0 * np.sin(2 * np.pi * 2.1 * t)], axis=1)
    r = simulate_ssdfm(acc, fs, CONTACT)
    n_transitions = np.count_nonzero(np.diff(r.sliding.astype(int)))
    assert n_transitions >= 10
    # Friction never exceeds mu_s g, so the relative velocity changes per sample by at most
    # dt * (mu_s g + |a_base|): a velocity reset at a transition would break this.
    dv = np.hypot(*np.diff(r.vel_rel_m_s, axis=0).T)
    a_max = np.maximum(np.hypot(*acc[:-1].T), np.hypot(*acc[1:].T))
    assert np.all(dv <= (1.001 * CONTACT.critical_acc_m_s2 + a_max) / fs)
    # Displacement is the integral of velocity (trapezoid, error ~ dt^2 * relative acc).
    dx = np.diff(r.disp_rel_m, axis=0)
    trap = 0.5 * (r.vel_rel_m_s[1:] + r.vel_rel_m_s[:-1]) / fs
    assert np.max(np.abs(dx - trap)) < 20.0 / fs**2


def test_ssdfm_internal_step_converged():
    acc = random_2d(1.3 * CONTACT.critical_acc_m_s2, 15.0, band_hz=(0.2, 8.0))
    coarse = simulate_ssdfm(acc, FS, CONTACT)  # 1 ms, one step per sample
    fine = simulate_ssdfm(acc, FS, CONTACT, max_step_s=1e-5)
    assert coarse.sliding.any()
    np.testing.assert_allclose(coarse.vel_rel_m_s, fine.vel_rel_m_s, rtol=0, atol=2e-6)
    np.testing.assert_allclose(coarse.disp_rel_m, fine.disp_rel_m, rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# LuGre: integrator check and agreement with SSDFM


def test_lugre_matches_scipy_radau():
    t = np.arange(1500) / FS
    acc = np.stack([6 * np.sin(2 * np.pi * 1.3 * t), 3 * np.sin(2 * np.pi * 0.7 * t + 1)], axis=1)
    s0, s2, vs = 5e4, 0.4, 1e-3
    s1 = math.sqrt(s0)
    fc, fs_ = CONTACT.mu_k * G, CONTACT.mu_s * G

    def rhs(tt, y):
        vx, vy, zx, zy = y[:4]
        bx, by = np.interp(tt, t, acc[:, 0]), np.interp(tt, t, acc[:, 1])
        sp = math.hypot(vx, vy)
        gx = fc + (fs_ - fc) * math.exp(-((vx / vs) ** 2))
        gy = fc + (fs_ - fc) * math.exp(-((vy / vs) ** 2))
        zdx, zdy = vx - s0 * sp / gx * zx, vy - s0 * sp / gy * zy
        fx, fy = -s0 * zx - s1 * zdx - s2 * vx, -s0 * zy - s1 * zdy - s2 * vy
        return [fx - bx, fy - by, zdx, zdy, vx, vy]

    y0 = [0.0, 0.0, -acc[0, 0] / s0, -acc[0, 1] / s0, 0.0, 0.0]  # bristles carry sample 0
    ref = solve_ivp(rhs, (0, t[-1]), y0, method="Radau", t_eval=t, rtol=1e-8, atol=1e-11,
                    max_step=1e-3)  # fmt: skip
    assert ref.success
    r = simulate_lugre(acc, FS, CONTACT)
    assert r.peak_rel_speed_m_s > 0.3
    np.testing.assert_allclose(r.vel_rel_m_s, ref.y[0:2].T, rtol=0, atol=5e-5)
    np.testing.assert_allclose(r.disp_rel_m, ref.y[4:6].T, rtol=0, atol=1e-6)


def test_ssdfm_and_lugre_agree_on_peak_slip():
    # Both reduce to Coulomb sliding once |v| >> v_s (LuGre's viscous term off here). What is
    # left is the compliance of the contact: LuGre's bristles creep under a rising sub-static
    # force and reach the Stribeck range early, so LuGre breaks away a little sooner and slips
    # more (2-4 % over 0.7-2 Hz at 1.3-2.5 mu_s g). That share must shrink with stiffer bristles,
    # which is what separates it from a modelling error.
    t = np.arange(8000) / FS
    acc = 1.8 * CONTACT.critical_acc_m_s2 * np.sin(2 * np.pi * 1.1 * t)
    ss = simulate_ssdfm(acc, FS, CONTACT).peak_slip_m
    lg = simulate_lugre(acc, FS, CONTACT, sigma2_per_kg=0.0).peak_slip_m
    lg_stiff = simulate_lugre(acc, FS, CONTACT, sigma2_per_kg=0.0, sigma0_per_kg=5e5).peak_slip_m
    assert ss > 0.1
    assert lg == pytest.approx(ss, rel=0.04)
    assert lg_stiff == pytest.approx(ss, rel=0.01)
    assert abs(lg_stiff - ss) < 0.5 * abs(lg - ss)


def coulomb_2d(acc_fn, seconds: float, contact: Contact, t_out: np.ndarray) -> np.ndarray:
    """Relative displacement of a rigid Coulomb block (no compliance), event-driven reference.

    Stuck while |a| <= mu_s g; sliding in polar form (speed, direction), where the speed is
    smooth and crosses zero at a stop, integrated by DOP853 at tight tolerance.
    """
    g, lim = G, contact.mu_s * G
    disp = np.zeros((t_out.size, 2))
    t, x = 0.0, np.zeros(2)

    def rhs(s, y):
        ax, ay = acc_fn(s)
        c, sn = math.cos(y[1]), math.sin(y[1])
        return [-contact.mu_k * g - (ax * c + ay * sn), (ax * sn - ay * c) / y[0], y[0] * c,
                y[0] * sn]  # fmt: skip

    def at_rest(s, y):
        return y[0] - 1e-9

    at_rest.terminal, at_rest.direction = True, -1.0
    while t < seconds:
        grid = np.arange(t, seconds, 1e-4)
        over = np.hypot(*acc_fn(grid)) > lim
        t_on = seconds if not over.any() else float(grid[np.argmax(over)])
        disp[(t_out >= t) & (t_out < t_on)] = x
        t = t_on
        while t < seconds:  # slide, possibly through rest while |a| > mu_s g
            a = np.asarray(acc_fn(t))
            y0 = [max(np.hypot(*a) - contact.mu_k * g, 1e-3) * 1e-8, math.atan2(-a[1], -a[0]), *x]
            sol = solve_ivp(rhs, (t + 1e-8, seconds), y0, method="DOP853", rtol=1e-10,
                            atol=1e-13, events=at_rest, dense_output=True)  # fmt: skip
            inside = (t_out >= t) & (t_out < sol.t[-1])
            disp[inside] = sol.sol(t_out[inside])[2:4].T
            t, x = float(sol.t[-1]), sol.y[2:4, -1].copy()
            if sol.status != 1 or np.hypot(*acc_fn(t)) <= lim:
                break
    return disp


def test_ssdfm_matches_rigid_coulomb_in_2d():
    # 1.3 mu_s g: the block stops and restarts often, and its velocity swings close to zero
    # without stopping (a 2-D feature: a model that sticks at every near-zero pass is ~15 % off).
    scale = 1.3 * CONTACT.critical_acc_m_s2 / np.max(np.hypot(*harmonic_2d(1.0, 8.0).T))

    def acc_fn(t):
        t = np.asarray(t, dtype=float)
        return (
            scale * np.sin(2 * np.pi * 1.1 * t),
            scale * 0.7 * np.sin(2 * np.pi * 1.7 * t + 0.5),
        )

    acc = np.stack(acc_fn(np.arange(8000) / FS), axis=1)
    r = simulate_ssdfm(acc, FS, CONTACT)
    ref = coulomb_2d(acc_fn, 8.0, CONTACT, r.t_s)
    assert r.sliding.any() and not r.sliding.all()
    ref_peak = float(np.max(np.hypot(*ref.T)))
    assert r.peak_slip_m == pytest.approx(ref_peak, rel=0.01)
    # The sticking spring's compliance (about F_s / K = 0.09 mm) bounds the difference.
    assert np.max(np.abs(r.disp_rel_m - ref)) < 1e-3


def test_spring_preload_removes_the_catch_transient():
    # At a stop, the seed's spring anchored at the stop point lets the block slide back while it
    # loads; anchored to carry the base acceleration it does not.
    t = np.arange(6000) / FS
    acc = 1.5 * CONTACT.critical_acc_m_s2 * np.sin(2 * np.pi * 1.1 * t)
    peaks = []
    for preload in (True, False):
        r = simulate_ssdfm(acc, FS, CONTACT, preload_spring=preload)
        stuck = ~r.model_sliding
        assert r.model_sliding.any() and stuck[1000:].any()
        peaks.append(float(np.max(r.rel_speed_m_s[stuck])))
    assert peaks[0] < 2e-3 < peaks[1]


# ----------------------------------------------------------------------------------------------
# Double-stacked bodies (seed §2.1.3)


def test_grippy_phone_rides_a_sliding_table():
    table, phone = Contact(mu_s=0.3, mu_k=0.25), Contact(mu_s=0.6, mu_k=0.5)
    floor = harmonic_2d(0.6 * G, 8.0)
    r = simulate_stacked(floor, FS, table, phone)
    assert r.table.sliding_fraction > 0.5
    assert not r.phone.model_sliding.any()
    # Stuck, the phone still follows the table through its compliant sticking spring; where the
    # sliding table's acceleration swings round quickly this lag can briefly exceed 0.01 m/s.
    assert r.phone.peak_rel_speed_m_s < 0.02
    assert r.phone.sliding_fraction < 0.005
    np.testing.assert_allclose(r.phone_vel_rel_floor_m_s, r.table.vel_rel_m_s + r.phone.vel_rel_m_s)
    # Riding the table, the phone moves relative to the floor as the table does.
    np.testing.assert_allclose(r.phone_disp_rel_floor_m, r.table.disp_rel_m, atol=2e-4)


def test_slippery_phone_on_a_stuck_table_slides_as_on_the_floor():
    table, phone = Contact(mu_s=0.6, mu_k=0.5), Contact(mu_s=0.2, mu_k=0.15)
    floor = harmonic_2d(0.4 * G, 8.0)
    r = simulate_stacked(floor, FS, table, phone)
    assert not r.table.sliding.any()
    direct = simulate_ssdfm(floor, FS, phone)
    assert r.phone.sliding.any()
    assert r.phone.peak_slip_m == pytest.approx(direct.peak_slip_m, rel=0.01)
