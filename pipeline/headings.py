"""Every phone's heading in one building frame, from the data and the compasses.

Headings and frames are those of :mod:`pipeline.orientation`. Which x_B
(:attr:`BuildingHeadings.frame`): with ``axes_azimuth_deg`` (CONTRACT §2) and usable
compasses that agree, the building's own axes (``"building-axes"``); otherwise the leveled
x of the reference phone of the lowest floor with usable shaking (``"reference-phone"``).

Within a floor, every phone is compared with the floor's reference phone
(:func:`pipeline.orientation.relative_heading`, in a band where phones follow the floor).
Across floors, each floor's mean record (its phones leveled and turned into its reference
phone's frame) is compared with the base floor's in the quasi-static band below the
first mode, where every floor moves with the ground: the absolute acceleration
transmissibility there is 1 + O((f/f1)^2) along both building axes, so a floor's record
is the ground's turned by the heading difference. Limits: the two axes amplify
differently as f nears their modes (differing periods), biasing the angle by up to about
``0.5 |A_x - A_y| / A`` (A = 1 / (1 - (f/f1)^2) per axis) where the ground motion is
not isotropic, which is why the band's top is a fraction of f1; a torsional floor adds
``r theta''`` (distance from the centre of twist times the twist acceleration), which is
no rotation of the ground's record; a soft first story lowers f1 and so narrows the
band; a tall building (f1 well under 1 Hz) leaves little shaking in it; a yielding
building's drift fills it with motion that is no rotation of the ground's. So each floor
is first compared with the next floor down in a band reaching past the first mode
(``adjacent_fraction`` of f1): up to the second mode two neighbouring floors move in
phase, both swaying in the first mode's shape, whose ratio between them differs little
between the two axes, and the mode's resonance gives the band its shaking (against the
ground the band stops at ``ground_fraction`` of f1, under the resonance, whose response
is a quarter period behind the ground's); the floors are
tied to the base through the chain of neighbours, the errors adding along it. Only a
floor the chain does not reach is compared with the base in the quasi-static band. A
floor whose bands hold no usable shaking gets a reason, never a silent heading.

A compass is only a prior (``compass_sd_deg``; indoors tens of degrees off, steel frames
bend it): the data relations and the compasses (one unknown common offset: the reference
phone's compass heading) are fused by weighted least squares on the circle. A phone the
data do not tie to the reference phone is placed by its compass alone and, its sd then
being about the compass's, reported with a reason.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from pipeline.orientation import (
    Leveling,
    RelativeHeading,
    align_band_passed,
    band_pass_horizontal,
    clean_horizontal,
    compass_heading_rad,
    rotate_horizontal,
    wrap_angle,
)

__all__ = [
    "COMPASS_AGREEMENT_QUANTILE",
    "BuildingHeadings",
    "FloorRelation",
    "HeadingInput",
    "HeadingSettings",
    "PhoneHeading",
    "building_headings",
]


@dataclass(frozen=True)
class HeadingSettings:
    """Settings of :func:`building_headings`.

    ``floor_band_hz``: where floor mates are compared. ``quasi_static_low_hz`` and
    ``quasi_static_fraction`` (of the first mode's frequency): the band where floors are
    compared with the base floor; ``adjacent_fraction`` (of it): the top of the band where
    each floor is compared with the next one down, ``ground_fraction`` where that is the
    ground (module docstring).
    ``compass_sd_deg``: a compass's error, indoors. ``max_relation_sd_deg``: a data
    relation less certain than this is not used. ``max_sd_deg``: a heading less certain
    than this is reported with a reason.
    ``robust_c``, ``block_s``, ``min_coherence``: :func:`pipeline.orientation.relative_heading`.
    """

    floor_band_hz: tuple[float, float] = (0.1, 10.0)
    quasi_static_low_hz: float = 0.1
    quasi_static_fraction: float = 0.35
    adjacent_fraction: float = 1.5
    ground_fraction: float = 0.7
    compass_sd_deg: float = 30.0
    max_relation_sd_deg: float = 20.0
    max_sd_deg: float = 10.0
    robust_c: float = 4.685
    block_s: float = 1.0
    min_coherence: float = 0.5

    def __post_init__(self):
        low, high = self.floor_band_hz
        if not 0 < low < high:
            raise ValueError(f"floor_band_hz {self.floor_band_hz} must be 0 < low < high")
        positive = (
            "quasi_static_low_hz",
            "compass_sd_deg",
            "max_relation_sd_deg",
            "max_sd_deg",
            "robust_c",
            "block_s",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("adjacent_fraction", "ground_fraction"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.quasi_static_fraction < 1:
            raise ValueError(
                f"quasi_static_fraction must be in (0, 1), got {self.quasi_static_fraction}"
            )
        if not -1 <= self.min_coherence < 1:
            raise ValueError(f"min_coherence must be in [-1, 1), got {self.min_coherence}")


@dataclass(frozen=True, eq=False)
class HeadingInput:
    """One phone for :func:`building_headings`: its leveled horizontal record (n, 2),
    m/s^2, on the building's common grid; ``weights`` (n,) >= 0 (0 where it slides, is
    outvoted or has no data); its compass azimuth ``heading_deg`` (CONTRACT §1) and the
    ``leveling`` it was leveled by (needed to use the compass)."""

    device_id: str
    floor: int
    horizontal_m_s2: np.ndarray
    weights: np.ndarray | None = None
    heading_deg: float | None = None
    leveling: Leveling | None = None


@dataclass(frozen=True)
class PhoneHeading:
    """A phone's heading in the building frame: ``heading_rad`` in [-pi, pi) and its
    ``sd_rad`` (None where undetermined); ``source`` ``"data"``, ``"data+compass"`` or
    ``"compass"``; ``reason`` why it is missing or too uncertain to use (None: use it)."""

    device_id: str
    floor: int
    heading_rad: float | None
    sd_rad: float | None
    source: str | None
    reason: str | None = None

    @property
    def usable(self) -> bool:
        return self.heading_rad is not None and self.reason is None


@dataclass(frozen=True)
class FloorRelation:
    """A floor's reference phone and the heading between its mean record and the base
    floor's (``relative`` None on the base floor and on a floor with no usable record,
    ``reason`` then saying which)."""

    floor: int
    reference_device: str | None
    relative: RelativeHeading | None
    reason: str | None = None


@dataclass(frozen=True)
class BuildingHeadings:
    """Every phone's heading in one building frame (module docstring).

    ``frame`` is ``"building-axes"`` or ``"reference-phone"``; ``reference_device`` is
    the base floor's reference phone (heading 0 in the ``"reference-phone"`` frame),
    ``base_floor`` the floor the others were compared with. A phone's ``sd_rad`` is
    relative to the reference phone (what the data tie); ``offset_sd_rad`` is the sd of
    the frame itself (the compasses' combined error in ``"building-axes"``, else 0), and
    ``frame_reason`` says why the building's axes were not used though given.
    """

    frame: str
    reference_device: str | None
    base_floor: int | None
    phones: tuple[PhoneHeading, ...]
    floors: tuple[FloorRelation, ...] = ()
    offset_sd_rad: float = 0.0
    frame_reason: str | None = None

    def of(self, device_id: str) -> PhoneHeading:
        """The heading of ``device_id``; KeyError for a phone not given."""
        for phone in self.phones:
            if phone.device_id == device_id:
                return phone
        raise KeyError(device_id)


COMPASS_AGREEMENT_QUANTILE = 0.99
"""The compasses disagree (a steel frame bending them unevenly, a phone beside a magnet)
when the sum of their squared residuals about the fit, in compass sds, exceeds this
quantile of chi-square with one degree of freedom per compass less the fitted offset;
the building's axes are then not taken from them."""


@dataclass(frozen=True)
class _Floor:
    """One floor's reference phone, its members' headings relative to it (rad), and its
    mean record in the reference's leveled frame with the weight of each sample."""

    reference: str
    angles: dict[str, float]
    mean_m_s2: np.ndarray
    weight: np.ndarray


def building_headings(
    phones: Sequence[HeadingInput],
    fs: float,
    *,
    first_mode_hz: float,
    axes_azimuth_deg: float | None = None,
    settings: HeadingSettings = HeadingSettings(),
    references: dict[int, str] | None = None,
) -> BuildingHeadings:
    """Every phone's heading in one building frame, from its record and its compass.

    Within a floor, each phone against the floor's reference (the phone with the most
    weighted band power, ``sum w |a|^2``); across floors, each floor's mean record against
    the base floor's (the lowest floor with usable shaking) in the quasi-static band
    ``quasi_static_low_hz`` to ``quasi_static_fraction * first_mode_hz`` (module
    docstring). These relations and the usable compasses (sd ``compass_sd_deg``, their
    common offset unknown) are fused by weighted least squares on the circle; a phone the
    data do not tie to the reference phone is placed by its compass alone, with a reason
    when its sd exceeds ``max_sd_deg``. ``first_mode_hz`` is the building's lowest mode
    (the lower of its two axes'), Hz. ``references`` {floor: device id} names a floor's
    reference phone instead (one its mates agree with), where it has usable samples.
    """
    if first_mode_hz <= 0:
        raise ValueError(f"first_mode_hz must be positive, got {first_mode_hz}")
    ids = [p.device_id for p in phones]
    if len(set(ids)) != len(ids):
        raise ValueError(f"device ids repeat: {sorted(ids)}")
    cleaned = {
        p.device_id: clean_horizontal(p.horizontal_m_s2, p.weights, p.device_id) for p in phones
    }
    if len({x.shape for x, _ in cleaned.values()}) > 1:
        raise ValueError("records must share one grid (the same number of samples)")
    pairs: list[tuple[str, str, float, float]] = []  # (a, b, heading_b - heading_a, sd)
    why: dict[str, str] = {}  # why a phone is not tied to its floor's reference
    floors: dict[int, _Floor] = {}
    relations: dict[int, FloorRelation] = {}

    for floor in sorted({p.floor for p in phones}):
        members = sorted(p.device_id for p in phones if p.floor == floor)
        preferred = None if references is None else references.get(floor)
        fl = _within_floor(members, cleaned, fs, settings, pairs, why, preferred)
        if fl is None:
            relations[floor] = FloorRelation(floor, None, None, "no usable samples")
        else:
            floors[floor] = fl

    base = min(floors) if floors else None
    qs_band = (settings.quasi_static_low_hz, settings.quasi_static_fraction * first_mode_hz)
    qs_text = f"{qs_band[0]:g}-{qs_band[1]:g} Hz"
    if base is not None:
        relations[base] = FloorRelation(base, floors[base].reference, None)
        adjacent = _adjacent_relations(floors, fs, first_mode_hz, settings)
        pairs.extend(p for found, _ in adjacent.values() for p in found)
        tied = _components(list(cleaned), pairs)
        # a band under an octave holds too few independent samples for its sd to be
        # trusted (a tall building's quasi-static band)
        qs_empty = not 2.0 * qs_band[0] <= min(qs_band[1], 0.45 * fs)
        base_qs = None if qs_empty else band_pass_horizontal(floors[base].mean_m_s2, fs, qs_band)
        for floor, fl in floors.items():
            if floor == base:
                continue
            if tied[fl.reference] == tied[floors[base].reference]:
                # tied through its neighbours: the quasi-static relation is not needed,
                # and a yielding building breaks it (its drift's low band is no rotation)
                relations[floor] = FloorRelation(floor, fl.reference, None)
                continue
            if base_qs is None:
                reason = f"the quasi-static band {qs_text} is under an octave"
                rel = None
            else:
                w = fl.weight * floors[base].weight
                qs = band_pass_horizontal(fl.mean_m_s2, fs, qs_band)
                rel = align_band_passed(base_qs, qs, w, fs, band_text=qs_text, **_align(settings))
                reason = _relation_reason(rel, settings)
            if reason is None:
                pairs.append((floors[base].reference, fl.reference, rel.angle_rad, rel.sd_rad))
            else:
                down = adjacent.get(floor, (None, None))[1]
                why[fl.reference] = f"floor {floor} against floor {base}: {reason}" + (
                    f"; against the floor below: {down}" if down else ""
                )
            relations[floor] = FloorRelation(floor, fl.reference, rel, reason)

    compass: dict[str, float] = {}
    for p in phones:
        if p.heading_deg is not None and p.leveling is not None:
            value = compass_heading_rad(p.heading_deg, p.leveling)
            if value is not None:
                compass[p.device_id] = value
    gauge = None if base is None else floors[base].reference
    solved = _solve(ids, gauge, pairs, compass, math.radians(settings.compass_sd_deg))
    return _result(
        phones,
        solved,
        floors=floors,
        relations=relations,
        why=why,
        compass=frozenset(compass),
        base=base,
        axes_azimuth_deg=axes_azimuth_deg,
        settings=settings,
    )


def _align(settings: HeadingSettings) -> dict[str, float]:
    """The keywords of :func:`pipeline.orientation.align_band_passed` from ``settings``."""
    return {
        "robust_c": settings.robust_c,
        "block_s": settings.block_s,
        "min_coherence": settings.min_coherence,
    }


def _adjacent_relations(
    floors: dict[int, _Floor], fs: float, first_mode_hz: float, settings: HeadingSettings
) -> dict[int, tuple[list[tuple[str, str, float, float]], str | None]]:
    """Each floor's mean record against the next floor down with one, in the band from
    ``quasi_static_low_hz`` to ``adjacent_fraction * first_mode_hz`` and, against the
    ground, to ``ground_fraction * first_mode_hz`` as well (module docstring): {upper
    floor: (the pairs for the solver, why there are none or None)}."""
    out: dict[int, tuple[list[tuple[str, str, float, float]], str | None]] = {}
    for lower, upper in itertools.pairwise(sorted(floors)):
        w = floors[lower].weight * floors[upper].weight
        refs = (floors[lower].reference, floors[upper].reference)
        found = []
        # against the ground the wide band holds the floor's resonance, a quarter period
        # behind the ground: compared under it too, and both kept where they agree
        fractions = [settings.adjacent_fraction]
        if lower == 0:
            fractions.append(settings.ground_fraction)
        for fraction in fractions:
            band = (settings.quasi_static_low_hz, fraction * first_mode_hz)
            if not 2.0 * band[0] <= min(band[1], 0.45 * fs):
                continue
            text = f"{band[0]:g}-{min(band[1], 0.45 * fs):g} Hz"
            lo, up = (band_pass_horizontal(floors[f].mean_m_s2, fs, band) for f in (lower, upper))
            rel = align_band_passed(lo, up, w, fs, band_text=text, **_align(settings))
            found.append((rel, _relation_reason(rel, settings)))
        usable = [rel for rel, reason in found if reason is None]
        if len(usable) == 2:
            wide, under = usable
            apart = abs(float(wrap_angle(wide.angle_rad - under.angle_rad)))
            if apart > 3.0 * math.hypot(wide.sd_rad, under.sd_rad):
                usable = [wide]  # a yielding first story breaks the low band: the wide one
        pairs = [(*refs, rel.angle_rad, rel.sd_rad) for rel in usable]
        why_not = None if usable else "; ".join(r for _, r in found if r) or None
        out[upper] = (pairs, why_not)
    return out


def _relation_reason(rel: RelativeHeading, settings: HeadingSettings) -> str | None:
    """Why a data relation is not used: its own reason, or an sd over
    ``max_relation_sd_deg``."""
    if rel.reason is None and rel.sd_rad > math.radians(settings.max_relation_sd_deg):
        return f"too uncertain (sd {math.degrees(rel.sd_rad):.1f} deg)"
    return rel.reason


def _within_floor(members, cleaned, fs, settings, pairs, why, preferred=None) -> _Floor | None:
    """One floor: its reference phone (``preferred`` where it has usable samples, else the
    most weighted band power), every mate's heading
    relative to it (appended to ``pairs``; why not, to ``why``) and the floor's mean record
    in the reference's frame; None when no phone has usable samples."""
    low, high = settings.floor_band_hz
    band_text = f"{low:g}-{min(high, 0.45 * fs):g} Hz"
    band = {i: band_pass_horizontal(cleaned[i][0], fs, settings.floor_band_hz) for i in members}
    power = {i: float(np.sum(cleaned[i][1] * np.sum(band[i] ** 2, axis=1))) for i in members}
    candidates = sorted((i for i in members if power[i] > 0), key=lambda i: (-power[i], i))
    if not candidates:
        for i in members:
            why[i] = "no usable samples"
        return None
    ref = preferred if preferred in candidates else candidates[0]
    angles = {ref: 0.0}
    for i in members:
        if i == ref:
            continue
        w = np.minimum(cleaned[ref][1], cleaned[i][1])
        rel = align_band_passed(band[ref], band[i], w, fs, band_text=band_text, **_align(settings))
        reason = _relation_reason(rel, settings)
        if reason is None:
            angles[i] = rel.angle_rad
            pairs.append((ref, i, rel.angle_rad, rel.sd_rad))
        else:
            why[i] = f"against floor mate {ref}: {reason}"
    total = np.zeros_like(cleaned[ref][0])
    weight = np.zeros(total.shape[0])
    for i, angle in angles.items():
        x, w = cleaned[i]
        total += w[:, None] * rotate_horizontal(x, angle)
        weight += w
    mean = np.divide(total, weight[:, None], out=np.zeros_like(total), where=weight[:, None] > 0)
    return _Floor(ref, angles, mean, (weight > 0).astype(float))


@dataclass(frozen=True)
class _Solution:
    """Headings relative to the gauge phone (rad) with their sds, the compasses' common
    offset (heading of the gauge phone with x_B north) and its sd, the phones tied to the
    gauge by data, and the sum of the squared compass residuals in compass sds with its
    degrees of freedom."""

    heading: dict[str, float]
    sd: dict[str, float]
    offset: float | None
    offset_sd: float
    tied: frozenset[str]
    compass_chi2: float
    compass_dof: int


def _components(ids: Sequence[str], pairs) -> dict[str, str]:
    parent = {i: i for i in ids}

    def find(i: str) -> str:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b, _, _ in pairs:
        parent[find(a)] = find(b)
    return {i: find(i) for i in ids}


def _solve(ids, gauge, pairs, compass, compass_sd) -> _Solution:
    """Weighted least squares on the circle: ``x_b - x_a = d_ab`` (sd of the relation)
    and ``x_i + offset = c_i`` (``compass_sd``), ``x_gauge = 0``; wrapped residuals,
    Gauss-Newton from a spanning-tree start (exact once the wraps agree)."""
    if gauge is None:
        return _Solution({}, {}, None, math.inf, frozenset(), 0.0, 0)
    comp = _components(ids, pairs)
    tied = frozenset(i for i in ids if comp[i] == comp[gauge])
    with_offset = any(i in compass for i in tied)
    x, offset = _tree_start(ids, gauge, pairs, compass, comp, with_offset)
    cols = {i: k for k, i in enumerate(i for i in ids if i != gauge and i in x)}
    n_cols = len(cols) + (1 if with_offset else 0)
    rows = [(a, b, d, max(sd, 1e-9)) for a, b, d, sd in pairs if a in x and b in x]
    marks = [(i, c) for i, c in compass.items() if i in x and with_offset]
    cov = np.zeros((n_cols, n_cols))
    for _ in range(3):
        jac, res, wts = [], [], []
        for a, b, d, sd in rows:
            row = np.zeros(n_cols)
            if b in cols:
                row[cols[b]] += 1.0
            if a in cols:
                row[cols[a]] -= 1.0
            jac.append(row)
            res.append(float(wrap_angle(d - (x[b] - x[a]))))
            wts.append(sd**-2)
        for i, c in marks:
            row = np.zeros(n_cols)
            if i in cols:
                row[cols[i]] = 1.0
            row[-1] = 1.0
            jac.append(row)
            res.append(float(wrap_angle(c - x[i] - offset)))
            wts.append(compass_sd**-2)
        if n_cols == 0:
            break
        jac_a, res_a, wts_a = np.array(jac), np.array(res), np.array(wts)
        normal = jac_a.T @ (wts_a[:, None] * jac_a)
        cov = np.linalg.pinv(normal)
        step = cov @ (jac_a.T @ (wts_a * res_a))
        for i, k in cols.items():
            x[i] += step[k]
        if with_offset:
            offset += step[-1]
    compass_res = [float(wrap_angle(c - x[i] - offset)) for i, c in marks]
    chi2 = float(np.sum(np.square(compass_res))) / compass_sd**2
    sd = {i: math.sqrt(max(cov[k, k], 0.0)) for i, k in cols.items()}
    sd[gauge] = 0.0
    return _Solution(
        heading={i: float(wrap_angle(v)) for i, v in x.items()},
        sd=sd,
        offset=float(wrap_angle(offset)) if with_offset else None,
        offset_sd=math.sqrt(max(cov[-1, -1], 0.0)) if with_offset else math.inf,
        tied=tied,
        compass_chi2=chi2,
        compass_dof=len(marks) - 1,
    )


def _tree_start(ids, gauge, pairs, compass, comp, with_offset) -> tuple[dict[str, float], float]:
    """Start values and the compasses' offset (0 without one): each component's spanning
    tree from a root, the gauge's at 0 and the others shifted onto their compasses."""
    links: dict[str, list[tuple[str, float]]] = {i: [] for i in ids}
    for a, b, d, _ in pairs:
        links[a].append((b, d))
        links[b].append((a, -d))

    def spread(root: str) -> dict[str, float]:
        out, todo = {root: 0.0}, [root]
        while todo:
            i = todo.pop()
            for j, d in links[i]:
                if j not in out:
                    out[j] = out[i] + d
                    todo.append(j)
        return out

    def circular_mean(values: list[float]) -> float:
        return math.atan2(sum(math.sin(v) for v in values), sum(math.cos(v) for v in values))

    start = spread(gauge)
    if not with_offset:
        return start, 0.0
    offset = circular_mean([compass[i] - v for i, v in start.items() if i in compass])
    for root in sorted({comp[i] for i in compass} - {comp[gauge]}):
        part = spread(root)
        shift = circular_mean([compass[i] - offset - v for i, v in part.items() if i in compass])
        start.update({i: v + shift for i, v in part.items()})
    return start, offset


def _result(
    phones: Sequence[HeadingInput],
    solved: _Solution,
    *,
    floors: dict[int, _Floor],
    relations: dict[int, FloorRelation],
    why: dict[str, str],
    compass: frozenset[str],
    base: int | None,
    axes_azimuth_deg: float | None,
    settings: HeadingSettings,
) -> BuildingHeadings:
    """The :class:`BuildingHeadings` of a solution: frame, sources and reasons. ``why``
    says why a phone is not tied to its floor's reference (or a floor's reference to the
    base floor's), ``compass`` which phones have a usable compass."""
    gauge = None if base is None else floors[base].reference
    max_sd = math.radians(settings.max_sd_deg)
    frame, shift, offset_sd, frame_reason = "reference-phone", 0.0, 0.0, None
    if axes_azimuth_deg is not None:
        if solved.offset is None:
            frame_reason = "no usable compass on the phones the data tie together"
        elif solved.compass_dof > 0 and solved.compass_chi2 > stats.chi2.ppf(
            COMPASS_AGREEMENT_QUANTILE, solved.compass_dof
        ):
            frame_reason = (
                f"the compasses disagree (chi-square {solved.compass_chi2:.1f} on "
                f"{solved.compass_dof} degrees of freedom)"
            )
        else:
            frame = "building-axes"
            shift = solved.offset + math.radians(axes_azimuth_deg)
            offset_sd = solved.offset_sd
    out = []
    for p in sorted(phones, key=lambda p: (p.floor, p.device_id)):
        i = p.device_id
        ref = floors[p.floor].reference if p.floor in floors else None
        cause = why.get(i) or (why.get(ref) if ref is not None else None)
        if gauge is None:
            cause = cause or "no usable shaking"
            out.append(PhoneHeading(i, p.floor, None, None, None, f"{cause}; no building frame"))
            continue
        if i not in solved.heading:
            if i in compass:
                reason = f"{cause}; no compass on the phones tied to {gauge} to relate its own to"
            else:
                reason = f"{cause}; no compass to fall back on"
            out.append(PhoneHeading(i, p.floor, None, None, None, reason))
            continue
        heading = float(wrap_angle(solved.heading[i] + shift))
        sd = solved.sd[i]
        by_data = i in solved.tied
        source = ("data+compass" if frame == "building-axes" else "data") if by_data else "compass"
        reason = None
        if sd > max_sd:
            reason = (
                f"heading too uncertain (sd {math.degrees(sd):.1f} deg > "
                f"{settings.max_sd_deg:g} deg): {cause or 'weak data'}"
            )
        out.append(PhoneHeading(i, p.floor, heading, sd, source, reason))
    return BuildingHeadings(
        frame=frame,
        reference_device=gauge,
        base_floor=base,
        phones=tuple(out),
        floors=tuple(relations[f] for f in sorted(relations)),
        offset_sd_rad=offset_sd,
        frame_reason=frame_reason,
    )
