"""Floor plan and torsion of an eccentric building (clients.sim.torsion)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from clients.sim import torsion
from clients.sim.building import DEFAULT_FLOOR_MASS_KG, shear_building

FS = 200.0
X_FRAME = shear_building([4.0, 3.5, 3.5], first_period_s=0.6)
Y_FRAME = shear_building([4.0, 3.5, 3.5], first_period_s=0.7)
PLAN = torsion.FloorPlan(size_m=(30.0, 20.0), eccentricity_m=(2.0, -1.0))


def chain(plan: torsion.FloorPlan) -> tuple[np.ndarray, np.ndarray]:
    """Polar inertia (diagonal) and torsional stiffness matrices, written out by hand."""
    lx, ly = plan.size_m
    j = np.diag(np.asarray(X_FRAME.floor_mass_kg) * (lx**2 + ly**2) / 12.0)
    k1, k2, k3 = (
        np.asarray(X_FRAME.story_stiffness_n_m) * (ly / 2) ** 2
        + np.asarray(Y_FRAME.story_stiffness_n_m) * (lx / 2) ** 2
    )
    k = np.array([[k1 + k2, -k2, 0.0], [-k2, k2 + k3, -k3], [0.0, -k3, k3]])
    return j, k


def torques(shear_x: np.ndarray, shear_y: np.ndarray) -> np.ndarray:
    ex, ey = PLAN.eccentricity_m
    above = np.zeros((shear_x.shape[0], 1))
    fx = np.hstack([shear_x[:, 1:], above]) - shear_x
    fy = np.hstack([shear_y[:, 1:], above]) - shear_y
    return ex * fy - ey * fx


def test_a_held_eccentric_shear_twists_the_floors_statically():
    t = np.arange(round(20.0 * FS)) / FS
    ramp = np.clip(t / 2.0, 0.0, 1.0)[:, None]
    shear_x = ramp * np.array([3e6, 2e6, 1e6])
    shear_y = ramp * np.array([-1e6, 1e6, 2e6])
    r = torsion.simulate_torsion(PLAN, X_FRAME, Y_FRAME, shear_x, shear_y, FS)
    _, k = chain(PLAN)
    static = np.linalg.solve(k, torques(shear_x[-1:], shear_y[-1:])[0])
    np.testing.assert_allclose(r.rotation_rad[-1, 1:], static, rtol=1e-4)
    assert np.all(r.rotation_rad[:, 0] == 0.0)
    omega1 = 2 * math.pi / r.periods_s[0]
    assert np.max(np.abs(r.rotation_acc_rad_s2[-200:])) < 1e-4 * omega1**2 * np.max(np.abs(static))


def test_rotation_matches_an_independent_integration():
    t = np.arange(round(6.0 * FS)) / FS
    shear_x = np.column_stack(
        [4e6 * np.sin(2 * np.pi * 1.3 * t) * t / 6, 2e6 * np.sin(5 * t), 0 * t]
    )
    shear_y = np.column_stack(
        [1e6 * np.cos(3 * t) - 1e6, 3e6 * np.sin(2 * t) ** 2, 1e6 * np.sin(t)]
    )
    r = torsion.simulate_torsion(PLAN, X_FRAME, Y_FRAME, shear_x, shear_y, FS)
    j, k = chain(PLAN)
    w2, phi = scipy.linalg.eigh(k, j)
    zeta = X_FRAME.damping_ratio
    c = j @ phi @ np.diag(2.0 * zeta * np.sqrt(w2)) @ phi.T @ j  # modal damping
    tau = torques(shear_x, shear_y)

    def rhs(s, y):
        f = np.array([np.interp(s, t, tau[:, i]) for i in range(3)])
        return np.concatenate([y[3:], np.linalg.solve(j, f - c @ y[3:] - k @ y[:3])])

    ref = solve_ivp(rhs, (0, t[-1]), np.zeros(6), t_eval=t, rtol=1e-9, atol=1e-14, max_step=1 / FS)
    scale = np.max(np.abs(ref.y[:3]))
    assert scale > 1e-5
    np.testing.assert_allclose(r.rotation_rad[:, 1:], ref.y[:3].T, atol=1e-4 * scale)
    assert r.periods_s[0] == pytest.approx(2 * math.pi / math.sqrt(w2[0]))


def test_no_eccentricity_no_twist_and_a_far_phone_reads_more():
    t = np.arange(400) / FS
    shear = np.column_stack([np.sin(7 * t)] * 3) * 1e6
    centred = torsion.FloorPlan(size_m=(30.0, 20.0))
    assert not centred.eccentric
    r = torsion.simulate_torsion(centred, X_FRAME, Y_FRAME, shear, shear, FS)
    assert np.all(r.rotation_rad == 0.0)
    acc = np.column_stack([np.sin(3 * t), 0 * t])
    theta_acc = 0.01 * np.sin(3 * t)
    near = torsion.point_motion(acc, theta_acc, [0.0, -1.0])
    far = torsion.point_motion(acc, theta_acc, [0.0, -10.0])
    # theta x p: a counter-clockwise rotation moves a point on the -y axis along +x.
    np.testing.assert_allclose(far[:, 0], np.sin(3 * t) + 10.0 * theta_acc)
    assert np.max(np.abs(far)) > np.max(np.abs(near)) > np.max(np.abs(acc)) * 0.99


def test_plan_from_json_defaults_and_checks():
    plan = torsion.plan_from_json({}, X_FRAME)
    side = math.sqrt(DEFAULT_FLOOR_MASS_KG / torsion.FLOOR_MASS_PER_AREA_KG_M2)
    assert plan.size_m == pytest.approx((side, side)) and not plan.eccentric
    plan = torsion.plan_from_json({"plan_size_m": [40, 20], "eccentricity_m": 3}, X_FRAME)
    assert plan.size_m == (40.0, 20.0) and plan.eccentricity_m == (3.0, 0.0)
    with pytest.raises(ValueError, match="inside the plan"):
        torsion.plan_from_json({"plan_size_m": [40, 20], "eccentricity_m": [0, 12]}, X_FRAME)
    with pytest.raises(ValueError, match="eccentricity_m"):
        torsion.plan_from_json({"eccentricity_m": "big"}, X_FRAME)
    positions = np.array([plan.random_position_m(np.random.default_rng(i)) for i in range(200)])
    assert np.all(np.abs(positions) <= [20.0, 10.0])
