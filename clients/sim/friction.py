"""Phone-on-furniture friction physics: a rigid block on a moving horizontal base (seed Ch. 2).

Two 2-D friction models turn the absolute horizontal acceleration of a surface into the motion of
an unconstrained block (a phone, or a table) lying on it:

- :func:`simulate_ssdfm`, the modified sticking-spring-damper friction model (SSDFM, seed §2.1.2):
  Coulomb sliding (seed Eq. 2-9), a sticking spring and damper while stuck (seed Eq. 2-13), the
  micro-slip rule at incipient sliding (seed Eq. 2-10), 1/20 sub-steps at every transition, and a
  time-varying normal force from vertical acceleration (seed Eq. 2-18..2-20). This is the model
  the scenario generator uses.
- :func:`simulate_lugre`, the 2-D LuGre bristle model (seed Eq. 2-6..2-8), kept as a reference.

:func:`simulate_stacked` chains two SSDFM runs for a phone on a table on a floor (seed §2.1.3).

Conventions
-----------
Everything is per unit mass: friction forces are divided by the block's mass, so the seed's
constants for m = 1 kg (K = 50,000 N/m, C = 191 N s/m, sigma0 = 50,000 N/m, ...) are used as
s^-2 and s^-1 and the block's mass never appears. The base acceleration is the surface's
ABSOLUTE acceleration, sampled at ``fs`` Hz and interpolated linearly between samples. The block
starts moving with the base (zero relative velocity and displacement), stuck if the first sample
is below the static limit, with its sticking spring (or bristles) already carrying that sample.

Relative quantities are block minus base. The block's absolute horizontal acceleration (what a
phone's accelerometer senses horizontally) equals the friction force per unit mass (seed
Eq. 2-2 / 3-13); while the block slides it is the plateau ``mu_k * g`` (seed Eq. 3-15, 3-16).

Vertical acceleration uses z UP positive. The seed writes the normal force as m (g - w_z'')
(seed Eq. 2-18..2-20) with its own sign convention; with z up, an upward floor acceleration
presses the block down harder, so here the normal force per unit mass is ``g + a_z``. Separation
(``g + a_z <= 0``) is outside the model and raises ``ValueError``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.linalg

from pipeline.checks import sampling_rate_hz
from pipeline.units import STANDARD_GRAVITY_M_S2

SLIDING_SPEED_M_S = 0.01
"""Relative speed above which a sample is annotated as sliding (seed §2.3.2 and §3.5)."""

MICRO_SLIP_SPEED_M_S = 1.0e-4
"""Relative speed (0.1 mm/s) below which friction follows the external force (seed Eq. 2-10)."""

STICK_STIFFNESS_PER_KG = 50_000.0
"""Sticking-spring stiffness K/m in s^-2 (seed §2.2: 50,000 N/m for m = 1 kg)."""

STICK_DAMPING_PER_KG = 191.0
"""Sticking-damper coefficient C/m in s^-1 (seed §2.2: 191 N s/m for m = 1 kg)."""

TRANSITION_SUBSTEPS = 20
"""Sub-steps per internal step around a transition (seed §2.1.2, Fig. 2-2 and §2.2.2)."""

SSDFM_MAX_STEP_S = 1.0e-3
"""Default upper bound on the SSDFM internal step, s (see :func:`simulate_ssdfm`)."""

LUGRE_SIGMA0_PER_KG = 50_000.0
"""LuGre bristle stiffness sigma0/m in s^-2 (seed §2.2.3)."""

LUGRE_SIGMA2_PER_KG = 0.4
"""LuGre viscous coefficient sigma2/m in s^-1 (seed §2.2.3)."""

LUGRE_STRIBECK_SPEED_M_S = 1.0e-3
"""LuGre Stribeck velocity v_s, m/s (seed §2.2.3)."""

LUGRE_MAX_STEP_S = 1.0e-4
"""Default upper bound on the LuGre internal step, s (the seed's 0.1 ms)."""

# A coarse sliding step is split into sub-steps when the relative speed is within this many
# steps' worth of the largest possible deceleration of zero: the velocity may reverse (or, in
# 2-D, turn quickly) inside the step, which a plain Runge-Kutta step would smear.
_NEAR_STOP_STEPS = 3.0

_NEWTON_MAX_ITER = 50


@dataclass(frozen=True)
class Contact:
    """Friction coefficients of one block-on-surface contact.

    ``mu_s`` is the static coefficient (slip starts when the inertial force exceeds
    ``mu_s`` times the normal force, seed Eq. 2-12 / 2-16) and ``mu_k`` the kinetic one (sliding
    friction, seed Eq. 2-9). Both are dimensionless and must satisfy ``0 < mu_k <= mu_s``.
    """

    mu_s: float
    mu_k: float

    def __post_init__(self) -> None:
        for name in ("mu_s", "mu_k"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"Contact.{name} must be a finite number, got {value!r}.")
        if not 0.0 < self.mu_k <= self.mu_s:
            raise ValueError(
                f"Contact needs 0 < mu_k <= mu_s, got mu_s={self.mu_s!r}, mu_k={self.mu_k!r}."
            )

    @property
    def critical_acc_m_s2(self) -> float:
        """Base acceleration at which slip starts on a level, vertically still base (Eq. 2-16)."""
        return self.mu_s * STANDARD_GRAVITY_M_S2

    @property
    def sliding_acc_m_s2(self) -> float:
        """The block's acceleration while sliding on a vertically still base (seed Eq. 3-15)."""
        return self.mu_k * STANDARD_GRAVITY_M_S2


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class SlidingResponse:
    """A block's response to base motion, sampled at the input instants ``t = i / fs``.

    Attributes
    ----------
    t_s : (n,) sample times, s.
    acc_m_s2 : (n, 2) absolute horizontal acceleration of the block, m/s^2 (x, y).
    vel_rel_m_s : (n, 2) block velocity relative to its base, m/s.
    disp_rel_m : (n, 2) block displacement relative to its base, m.
    model_sliding : (n,) the friction model's own state (True: on the sliding branch), or None
        for a model without a discrete state (LuGre). SSDFM's sticking spring is compliant, so
        a stuck block can briefly move faster than SLIDING_SPEED_M_S relative to a base whose
        acceleration changes abruptly (a sliding table's, say); this flag tells the two apart.
    sliding : (n,) True where ``|vel_rel| > SLIDING_SPEED_M_S`` (the seed's annotation rule).

    The arrays are read-only.
    """

    t_s: np.ndarray
    acc_m_s2: np.ndarray
    vel_rel_m_s: np.ndarray
    disp_rel_m: np.ndarray
    model_sliding: np.ndarray | None = None
    sliding: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        speed = np.hypot(self.vel_rel_m_s[:, 0], self.vel_rel_m_s[:, 1])
        object.__setattr__(self, "sliding", _readonly(speed > SLIDING_SPEED_M_S))
        for name in ("t_s", "acc_m_s2", "vel_rel_m_s", "disp_rel_m", "model_sliding"):
            if getattr(self, name) is not None:
                # Own read-only copies, so a caller's arrays are never frozen or aliased.
                object.__setattr__(self, name, _readonly(np.array(getattr(self, name))))

    @property
    def rel_speed_m_s(self) -> np.ndarray:
        """(n,) magnitude of the relative velocity, m/s."""
        return np.hypot(self.vel_rel_m_s[:, 0], self.vel_rel_m_s[:, 1])

    @property
    def peak_slip_m(self) -> float:
        """Largest distance of the block from its starting point on the base, m."""
        return float(np.max(np.hypot(self.disp_rel_m[:, 0], self.disp_rel_m[:, 1])))

    @property
    def peak_rel_speed_m_s(self) -> float:
        """Largest relative speed, m/s."""
        return float(np.max(self.rel_speed_m_s))

    @property
    def sliding_fraction(self) -> float:
        """Fraction of samples annotated as sliding."""
        return float(np.mean(self.sliding))


@dataclass(frozen=True)
class StackedResponse:
    """A phone on a table on a floor (seed §2.1.3).

    ``table`` is relative to the floor, ``phone`` relative to the table. The phone's motion
    relative to the floor is the sum of the two relative motions (exact, since all three share
    one horizontal frame).
    """

    table: SlidingResponse
    phone: SlidingResponse

    @property
    def phone_vel_rel_floor_m_s(self) -> np.ndarray:
        """(n, 2) phone velocity relative to the floor, m/s."""
        return self.table.vel_rel_m_s + self.phone.vel_rel_m_s

    @property
    def phone_disp_rel_floor_m(self) -> np.ndarray:
        """(n, 2) phone displacement relative to the floor, m."""
        return self.table.disp_rel_m + self.phone.disp_rel_m


# --------------------------------------------------------------------------------------------
# Input checks


def _check_base_acc(base_acc_m_s2: object, name: str) -> tuple[np.ndarray, np.ndarray]:
    acc = np.asarray(base_acc_m_s2, dtype=float)
    if acc.ndim == 1:
        ax, ay = acc, np.zeros_like(acc)
    elif acc.ndim == 2 and acc.shape[1] == 2:
        ax, ay = acc[:, 0], acc[:, 1]
    else:
        raise ValueError(f"{name} must have shape (n,) or (n, 2), got {acc.shape}.")
    if acc.shape[0] < 2:
        raise ValueError(f"{name} needs at least 2 samples, got {acc.shape[0]}.")
    if not np.all(np.isfinite(acc)):
        raise ValueError(f"{name} contains non-finite values.")
    return np.array(ax, dtype=float), np.array(ay, dtype=float)


def _normal_acc(base_acc_z_m_s2: object, n: int) -> np.ndarray:
    """Normal force per unit mass, g + a_z with z up (seed Eq. 2-18..2-20, sign noted above)."""
    if base_acc_z_m_s2 is None:
        return np.full(n, STANDARD_GRAVITY_M_S2)
    acc_z = np.asarray(base_acc_z_m_s2, dtype=float)
    if acc_z.shape != (n,):
        raise ValueError(f"base_acc_z_m_s2 must have shape ({n},), got {acc_z.shape}.")
    if not np.all(np.isfinite(acc_z)):
        raise ValueError("base_acc_z_m_s2 contains non-finite values.")
    normal = STANDARD_GRAVITY_M_S2 + acc_z
    if np.min(normal) <= 0.0:
        raise ValueError(
            "base_acc_z_m_s2 reaches "
            f"{float(np.min(acc_z)):.3f} m/s^2 (z up): the block would leave the surface, "
            "which the friction models do not cover."
        )
    return normal


def _check_positive(value: float, name: str) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}.")
    return float(value)


def _steps_per_sample(fs: float, max_step_s: float) -> int:
    _check_positive(max_step_s, "max_step_s")
    return max(1, math.ceil(1.0 / (fs * max_step_s) - 1e-9))


def _response(fs: float, out: np.ndarray, model_sliding: np.ndarray | None) -> SlidingResponse:
    n = out.shape[0]
    return SlidingResponse(
        t_s=np.arange(n) / fs,
        acc_m_s2=np.ascontiguousarray(out[:, 0:2]),
        vel_rel_m_s=np.ascontiguousarray(out[:, 2:4]),
        disp_rel_m=np.ascontiguousarray(out[:, 4:6]),
        model_sliding=model_sliding,
    )


# --------------------------------------------------------------------------------------------
# SSDFM


@lru_cache(maxsize=64)
def _stick_transition(k: float, c: float, dt: float) -> tuple[float, ...]:
    """Exact one-step map of the sticking spring-damper with linearly varying base acceleration.

    While stuck, the spring deflection q = X - X_st obeys q'' + c q' + k q = -a(t) (seed
    Eq. 2-13 in Eq. 2-2, per unit mass). With a(t) linear over the step (first-order hold) the
    step is exact: [q, q'] at the end = Phi [q, q'] + G a_start + H (a_end - a_start). The eight
    numbers come from the exponential of the augmented matrix.
    """
    m = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k, -c, -1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0 / dt],
            [0.0, 0.0, 0.0, 0.0],
        ]
    )
    e = scipy.linalg.expm(m * dt)
    return tuple(float(v) for v in (*e[0, :], *e[1, :]))


class _Ssdfm:
    """State machine of seed §2.1.2 for one block, advanced in place (scalar code for speed)."""

    __slots__ = (
        "c",
        "dt",
        "dts",
        "k",
        "micro",
        "mu_k",
        "mu_s",
        "n_sub",
        "phi",
        "phis",
        "preload",
        "stuck",
        "vx",
        "vy",
        "x0x",
        "x0y",
        "xx",
        "xy",
    )

    def __init__(
        self, k: float, c: float, mu_s: float, mu_k: float, dt: float, n_sub: int, preload: bool
    ) -> None:
        self.k, self.c, self.mu_s, self.mu_k, self.preload = k, c, mu_s, mu_k, preload
        self.dt, self.dts, self.n_sub = dt, dt / n_sub, n_sub
        self.phi = _stick_transition(k, c, dt)
        self.phis = _stick_transition(k, c, dt / n_sub)
        self.stuck, self.micro = True, False
        self.xx = self.xy = self.vx = self.vy = 0.0
        self.x0x = self.x0y = 0.0  # spring anchor X_st (seed Eq. 2-13)

    # ---- friction per unit mass = block absolute acceleration ------------------------------

    def friction(self, ax: float, ay: float, gn: float) -> tuple[float, float]:
        if self.stuck:
            return (
                -self.k * (self.xx - self.x0x) - self.c * self.vx,
                -self.k * (self.xy - self.x0y) - self.c * self.vy,
            )
        if self.micro:
            a = math.hypot(ax, ay)
            f = self.mu_k * gn / a if a > 0.0 else 0.0
            return f * ax, f * ay
        s = math.hypot(self.vx, self.vy)
        f = -self.mu_k * gn / s if s > 0.0 else 0.0
        return f * self.vx, f * self.vy

    # ---- one internal step, t -> t + dt, inputs linear between the given end values ---------

    def step(self, ax0, ay0, ax1, ay1, g0, g1):
        if self.stuck:
            self._stick_exact(self.phi, ax0, ay0, ax1, ay1)
            fx, fy = self.friction(ax1, ay1, g1)
            if fx * fx + fy * fy <= (self.mu_s * g1) ** 2:
                return
            # Slip starts inside this step (seed step 2.2): redo it in 1/20 sub-steps so the
            # onset is placed to within dt/20.
            self._undo_stick(self.phi, ax0, ay0, ax1, ay1)
            self._substeps(ax0, ay0, ax1, ay1, g0, g1)
            return
        speed = math.hypot(self.vx, self.vy)
        reach = self._max_rel_acc(ax0, ay0, ax1, ay1, g0, g1)
        if not self.micro and speed > _NEAR_STOP_STEPS * self.dt * reach:
            self._slide_rk4(self.dt, ax0, ay0, ax1, ay1, g0, g1)
        else:
            self._substeps(ax0, ay0, ax1, ay1, g0, g1)

    # ---- pieces ---------------------------------------------------------------------------

    def _max_rel_acc(self, ax0, ay0, ax1, ay1, g0, g1):
        """Bound on |relative acceleration| while sliding over a step (input linear in between)."""
        return self.mu_k * max(g0, g1) + math.sqrt(
            max(ax0 * ax0 + ay0 * ay0, ax1 * ax1 + ay1 * ay1)
        )

    def _stick_exact(self, p, ax0, ay0, ax1, ay1):
        qx, qy = self.xx - self.x0x, self.xy - self.x0y
        vx, vy = self.vx, self.vy
        dax, day = ax1 - ax0, ay1 - ay0
        self.xx = self.x0x + p[0] * qx + p[1] * vx + p[2] * ax0 + p[3] * dax
        self.vx = p[4] * qx + p[5] * vx + p[6] * ax0 + p[7] * dax
        self.xy = self.x0y + p[0] * qy + p[1] * vy + p[2] * ay0 + p[3] * day
        self.vy = p[4] * qy + p[5] * vy + p[6] * ay0 + p[7] * day

    def _undo_stick(self, p, ax0, ay0, ax1, ay1):
        # Invert the exact affine map (Phi is a 2x2 matrix exponential, always invertible).
        det = p[0] * p[5] - p[1] * p[4]
        dax, day = ax1 - ax0, ay1 - ay0
        for axis in (0, 1):
            if axis == 0:
                q1, v1, a0, da = self.xx - self.x0x, self.vx, ax0, dax
            else:
                q1, v1, a0, da = self.xy - self.x0y, self.vy, ay0, day
            rq = q1 - p[2] * a0 - p[3] * da
            rv = v1 - p[6] * a0 - p[7] * da
            q0 = (p[5] * rq - p[1] * rv) / det
            v0 = (-p[4] * rq + p[0] * rv) / det
            if axis == 0:
                self.xx, self.vx = self.x0x + q0, v0
            else:
                self.xy, self.vy = self.x0y + q0, v0

    def _substeps(self, ax0, ay0, ax1, ay1, g0, g1):
        n = self.n_sub
        dax, day, dg = (ax1 - ax0) / n, (ay1 - ay0) / n, (g1 - g0) / n
        for j in range(n):
            self._substep(
                ax0 + j * dax,
                ay0 + j * day,
                ax0 + (j + 1) * dax,
                ay0 + (j + 1) * day,
                g0 + j * dg,
                g0 + (j + 1) * dg,
            )

    def _substep(self, ax0, ay0, ax1, ay1, g0, g1):
        h = self.dts
        if self.stuck:
            self._stick_exact(self.phis, ax0, ay0, ax1, ay1)
            fx, fy = self.friction(ax1, ay1, g1)
            if fx * fx + fy * fy > (self.mu_s * g1) ** 2:
                # Seed steps 2.2.1 / 2.2.2: below 0.1 mm/s friction follows the external force.
                self.stuck = False
                self.micro = math.hypot(self.vx, self.vy) < MICRO_SLIP_SPEED_M_S
            return
        if self.micro:
            if math.hypot(ax0, ay0) <= self.mu_k * g0:
                # Kinetic friction alone would carry the block with the base: micro-slip cannot
                # proceed, so the block sticks again (guards Eq. 2-10 against a vanishing force).
                self._insert_spring(ax0, ay0)
                self._substep(ax0, ay0, ax1, ay1, g0, g1)
                return
            self._micro_rk4(h, ax0, ay0, ax1, ay1, g0, g1)
            if math.hypot(self.vx, self.vy) >= MICRO_SLIP_SPEED_M_S:
                self.micro = False
            return
        speed = math.hypot(self.vx, self.vy)
        reach = self._max_rel_acc(ax0, ay0, ax1, ay1, g0, g1)
        if speed > 2.0 * h * reach:
            self._slide_rk4(h, ax0, ay0, ax1, ay1, g0, g1)
            return
        # The relative velocity may reach zero in this sub-step. Take it along a straight line
        # with the friction direction frozen and find the point closest to zero velocity (seed
        # step 1.2.2.1: the transition point by interpolation inside the sub-step).
        lam = self._frozen_path(h, ax0, ay0, ax1, ay1, g0, stop_at_minimum=True)
        if lam >= 1.0:
            return
        acx, acy = ax0 + lam * (ax1 - ax0), ay0 + lam * (ay1 - ay0)
        gc = g0 + lam * (g1 - g0)
        rest = (1.0 - lam) * h
        if math.hypot(self.vx, self.vy) > MICRO_SLIP_SPEED_M_S:
            # In 2-D the velocity can swing past zero without reaching it; with more than
            # 0.1 mm/s left its direction is still meaningful and the block slides on.
            self._frozen_path(rest, acx, acy, ax1, ay1, gc, stop_at_minimum=False)
            return
        fs_c = self.mu_s * gc
        if acx * acx + acy * acy <= fs_c * fs_c:
            # Seed steps 1.2.2-1.2.2.4: the block stops; insert the sticking spring and damper.
            self._insert_spring(acx, acy)
            self._stick_rk4(rest, acx, acy, ax1, ay1)
        else:
            # Seed step 1.2.1: the inertial force exceeds static friction, so the block slides on
            # in a new direction, which the micro-slip rule sets (Eq. 2-10).
            self.micro = True
            self._micro_rk4(rest, acx, acy, ax1, ay1, gc, g1)

    def _frozen_path(self, h, ax0, ay0, ax1, ay1, g0, stop_at_minimum):
        """Advance up to h with friction fixed opposite the current velocity; return the fraction.

        With ``stop_at_minimum`` the step ends where the (straight) velocity path passes closest
        to zero, if that happens inside the step.
        """
        speed = math.hypot(self.vx, self.vy)
        f = -self.mu_k * g0 / speed if speed > 0.0 else 0.0
        dvx = h * (f * self.vx - 0.5 * (ax0 + ax1))
        dvy = h * (f * self.vy - 0.5 * (ay0 + ay1))
        lam = 1.0
        if stop_at_minimum:
            dd = dvx * dvx + dvy * dvy
            if dd > 0.0:
                lam = min(1.0, max(0.0, -(self.vx * dvx + self.vy * dvy) / dd))
        vcx, vcy = self.vx + lam * dvx, self.vy + lam * dvy
        self.xx += lam * h * 0.5 * (self.vx + vcx)
        self.xy += lam * h * 0.5 * (self.vy + vcy)
        self.vx, self.vy = vcx, vcy
        return lam

    def _insert_spring(self, ax, ay):
        """Stick here, with the spring anchored as ``preload`` says (see simulate_ssdfm)."""
        self.stuck, self.micro = True, False
        self.x0x, self.x0y = self.xx, self.xy
        if self.preload:
            # Anchor so that -K (X - X_st) - C X' equals the base acceleration: the spring-damper
            # starts out carrying the block, as rigid static friction would.
            self.x0x += (ax + self.c * self.vx) / self.k
            self.x0y += (ay + self.c * self.vy) / self.k

    def _slide_rk4(self, h, ax0, ay0, ax1, ay1, g0, g1):
        mk = self.mu_k
        axm, aym, gm = 0.5 * (ax0 + ax1), 0.5 * (ay0 + ay1), 0.5 * (g0 + g1)
        vx, vy = self.vx, self.vy

        s = math.hypot(vx, vy)
        f = -mk * g0 / s if s > 0.0 else 0.0
        k1x, k1y = f * vx - ax0, f * vy - ay0
        ux, uy = vx + 0.5 * h * k1x, vy + 0.5 * h * k1y
        s = math.hypot(ux, uy)
        f = -mk * gm / s if s > 0.0 else 0.0
        k2x, k2y = f * ux - axm, f * uy - aym
        ux, uy = vx + 0.5 * h * k2x, vy + 0.5 * h * k2y
        s = math.hypot(ux, uy)
        f = -mk * gm / s if s > 0.0 else 0.0
        k3x, k3y = f * ux - axm, f * uy - aym
        ux, uy = vx + h * k3x, vy + h * k3y
        s = math.hypot(ux, uy)
        f = -mk * g1 / s if s > 0.0 else 0.0
        k4x, k4y = f * ux - ax1, f * uy - ay1

        self.xx += h * vx + h * h / 6.0 * (k1x + k2x + k3x)
        self.xy += h * vy + h * h / 6.0 * (k1y + k2y + k3y)
        self.vx = vx + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        self.vy = vy + h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)

    def _micro_rk4(self, h, ax0, ay0, ax1, ay1, g0, g1):
        # Friction mu_k N along the base acceleration (seed Eq. 2-10 / 2-19); it depends on time
        # only, so the relative velocity integrates in closed form with Simpson's rule.
        def rel_acc(ax, ay, g):
            a = math.hypot(ax, ay)
            f = self.mu_k * g / a if a > 0.0 else 0.0
            return (f - 1.0) * ax, (f - 1.0) * ay

        b0x, b0y = rel_acc(ax0, ay0, g0)
        bmx, bmy = rel_acc(0.5 * (ax0 + ax1), 0.5 * (ay0 + ay1), 0.5 * (g0 + g1))
        b1x, b1y = rel_acc(ax1, ay1, g1)
        self.xx += h * self.vx + h * h / 6.0 * (b0x + 2.0 * bmx)
        self.xy += h * self.vy + h * h / 6.0 * (b0y + 2.0 * bmy)
        self.vx += h / 6.0 * (b0x + 4.0 * bmx + b1x)
        self.vy += h / 6.0 * (b0y + 4.0 * bmy + b1y)

    def _stick_rk4(self, h, ax0, ay0, ax1, ay1):
        # Fractional sub-step left over after a transition: h <= dt/20, far below the spring's
        # period (28 ms), so classical RK4 is accurate and avoids a matrix exponential per event.
        if h <= 0.0:
            return
        k, c = self.k, self.c
        for axis in (0, 1):
            if axis == 0:
                q, v, a0, a1 = self.xx - self.x0x, self.vx, ax0, ax1
            else:
                q, v, a0, a1 = self.xy - self.x0y, self.vy, ay0, ay1
            am = 0.5 * (a0 + a1)
            k1q, k1v = v, -k * q - c * v - a0
            q2, v2 = q + 0.5 * h * k1q, v + 0.5 * h * k1v
            k2q, k2v = v2, -k * q2 - c * v2 - am
            q3, v3 = q + 0.5 * h * k2q, v + 0.5 * h * k2v
            k3q, k3v = v3, -k * q3 - c * v3 - am
            q4, v4 = q + h * k3q, v + h * k3v
            k4q, k4v = v4, -k * q4 - c * v4 - a1
            q += h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
            v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            if axis == 0:
                self.xx, self.vx = self.x0x + q, v
            else:
                self.xy, self.vy = self.x0y + q, v


def simulate_ssdfm(
    base_acc_m_s2: np.ndarray,
    fs: float,
    contact: Contact,
    *,
    base_acc_z_m_s2: np.ndarray | None = None,
    stick_stiffness_per_kg: float = STICK_STIFFNESS_PER_KG,
    stick_damping_per_kg: float = STICK_DAMPING_PER_KG,
    max_step_s: float = SSDFM_MAX_STEP_S,
    n_substeps: int = TRANSITION_SUBSTEPS,
    preload_spring: bool = True,
) -> SlidingResponse:
    """Block on a moving base with the modified sticking-spring-damper model (seed §2.1.2).

    Parameters
    ----------
    base_acc_m_s2 : (n,) or (n, 2) absolute horizontal base acceleration, m/s^2; a 1-D input is
        the x component (y = 0). Linear between samples.
    fs : sampling rate of the input (and of the output), Hz.
    contact : friction coefficients of the block on the base.
    base_acc_z_m_s2 : optional (n,) vertical base acceleration, m/s^2, z UP; the normal force per
        unit mass is g + a_z (seed Eq. 2-18..2-20 with the sign explained in the module notes).
    stick_stiffness_per_kg, stick_damping_per_kg : K/m (s^-2) and C/m (s^-1) of the sticking
        spring and damper (seed Eq. 2-13; seed values 50,000 and 191 for m = 1 kg).
    max_step_s : upper bound on the internal step; the step is 1/fs divided by the smallest
        integer that meets it.
    n_substeps : sub-steps per internal step at transitions (seed: 20).
    preload_spring : where to anchor the sticking spring when the block stops. True (default):
        so that the spring-damper force starts equal to the base acceleration, i.e. carries the
        block as rigid static friction would. False: at the stop point itself, as Eq. 2-13 is
        written; friction then drops to the damper force and the spring takes ~5 ms to load, a
        catch transient in which the block slides back at up to ~0.6 |a| / omega_n (about
        1 cm/s at |a| = mu_s g, omega_n = 224 rad/s), enough to cross SLIDING_SPEED_M_S.

    Returns
    -------
    SlidingResponse at the input sample instants.

    Notes
    -----
    The state machine is seed §2.1.2 steps 1-2.2.2, per unit mass. Stuck: friction is the
    spring-damper force -K (X - X_st) - C X' (Eq. 2-13); once its magnitude exceeds
    mu_s (g + a_z) (Eq. 2-20) the block slides. Sliding: friction mu_k (g + a_z) opposite the
    relative velocity (Eq. 2-9 / 2-18), except while the relative speed is still below 0.1 mm/s
    after slip onset, where it acts along the base acceleration (Eq. 2-10 / 2-19). When the
    relative velocity comes to zero, the block sticks again if the inertial force |a| is at most
    mu_s (g + a_z) (steps 1.2-1.2.2.4); otherwise it slides on, in the direction the micro-slip
    rule gives (step 1.2.1). Slip onset and every stop are resolved with ``n_substeps``
    sub-steps (Fig. 2-2).

    Choices the seed leaves open:

    - A stop is detected on the relative-velocity vector: the sub-step in which it passes
      closest to zero, found by interpolation inside the sub-step (step 1.2.2.1). In 1-D this
      is the seed's component sign test (Eq. 2-11). In 2-D the velocity can swing past zero
      without reaching it; the block is treated as stopped only if the closest approach is
      below 0.1 mm/s (the micro-slip speed), else it slides on. Sticking at every component
      sign change, as Eq. 2-11 reads, makes a 2-D block stick early; tests/test_friction.py
      checks the 2-D result against an exact rigid-Coulomb solution.
    - ``preload_spring`` (above) stands in for the seed's back-step check 1.2.2.4.x, which
      compares the new spring force with the previous friction force and is not reproduced.

    Internal step: while stuck the motion is integrated exactly (the spring-damper is linear and
    the input is piecewise linear, so a first-order-hold matrix exponential is exact for any
    step); the step therefore only sets the accuracy of sliding, where the equation is smooth
    (constant-magnitude friction, linear forcing) and is taken with classical Runge-Kutta, and
    of locating transitions, which happen inside the 1/20 sub-steps. With the default 1 ms (one
    step per sample at fs = 1000 Hz) relative velocities stay within ~1e-6 m/s of a 0.01 ms run
    (tests/test_friction.py). The seed's 0.1 ms was set by an explicit integrator having to
    resolve the 28 ms sticking-spring period, which the exact stuck step does not need. On this
    project's 2-core machine a 100 s, 1000 Hz record takes about 0.3-1.1 s, the most when the
    block slides about a quarter of the time (many transitions); ``python -m
    bench.friction_models`` times it.
    The block starts moving with the base (zero relative velocity and displacement); if the first
    sample is below the static limit, stuck with the spring already carrying it, else slipping.
    """
    fs = sampling_rate_hz(fs)
    if not isinstance(contact, Contact):
        raise ValueError(f"contact must be a Contact, got {type(contact).__name__}.")
    ax, ay = _check_base_acc(base_acc_m_s2, "base_acc_m_s2")
    n = ax.size
    gn = _normal_acc(base_acc_z_m_s2, n)
    k = _check_positive(stick_stiffness_per_kg, "stick_stiffness_per_kg")
    c = _check_positive(stick_damping_per_kg, "stick_damping_per_kg")
    if not isinstance(n_substeps, int) or n_substeps < 1:
        raise ValueError(f"n_substeps must be a positive integer, got {n_substeps!r}.")
    m = _steps_per_sample(fs, max_step_s)

    block = _Ssdfm(k, c, contact.mu_s, contact.mu_k, 1.0 / (fs * m), n_substeps, preload_spring)
    axl, ayl, gl = ax.tolist(), ay.tolist(), gn.tolist()
    if math.hypot(axl[0], ayl[0]) <= contact.mu_s * gl[0]:
        # Moving with the base from the start: spring pre-loaded to carry the first sample.
        block.x0x, block.x0y = axl[0] / k, ayl[0] / k
    else:
        block.stuck, block.micro = False, True
    out = np.empty((n, 6))
    row = out.tolist()  # filled as Python floats, converted once at the end
    fx, fy = block.friction(axl[0], ayl[0], gl[0])
    row[0] = [fx, fy, 0.0, 0.0, 0.0, 0.0]
    slipping = np.empty(n, dtype=bool)
    slipping[0] = not block.stuck
    step = block.step
    inv_m = 1.0 / m
    for i in range(n - 1):
        a0x, a0y, g0 = axl[i], ayl[i], gl[i]
        a1x, a1y, g1 = axl[i + 1], ayl[i + 1], gl[i + 1]
        if m == 1:
            step(a0x, a0y, a1x, a1y, g0, g1)
        else:
            dax, day, dg = (a1x - a0x) * inv_m, (a1y - a0y) * inv_m, (g1 - g0) * inv_m
            for j in range(m):
                step(
                    a0x + j * dax,
                    a0y + j * day,
                    a0x + (j + 1) * dax,
                    a0y + (j + 1) * day,
                    g0 + j * dg,
                    g0 + (j + 1) * dg,
                )
        fx, fy = block.friction(a1x, a1y, g1)
        row[i + 1] = [fx, fy, block.vx, block.vy, block.xx, block.xy]
        slipping[i + 1] = not block.stuck
    return _response(fs, np.array(row), slipping)


# --------------------------------------------------------------------------------------------
# LuGre


def simulate_lugre(
    base_acc_m_s2: np.ndarray,
    fs: float,
    contact: Contact,
    *,
    base_acc_z_m_s2: np.ndarray | None = None,
    sigma0_per_kg: float = LUGRE_SIGMA0_PER_KG,
    sigma1_per_kg: float | None = None,
    sigma2_per_kg: float = LUGRE_SIGMA2_PER_KG,
    stribeck_speed_m_s: float = LUGRE_STRIBECK_SPEED_M_S,
    max_step_s: float = LUGRE_MAX_STEP_S,
) -> SlidingResponse:
    """Block on a moving base with the 2-D LuGre bristle model (seed Eq. 2-6..2-8).

    Per unit mass, with v the relative velocity and z the mean bristle deflection (2-D):
    friction F = -sigma0 z - sigma1 z' - sigma2 v (Eq. 2-6), z'_i = v_i - sigma0 |v| z_i / g_i
    with g_i = F_c + (F_s - F_c) exp(-(v_i / v_s)^2) (Eq. 2-7 with r_i of Eq. 2-8 substituted:
    the seed applies the Stribeck curve per component), F_c = mu_k N, F_s = mu_s N,
    N = g + a_z (z up). The block's absolute acceleration is F and v' = F - a_base.

    Parameters
    ----------
    base_acc_m_s2, fs, contact, base_acc_z_m_s2 : as for :func:`simulate_ssdfm`.
    sigma0_per_kg : bristle stiffness, s^-2 (seed 50,000 N/m for 1 kg).
    sigma1_per_kg : bristle damping, s^-1; default sqrt(sigma0) as the seed (223.6).
    sigma2_per_kg : viscous friction, s^-1 (seed 0.4). Note it adds sigma2 |v| to the sliding
        friction, so the plateau exceeds mu_k g by that much; 0 gives pure Coulomb sliding.
    stribeck_speed_m_s : Stribeck velocity v_s, m/s (seed 0.001).
    max_step_s : upper bound on the internal step (default the seed's 0.1 ms).

    Notes
    -----
    The equations are stiff: the bristle deflection relaxes at sigma0 |v| / F_c, about
    4e4 s^-1 at 3 m/s, beyond the stability limit of explicit Runge-Kutta at 0.1 ms. They are
    integrated with the second-order backward differentiation formula (BDF2; A- and L-stable,
    first step backward Euler) at a fixed internal step. Each step eliminates z exactly (it
    enters linearly) and solves the remaining 2-D equation for v by Newton's method with the
    analytic Jacobian. tests/test_friction.py checks the integrator against scipy's adaptive
    Radau method.
    """
    fs = sampling_rate_hz(fs)
    if not isinstance(contact, Contact):
        raise ValueError(f"contact must be a Contact, got {type(contact).__name__}.")
    ax, ay = _check_base_acc(base_acc_m_s2, "base_acc_m_s2")
    n = ax.size
    gn = _normal_acc(base_acc_z_m_s2, n)
    s0 = _check_positive(sigma0_per_kg, "sigma0_per_kg")
    s1 = math.sqrt(s0) if sigma1_per_kg is None else _check_positive(sigma1_per_kg, "sigma1")
    if not math.isfinite(sigma2_per_kg) or sigma2_per_kg < 0.0:
        raise ValueError(f"sigma2_per_kg must be finite and >= 0, got {sigma2_per_kg!r}.")
    s2 = float(sigma2_per_kg)
    vs = _check_positive(stribeck_speed_m_s, "stribeck_speed_m_s")
    m = _steps_per_sample(fs, max_step_s)
    h = 1.0 / (fs * m)
    mu_s, mu_k = contact.mu_s, contact.mu_k
    inv_vs2 = 1.0 / (vs * vs)
    exp, hypot = math.exp, math.hypot

    axl, ayl, gl = ax.tolist(), ay.tolist(), gn.tolist()
    row = np.empty((n, 6)).tolist()

    # Current and previous states (BDF2 is a two-step method). The block starts moving with the
    # base, the bristles deflected to carry the first sample (at most up to static friction).
    vx = vy = xx = xy = 0.0
    a_first = math.hypot(axl[0], ayl[0])
    scale = min(1.0, mu_s * gl[0] / a_first) if a_first > 0.0 else 0.0
    zx, zy = -scale * axl[0] / s0, -scale * ayl[0] / s0
    pvx, pvy, pzx, pzy, pxx, pxy = vx, vy, zx, zy, xx, xy
    first = True
    row[0] = [-s0 * zx, -s0 * zy, 0.0, 0.0, 0.0, 0.0]
    for i in range(n - 1):
        a0x, a0y, g0 = axl[i], ayl[i], gl[i]
        dax, day, dg = (axl[i + 1] - a0x) / m, (ayl[i + 1] - a0y) / m, (gl[i + 1] - g0) / m
        for j in range(1, m + 1):
            bx, by, gz = a0x + j * dax, a0y + j * day, g0 + j * dg
            if first:
                bh = h
                cvx, cvy, czx, czy, cxx, cxy = vx, vy, zx, zy, xx, xy
                first = False
            else:
                bh = 2.0 * h / 3.0
                cvx, cvy = (4.0 * vx - pvx) / 3.0, (4.0 * vy - pvy) / 3.0
                czx, czy = (4.0 * zx - pzx) / 3.0, (4.0 * zy - pzy) / 3.0
                cxx, cxy = (4.0 * xx - pxx) / 3.0, (4.0 * xy - pxy) / 3.0
            fc, dfs = mu_k * gz, (mu_s - mu_k) * gz
            kk = s0 + s1 / bh
            # Newton on v1, predictor = linear extrapolation.
            ux, uy = 2.0 * vx - pvx, 2.0 * vy - pvy
            for _ in range(_NEWTON_MAX_ITER):
                sp = hypot(ux, uy)
                ex, ey = exp(-ux * ux * inv_vs2), exp(-uy * uy * inv_vs2)
                gx, gy = fc + dfs * ex, fc + dfs * ey
                lx, ly = s0 * sp / gx, s0 * sp / gy
                dnx, dny = 1.0 + bh * lx, 1.0 + bh * ly
                z1x, z1y = (czx + bh * ux) / dnx, (czy + bh * uy) / dny
                f1x = -s0 * z1x - s1 * (z1x - czx) / bh - s2 * ux
                f1y = -s0 * z1y - s1 * (z1y - czy) / bh - s2 * uy
                rx = ux - cvx - bh * (f1x - bx)
                ry = uy - cvy - bh * (f1y - by)
                if sp > 0.0:
                    nx, ny = ux / sp, uy / sp
                else:
                    nx = ny = 0.0
                gpx = -2.0 * dfs * ex * ux * inv_vs2
                gpy = -2.0 * dfs * ey * uy * inv_vs2
                dlxx = s0 * (nx / gx - sp * gpx / (gx * gx))
                dlxy = s0 * ny / gx
                dlyx = s0 * nx / gy
                dlyy = s0 * (ny / gy - sp * gpy / (gy * gy))
                dzxx = bh * (1.0 - z1x * dlxx) / dnx
                dzxy = -bh * z1x * dlxy / dnx
                dzyx = -bh * z1y * dlyx / dny
                dzyy = bh * (1.0 - z1y * dlyy) / dny
                j11 = 1.0 + bh * (kk * dzxx + s2)
                j12 = bh * kk * dzxy
                j21 = bh * kk * dzyx
                j22 = 1.0 + bh * (kk * dzyy + s2)
                det = j11 * j22 - j12 * j21
                ddx = (j22 * rx - j12 * ry) / det
                ddy = (j11 * ry - j21 * rx) / det
                ux -= ddx
                uy -= ddy
                if abs(ddx) + abs(ddy) <= 1e-13 + 1e-11 * sp:
                    break
            else:
                raise RuntimeError(f"LuGre Newton iteration did not converge at t={i / fs:.6f} s.")
            # Final state from the converged velocity.
            sp = hypot(ux, uy)
            gx = fc + dfs * exp(-ux * ux * inv_vs2)
            gy = fc + dfs * exp(-uy * uy * inv_vs2)
            z1x = (czx + bh * ux) / (1.0 + bh * s0 * sp / gx)
            z1y = (czy + bh * uy) / (1.0 + bh * s0 * sp / gy)
            fx = -s0 * z1x - s1 * (z1x - czx) / bh - s2 * ux
            fy = -s0 * z1y - s1 * (z1y - czy) / bh - s2 * uy
            pvx, pvy, pzx, pzy, pxx, pxy = vx, vy, zx, zy, xx, xy
            vx, vy, zx, zy = ux, uy, z1x, z1y
            xx, xy = cxx + bh * ux, cxy + bh * uy
        row[i + 1] = [fx, fy, vx, vy, xx, xy]
    return _response(fs, np.array(row), None)


# --------------------------------------------------------------------------------------------
# Double-stacked bodies


def simulate_stacked(
    floor_acc_m_s2: np.ndarray,
    fs: float,
    table: Contact,
    phone: Contact,
    *,
    floor_acc_z_m_s2: np.ndarray | None = None,
    **ssdfm_options: float,
) -> StackedResponse:
    """Phone on a rigid table on a moving floor (seed §2.1.3, Eq. 2-14), both with SSDFM.

    The phone's mass is negligible next to the table's, so the problem decouples (seed §2.1.3):
    the table responds to the floor's absolute acceleration, and the phone to the table's
    absolute acceleration (the table's SSDFM output, linear between samples). Both bodies share
    the floor's vertical acceleration (z up, rigid table). ``ssdfm_options`` go to both
    :func:`simulate_ssdfm` runs.

    With mu_phone > mu_table the seed expects the phone not to slide on the table: the table's
    acceleration never exceeds about mu_s,table g. In this model that needs a margin. The
    sticking spring overshoots when the table's acceleration changes abruptly (a sliding
    table's friction turns round in a few ms when its relative velocity passes near zero), so
    with mu_s 0.4 on a 0.3 table the phone still slipped for 0.25 % of an 8 s, 0.8 g harmonic
    record, and not at all at 0.45. Its relative speed can also exceed SLIDING_SPEED_M_S for a
    few samples while it stays stuck (``model_sliding`` tells the two apart).
    """
    table_response = simulate_ssdfm(
        floor_acc_m_s2, fs, table, base_acc_z_m_s2=floor_acc_z_m_s2, **ssdfm_options
    )
    phone_response = simulate_ssdfm(
        table_response.acc_m_s2, fs, phone, base_acc_z_m_s2=floor_acc_z_m_s2, **ssdfm_options
    )
    return StackedResponse(table=table_response, phone=phone_response)
