"""Scenario generator: simulated phones in a simulated building, with known truth.

One call turns a ground motion and a ``building.json`` into a contract v1
folder (CONTRACT §1-2) that the assessment chain reads like any real upload,
plus the truth that the chain's answer is judged against:

1. the ground motion is tapered, padded with 30 s of stillness before and
   20 s after (so every phone holds pre-event noise), and resampled to
   ``fs_sim`` (1000 Hz) for the physics;
2. the building responds on OpenSees (:mod:`clients.sim.building`);
3. every phone sits on its floor, on a fixed desk or on a light table that
   may itself slide, and sticks or slides by the SSDFM of seed Ch. 2
   (:mod:`clients.sim.friction`);
4. its accelerometer and clock turn the phone's true motion into the
   uneven, noisy, offset samples a real phone writes (:mod:`clients.sim.sensor`).

The folder then holds ``building.json``, ``<device>.csv`` + ``<device>.json``
per phone, and a ``truth/`` subfolder (not part of the contract) with
``truth.json`` (story peak and residual drift, floor peak displacements,
per-device friction, clock offset and slip fraction) and one
``<device>.slip.csv`` per phone: ``time_s,sliding,sliding_vs_floor`` for
every recorded sample, where ``sliding`` is the CONTRACT §6 label (phone
speed relative to its own surface > 0.01 m/s, seed §2.3.2/§4.3.2) and
``sliding_vs_floor`` the same test against the floor (differs only for a
phone on a table that slides).

The default phone mix (:func:`default_phones`) cycles through the seed's
five phone models (Table 4-1) and four surfaces (seed §5.3.1: KCOF 0.164,
0.273, 0.488, 0.508), and puts every fourth phone on a light table.
Everything is deterministic for a seed.

By default the building moves along its x axis only and every phone lies flat
and level with its x axis along it (contract v1's world). A scenario becomes
planar (contract v2's) when any of these is asked for:

- a y ground-motion component (``motion_y``, the other half of a PEER pair):
  the building's x and y frames are two uncoupled nonlinear shear buildings
  with their own periods (``first_period_y_s``, :mod:`clients.sim.building`);
- ``orientation="random"``: each phone at a uniform heading on a surface tilted
  by up to ``max_tilt_deg`` (:mod:`clients.sim.orientation`), a phone may stand
  upright in a holder (``PhoneSpec.mount``);
- an eccentric floor (``eccentricity_m`` in ``building.json``): the floors also
  rotate and a phone far from the centre reads more (:mod:`clients.sim.torsion`);
- a phone with a ``position_m``.

Friction is then 2-D (the phone slides along its velocity relative to its
surface, :func:`clients.sim.friction.simulate_ssdfm`) on the tilted surface.
Every phone's metadata gets ``heading_deg`` (its compass: the true heading plus
a realistic error) and ``position_m`` (drawn uniformly over the plan unless
given); the truth gets each phone's pose and position, the building's axes and
plan, and per story the peak length of the drift vector over the height
(``peak_idr``, CONTRACT §3), the peaks along x and y (``peak_idr_axes``), the
residual drift as a length and along the axes, and with torsion the peak over
the plan's corners. The draws for planar features come from their own random
streams, so a default scenario is what it was before they existed.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.signal.windows import tukey

from clients.sim import building as building_model
from clients.sim import friction, orientation, sensor, torsion
from clients.sim.groundmotion import GroundMotion, arias_intensity_m_s, pad_quiet, resample
from pipeline.contract import BUILDING_FILE, validate_building
from pipeline.tagging import tag_for_drift
from pipeline.times import iso_utc
from pipeline.units import STANDARD_GRAVITY_M_S2

PRE_EVENT_S = 30.0
"""Stillness recorded before the shaking (pre-event noise for the chain)."""

POST_EVENT_S = 20.0
"""Quiet recorded after the shaking."""

FS_SIM_HZ = 1000.0
"""Rate of the physics (building and friction); phones sample from it."""

DEFAULT_START_EPOCH_S = 1_798_761_600.0
"""2027-01-01T00:00:00Z, the true time at which the phones start recording."""

TRUTH_DIR = "truth"

SCOF_OVER_KCOF = 1.32
"""Static over kinetic friction where only the KCOF is measured (seed §3.5 gives
0.216/0.164 = 1.32 and 0.362/0.273 = 1.33 for its bare phone and shell)."""

SURFACES: dict[str, friction.Contact] = {
    # seed §3.5 (measured SCOF and KCOF of a Galaxy S7 on acrylic)
    "bare": friction.Contact(mu_s=0.216, mu_k=0.164),
    "shell": friction.Contact(mu_s=0.362, mu_k=0.273),
    # seed §5.3.1 cases 3 and 4 (KCOF only; SCOF from SCOF_OVER_KCOF)
    "grippy-shell": friction.Contact(mu_s=round(0.488 * SCOF_OVER_KCOF, 3), mu_k=0.488),
    "rubber-shell": friction.Contact(mu_s=round(0.508 * SCOF_OVER_KCOF, 3), mu_k=0.508),
}
"""Phone surfaces; the metadata's ``surface`` field says ``bare`` or ``shell``."""

FURNITURE: dict[str, friction.Contact | None] = {
    "desk": None,  # heavy desk on carpet: moves with the floor
    "light-table": friction.Contact(mu_s=0.35, mu_k=0.28),  # small table on a hard floor
}

KCOF_SPREAD = 0.10
"""Per-phone uniform spread (+/- fraction) of the surface's friction: no two
tables are alike, and the chain must not rely on nominal values."""


@dataclass(frozen=True)
class PhoneSpec:
    """Where a simulated phone lies and what it is."""

    floor: int
    model: str = "galaxy-s7"
    surface: str = "shell"
    furniture: str = "desk"
    position_m: tuple[float, float] | None = None  # on the floor, m from its centre of mass
    mount: str = "flat"  # or "upright" in a holder (orientation.MOUNTS)

    def __post_init__(self) -> None:
        sensor.phone_model(self.model)  # raises ValueError for an unknown model
        if self.mount not in orientation.MOUNTS:
            raise ValueError(f"unknown mount {self.mount!r}; known: {list(orientation.MOUNTS)}")
        if self.position_m is not None:
            position = self.position_m
            if (
                not isinstance(position, list | tuple)
                or len(position) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in position)
                or not all(math.isfinite(v) for v in position)
            ):
                raise ValueError(f"position_m must be [x, y] in m, got {position!r}")
            object.__setattr__(self, "position_m", (float(position[0]), float(position[1])))
        if self.surface not in SURFACES:
            raise ValueError(f"unknown surface {self.surface!r}; known: {sorted(SURFACES)}")
        if self.furniture not in FURNITURE:
            raise ValueError(f"unknown furniture {self.furniture!r}; known: {sorted(FURNITURE)}")
        if self.floor < 0:
            raise ValueError(f"floor {self.floor} is below ground")


def default_phones(
    n_stories: int, phones_per_floor: int, *, skip_floors: tuple[int, ...] = ()
) -> list[PhoneSpec]:
    """The documented default mix: models, surfaces and furniture cycle per phone."""
    if phones_per_floor < 1:
        raise ValueError(f"phones_per_floor must be >= 1, got {phones_per_floor}")
    models = list(sensor.CATALOGUE)
    surfaces = list(SURFACES)
    phones = []
    k = 0
    for floor in range(n_stories + 1):
        if floor in skip_floors:
            continue
        for _ in range(phones_per_floor):
            phones.append(
                PhoneSpec(
                    floor=floor,
                    model=models[k % len(models)],
                    surface=surfaces[(k // 2) % len(surfaces)],
                    furniture="light-table" if k % 4 == 3 else "desk",
                )
            )
            k += 1
    return phones


def parse_phones(text: str) -> list[PhoneSpec]:
    """Phones from JSON: a list of ``{"floor", "model", "surface", "furniture", "position_m",
    "mount"}`` (all but ``floor`` optional).

    ``text`` is the JSON itself or the path of a file holding it.
    """
    path = Path(text)
    raw = path.read_text(encoding="utf-8") if path.is_file() else text
    try:
        items = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--phones is neither a JSON list nor a file: {exc}") from exc
    if not isinstance(items, list) or not items:
        raise ValueError("--phones must be a non-empty JSON list of phone objects")
    phones = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "floor" not in item:
            raise ValueError(f"--phones item {i} must be an object with a 'floor'")
        unknown = set(item) - {"floor", "model", "surface", "furniture", "position_m", "mount"}
        if unknown:
            raise ValueError(f"--phones item {i} has unknown keys {sorted(unknown)}")
        phones.append(PhoneSpec(**item))
    return phones


@dataclass
class SimulatedPhone:
    """One phone's files and its truth."""

    metadata: dict
    recording: sensor.Recording
    labels: np.ndarray  # (m, 2) bool: sliding on its surface, sliding vs the floor
    truth: dict


@dataclass
class Scenario:
    """Everything :func:`write_scenario` puts in a folder."""

    building: dict
    phones: list[SimulatedPhone]
    truth: dict


def simulate_scenario(
    motion: GroundMotion,
    building_doc: dict,
    phones: list[PhoneSpec],
    *,
    seed: int = 0,
    start_epoch_s: float = DEFAULT_START_EPOCH_S,
    fs_sim: float = FS_SIM_HZ,
    motion_y: GroundMotion | None = None,
    orientation_mode: str = "aligned",
    max_tilt_deg: float = orientation.DEFAULT_MAX_TILT_DEG,
) -> Scenario:
    """Simulate every phone of a building shaken by ``motion`` (see module docstring).

    ``motion`` shakes the building along its x axis, ``motion_y`` (optional, same time step)
    along its y axis; ``orientation_mode`` is one of :data:`clients.sim.orientation.ORIENTATIONS`.
    """
    report = validate_building(building_doc)
    if not report.ok:
        raise ValueError("; ".join(report.problems))
    n_stories = len(building_doc["story_heights_m"])
    for phone in phones:
        if phone.floor > n_stories:
            raise ValueError(
                f"phone on floor {phone.floor} but the building has floors 0..{n_stories}"
            )
    for m in (motion, motion_y):
        if m is not None and m.quantity != "acceleration":
            raise ValueError(f"ground motion {m.name} is a {m.quantity} record")
    if orientation_mode not in orientation.ORIENTATIONS:
        raise ValueError(
            f"unknown orientation {orientation_mode!r}; known: {list(orientation.ORIENTATIONS)}"
        )

    structure = building_model.building_from_json(building_doc)
    plan = torsion.plan_from_json(building_doc, structure)
    planar = (
        motion_y is not None
        or orientation_mode != "aligned"
        or plan.eccentric
        or any(p.position_m is not None or p.mount != "flat" for p in phones)
    )
    if planar:
        return _simulate_planar(
            motion, motion_y, building_doc, structure, plan, phones,
            seed=seed, start_epoch_s=start_epoch_s, fs_sim=fs_sim,
            orientation_mode=orientation_mode, max_tilt_deg=max_tilt_deg,
        )  # fmt: skip

    ground = _prepare_ground_motion(motion, fs_sim)
    response = building_model.simulate_building(structure, ground.values, fs_sim)
    t_s = response.t_s

    sim_phones = []
    for index, spec in enumerate(phones):
        rng = np.random.default_rng([seed, index])
        sim_phones.append(
            _simulate_phone(
                spec,
                building_doc["building_id"],
                _device_id(building_doc["building_id"], spec, index),
                response.floor_acc_m_s2[:, spec.floor],
                t_s,
                fs_sim,
                rng,
                start_epoch_s,
            )
        )
    truth = _building_truth(motion, ground, building_doc, structure, response, start_epoch_s)
    truth["devices"] = [p.truth for p in sim_phones]
    truth["seed"] = seed
    return Scenario(building=dict(building_doc), phones=sim_phones, truth=truth)


def _device_id(building_id: str, spec: PhoneSpec, index: int) -> str:
    return f"{building_id}-f{spec.floor}-p{index:02d}"


def _prepare_ground_motion(motion: GroundMotion, fs_sim: float) -> GroundMotion:
    # A short taper stops a record that ends mid-swing from stepping to zero.
    taper = tukey(motion.values.size, alpha=min(1.0, 2.0 / motion.duration_s))
    tapered = GroundMotion(motion.name, motion.dt_s, motion.values * taper, motion.quantity)
    padded = pad_quiet(tapered, before_s=PRE_EVENT_S, after_s=POST_EVENT_S)
    return resample(padded, fs_sim)


def _simulate_phone(
    spec: PhoneSpec,
    building_id: str,
    device_id: str,
    floor_acc: np.ndarray,
    t_s: np.ndarray,
    fs_sim: float,
    rng: np.random.Generator,
    start_epoch_s: float,
    pose: orientation.PhonePose | None = None,
) -> SimulatedPhone:
    """One phone on a floor moving by ``floor_acc`` (absolute, m/s^2; (n,) along x, or (n, 2)).

    With a ``pose`` the friction acts on the phone's tilted surface (its in-plane forcing and
    normal force, :meth:`clients.sim.orientation.PhonePose.surface_forcing`) and the phone
    reads in its own frame; without, the phone lies flat and level along the building's x.
    """
    model = sensor.phone_model(spec.model)
    contact = _spread(SURFACES[spec.surface], rng)
    if pose is None:
        base_acc, base_acc_z, normal = floor_acc, None, None
    else:
        base_acc, normal = pose.surface_forcing(orientation.level_specific_force(floor_acc))
        base_acc_z = normal - STANDARD_GRAVITY_M_S2
    table = FURNITURE[spec.furniture]
    if table is None:
        phone_motion = friction.simulate_ssdfm(
            base_acc, fs_sim, contact, base_acc_z_m_s2=base_acc_z
        )
        speed_vs_surface = _speed(phone_motion.vel_rel_m_s)
        speed_vs_floor = speed_vs_surface
        table_truth = None
    else:
        table = _spread(table, rng)
        stacked = friction.simulate_stacked(
            base_acc, fs_sim, table, contact, floor_acc_z_m_s2=base_acc_z
        )
        phone_motion = stacked.phone
        speed_vs_surface = _speed(stacked.phone.vel_rel_m_s)
        speed_vs_floor = _speed(stacked.phone.vel_rel_m_s + stacked.table.vel_rel_m_s)
        table_truth = {
            "mu_s": table.mu_s,
            "mu_k": table.mu_k,
            "slip_fraction": float(np.mean(stacked.table.sliding)),
            "peak_slip_m": _peak_slip_m(stacked.table, pose),
        }
    if pose is None:
        specific_force = np.column_stack(
            [
                phone_motion.acc_m_s2[:, 0],
                phone_motion.acc_m_s2[:, 1],
                np.full(t_s.size, STANDARD_GRAVITY_M_S2),
            ]
        )
    else:
        specific_force = pose.phone_reading(phone_motion.acc_m_s2, normal)
    recording = sensor.record_phone(
        t_s, specific_force, fs_sim, model, rng, start_epoch_s=start_epoch_s
    )
    threshold = friction.SLIDING_SPEED_M_S
    labels = np.column_stack(
        [
            np.interp(recording.true_time_s, t_s, speed_vs_surface) > threshold,
            np.interp(recording.true_time_s, t_s, speed_vs_floor) > threshold,
        ]
    )
    metadata = {
        "device_id": device_id,
        "building_id": building_id,
        "floor": spec.floor,
        "model": spec.model,
        "nominal_rate_hz": float(model.rate_hz),
        "surface": "bare" if spec.surface == "bare" else "shell",
    }
    truth = {
        "device_id": device_id,
        "floor": spec.floor,
        "model": spec.model,
        "surface": spec.surface,
        "mu_s": contact.mu_s,
        "mu_k": contact.mu_k,
        "furniture": spec.furniture,
        "table": table_truth,
        "clock_offset_s": recording.clock_offset_s,
        "sensor": recording.truth_dict(),
        "samples": int(recording.time_s.size),
        "slip_fraction": float(np.mean(labels[:, 0])),
        "slip_fraction_vs_floor": float(np.mean(labels[:, 1])),
        "peak_slip_m": _peak_slip_m(phone_motion, pose),
    }
    return SimulatedPhone(metadata=metadata, recording=recording, labels=labels, truth=truth)


def _peak_slip_m(motion: friction.SlidingResponse, pose: orientation.PhonePose | None) -> float:
    # Along x for a phone of the 1-D world, the length of the slip vector in the plane.
    if pose is None:
        return float(np.max(np.abs(motion.disp_rel_m[:, 0])))
    return motion.peak_slip_m


def _spread(contact: friction.Contact, rng: np.random.Generator) -> friction.Contact:
    factor = 1.0 + rng.uniform(-KCOF_SPREAD, KCOF_SPREAD)
    return friction.Contact(mu_s=contact.mu_s * factor, mu_k=contact.mu_k * factor)


def _speed(vel_m_s: np.ndarray) -> np.ndarray:
    return np.hypot(vel_m_s[:, 0], vel_m_s[:, 1])


def significant_duration(
    acc_m_s2: np.ndarray, fs: float, low: float = 0.05, high: float = 0.95
) -> tuple[float, float]:
    """Times (s) at which the normalised Arias intensity reaches ``low`` and ``high``."""
    cumulative = cumulative_trapezoid(acc_m_s2**2, dx=1.0 / fs, initial=0.0)
    cumulative /= cumulative[-1]
    return (
        float(np.searchsorted(cumulative, low) / fs),
        float(np.searchsorted(cumulative, high) / fs),
    )


def _building_truth(
    motion: GroundMotion,
    ground: GroundMotion,
    building_doc: dict,
    structure: building_model.ShearBuilding,
    response: building_model.BuildingResponse,
    start_epoch_s: float,
) -> dict:
    fs = ground.fs
    ground_vel = cumulative_trapezoid(ground.values, dx=1.0 / fs, initial=0.0)
    ground_disp = cumulative_trapezoid(ground_vel, dx=1.0 / fs, initial=0.0)
    absolute_disp = response.floor_disp_m + ground_disp[:, None]
    t_start, t_end = significant_duration(ground.values, fs)
    peak_idr = response.peak_idr
    max_peak = float(np.max(peak_idr))
    return {
        "schema": "quaketag-truth/1",
        "ground_motion": {
            "name": motion.name,
            "pga_m_s2": motion.peak,
            "arias_intensity_m_s": arias_intensity_m_s(motion.values, motion.fs),
        },
        "building": {
            "building_id": building_doc["building_id"],
            "structure_type": building_doc["structure_type"],
            "model": _model_truth(structure),
            "modal_periods_s": [float(p) for p in building_model.modal_periods(structure)[:3]],
        },
        "recording": {
            "start": iso_utc(start_epoch_s),
            "pre_event_s": PRE_EVENT_S,
            "post_event_s": POST_EVENT_S,
        },
        "event": {
            "start": iso_utc(start_epoch_s + t_start),
            "end": iso_utc(start_epoch_s + t_end),
            "definition": "5-95 % Arias intensity of the ground motion, true time",
        },
        "tag": tag_for_drift(max_peak, building_doc["structure_type"]),
        "max_peak_idr": max_peak,
        "stories": [
            {
                "story": k + 1,
                "peak_idr": float(peak_idr[k]),
                "residual_idr": float(response.residual_idr[k]),
            }
            for k in range(peak_idr.size)
        ],
        "floors": [
            {
                "floor": f,
                "peak_displacement_m": float(np.max(np.abs(absolute_disp[:, f]))),
                "peak_relative_displacement_m": float(np.max(np.abs(response.floor_disp_m[:, f]))),
                "peak_acceleration_m_s2": float(np.max(np.abs(response.floor_acc_m_s2[:, f]))),
            }
            for f in range(response.floor_disp_m.shape[1])
        ],
    }


def _model_truth(structure: building_model.ShearBuilding) -> dict:
    return {
        "first_period_target_s": structure.first_period_s,
        "story_stiffness_n_m": list(structure.story_stiffness_n_m),
        "story_yield_force_n": list(structure.story_yield_force_n),
        "yield_drift_ratio": [float(x) for x in structure.yield_drift_ratio],
        "base_shear_coefficient": structure.base_shear_coefficient,
        "hardening_ratio": structure.hardening_ratio,
        "damping_ratio": structure.damping_ratio,
    }


PLANAR_STREAM = 1
"""Third word of each phone's planar random stream ([seed, index, PLANAR_STREAM]): heading,
tilt, position and compass are drawn apart from the phone's physics and sensor stream
([seed, index]), which therefore stays what a default scenario draws."""


def _prepare_pair(
    motion: GroundMotion, motion_y: GroundMotion | None, fs_sim: float
) -> tuple[GroundMotion, GroundMotion | None]:
    """Both components prepared alike; the shorter is padded with zeros to the longer's end."""
    if motion_y is None:
        return _prepare_ground_motion(motion, fs_sim), None
    if not math.isclose(motion.dt_s, motion_y.dt_s, rel_tol=1e-6):
        raise ValueError(
            f"the two ground-motion components have different time steps "
            f"({motion.dt_s} s and {motion_y.dt_s} s); give a recorded pair"
        )
    n = max(motion.values.size, motion_y.values.size)
    padded = [
        GroundMotion(m.name, m.dt_s, np.pad(m.values, (0, n - m.values.size)), m.quantity)
        for m in (motion, motion_y)
    ]
    return _prepare_ground_motion(padded[0], fs_sim), _prepare_ground_motion(padded[1], fs_sim)


def _simulate_planar(
    motion: GroundMotion,
    motion_y: GroundMotion | None,
    building_doc: dict,
    structure: building_model.ShearBuilding,
    plan: torsion.FloorPlan,
    phones: list[PhoneSpec],
    *,
    seed: int,
    start_epoch_s: float,
    fs_sim: float,
    orientation_mode: str,
    max_tilt_deg: float,
) -> Scenario:
    """The planar scenario of the module docstring (two frames, poses, positions, torsion)."""
    axes_azimuth = building_doc.get("axes_azimuth_deg", 0.0)
    if isinstance(axes_azimuth, bool) or not isinstance(axes_azimuth, int | float):
        raise ValueError(f"axes_azimuth_deg must be a number of degrees, got {axes_azimuth!r}")
    ground_x, ground_y = _prepare_pair(motion, motion_y, fs_sim)
    frame_y = building_model.building_from_json(building_doc, axis="y")
    response_x = building_model.simulate_building(structure, ground_x.values, fs_sim)
    response_y = (
        None
        if ground_y is None
        else building_model.simulate_building(frame_y, ground_y.values, fs_sim)
    )
    rotation = None
    if plan.eccentric:
        shear_y = (
            np.zeros_like(response_x.story_shear_n)
            if response_y is None
            else response_y.story_shear_n
        )
        rotation = torsion.simulate_torsion(
            plan, structure, frame_y, response_x.story_shear_n, shear_y, fs_sim
        )
    acc_y = np.zeros_like(response_x.floor_acc_m_s2) if response_y is None else None
    floor_acc = np.stack(
        [response_x.floor_acc_m_s2, response_y.floor_acc_m_s2 if acc_y is None else acc_y],
        axis=-1,
    )  # (n, N+1, 2)
    t_s = response_x.t_s

    building_id = building_doc["building_id"]
    half = np.asarray(plan.size_m) / 2.0
    for spec in phones:
        if spec.position_m is not None and np.any(np.abs(spec.position_m) > half):
            raise ValueError(
                f"phone position_m {list(spec.position_m)} lies off the floor plan "
                f"{list(plan.size_m)} m (positions are from the floor's centre)"
            )
    sim_phones = []
    for index, spec in enumerate(phones):
        rng = np.random.default_rng([seed, index])
        layout_rng = np.random.default_rng([seed, index, PLANAR_STREAM])
        pose = orientation.draw_pose(
            layout_rng, float(axes_azimuth), orientation=orientation_mode, mount=spec.mount,
            max_tilt_deg=max_tilt_deg,
        )  # fmt: skip
        position = spec.position_m or plan.random_position_m(layout_rng)
        acc = floor_acc[:, spec.floor]
        if rotation is not None:
            acc = torsion.point_motion(acc, rotation.rotation_acc_rad_s2[:, spec.floor], position)
        phone = _simulate_phone(
            spec, building_id, _device_id(building_id, spec, index), acc, t_s, fs_sim, rng,
            start_epoch_s, pose,
        )  # fmt: skip
        compass = orientation.compass_heading_deg(
            pose.heading_deg, layout_rng, building_doc["structure_type"]
        )
        phone.metadata["heading_deg"] = compass
        phone.metadata["position_m"] = [round(position[0], 3), round(position[1], 3)]
        phone.truth["pose"] = pose.to_dict()
        phone.truth["position_m"] = list(position)
        phone.truth["compass_heading_deg"] = compass
        phone.truth["compass_error_deg"] = (compass - pose.heading_deg + 180.0) % 360.0 - 180.0
        sim_phones.append(phone)

    truth = _building_truth(motion, ground_x, building_doc, structure, response_x, start_epoch_s)
    _add_planar_truth(
        truth, motion_y, ground_x, ground_y, building_doc, frame_y, plan, response_x,
        response_y, rotation, start_epoch_s,
    )  # fmt: skip
    truth["orientation"] = {"mode": orientation_mode, "max_tilt_deg": max_tilt_deg}
    truth["devices"] = [p.truth for p in sim_phones]
    truth["seed"] = seed
    return Scenario(building=dict(building_doc), phones=sim_phones, truth=truth)


def _add_planar_truth(
    truth: dict,
    motion_y: GroundMotion | None,
    ground_x: GroundMotion,
    ground_y: GroundMotion | None,
    building_doc: dict,
    frame_y: building_model.ShearBuilding,
    plan: torsion.FloorPlan,
    response_x: building_model.BuildingResponse,
    response_y: building_model.BuildingResponse | None,
    rotation: torsion.TorsionResponse | None,
    start_epoch_s: float,
) -> None:
    """Replace the x-only truth's drift, floor and event entries by their planar values."""
    fs = ground_x.fs
    heights = np.asarray(frame_y.story_heights_m)
    drift_x = response_x.story_drift_ratio
    drift_y = np.zeros_like(drift_x) if response_y is None else response_y.story_drift_ratio
    residual_x = response_x.residual_idr
    residual_y = np.zeros_like(residual_x) if response_y is None else response_y.residual_idr
    peak_idr = np.max(np.hypot(drift_x, drift_y), axis=0)
    max_peak = float(np.max(peak_idr))

    ground_xy = ground_x.values if ground_y is None else np.hypot(ground_x.values, ground_y.values)
    t_start, t_end = significant_duration(ground_xy, fs)
    truth["event"]["start"] = iso_utc(start_epoch_s + t_start)
    truth["event"]["end"] = iso_utc(start_epoch_s + t_end)
    truth["event"]["definition"] = (
        "5-95 % Arias intensity of the ground motion (both horizontal components), true time"
    )
    truth["ground_motion"]["y"] = (
        None
        if motion_y is None
        else {
            "name": motion_y.name,
            "pga_m_s2": motion_y.peak,
            "arias_intensity_m_s": arias_intensity_m_s(motion_y.values, motion_y.fs),
        }
    )
    axes_azimuth = float(building_doc.get("axes_azimuth_deg", 0.0))
    truth["building"]["axes"] = {
        "x_azimuth_deg": axes_azimuth % 360.0,
        "y_azimuth_deg": (axes_azimuth - 90.0) % 360.0,
        "frame": "right-handed, z up: y is 90 deg counter-clockwise from x seen from above",
    }
    truth["building"]["model_y"] = _model_truth(frame_y)
    truth["building"]["modal_periods_y_s"] = [
        float(p) for p in building_model.modal_periods(frame_y)[:3]
    ]
    truth["building"]["plan"] = {
        "size_m": list(plan.size_m),
        "eccentricity_m": list(plan.eccentricity_m),
        "position_origin": "the floor's centre of mass, building axes",
        "torsional_periods_s": None
        if rotation is None
        else [float(p) for p in rotation.periods_s[:3]],
    }
    truth["tag"] = tag_for_drift(max_peak, building_doc["structure_type"])
    truth["max_peak_idr"] = max_peak

    corner_peak = None
    if rotation is not None:
        twist = np.diff(rotation.rotation_rad, axis=1) / heights  # (n, N) rad per m of height
        corner_peak = np.zeros_like(peak_idr)
        for cx, cy in plan.corners_m():
            length = np.hypot(drift_x - cy * twist, drift_y + cx * twist)
            corner_peak = np.maximum(corner_peak, np.max(length, axis=0))
    stories = []
    for k in range(peak_idr.size):
        story = {
            "story": k + 1,
            "peak_idr": float(peak_idr[k]),
            "peak_idr_axes": {
                "x": float(np.max(np.abs(drift_x[:, k]))),
                "y": float(np.max(np.abs(drift_y[:, k]))),
            },
            "residual_idr": float(math.hypot(residual_x[k], residual_y[k])),
            "residual_idr_axes": {"x": float(residual_x[k]), "y": float(residual_y[k])},
        }
        if corner_peak is not None:
            story["peak_idr_corners"] = float(corner_peak[k])
        stories.append(story)
    truth["stories"] = stories

    disp = [response_x.floor_disp_m, np.zeros_like(response_x.floor_disp_m)]
    acc = [response_x.floor_acc_m_s2, np.zeros_like(response_x.floor_acc_m_s2)]
    grounds = [ground_x.values, np.zeros_like(ground_x.values)]
    if response_y is not None and ground_y is not None:
        disp[1], acc[1], grounds[1] = (
            response_y.floor_disp_m,
            response_y.floor_acc_m_s2,
            ground_y.values,
        )
    absolute = []
    for axis in (0, 1):
        ground_vel = cumulative_trapezoid(grounds[axis], dx=1.0 / fs, initial=0.0)
        ground_disp = cumulative_trapezoid(ground_vel, dx=1.0 / fs, initial=0.0)
        absolute.append(disp[axis] + ground_disp[:, None])
    floors = []
    for f in range(response_x.floor_disp_m.shape[1]):
        floor = {
            "floor": f,
            "peak_displacement_m": float(np.max(np.hypot(absolute[0][:, f], absolute[1][:, f]))),
            "peak_relative_displacement_m": float(np.max(np.hypot(disp[0][:, f], disp[1][:, f]))),
            "peak_acceleration_m_s2": float(np.max(np.hypot(acc[0][:, f], acc[1][:, f]))),
        }
        if rotation is not None:
            floor["peak_rotation_rad"] = float(np.max(np.abs(rotation.rotation_rad[:, f])))
        floors.append(floor)
    truth["floors"] = floors


def write_scenario(scenario: Scenario, out_dir: str | Path) -> Path:
    """Write the contract folder and its ``truth/`` subfolder; returns the folder."""
    out = Path(out_dir)
    truth_dir = out / TRUTH_DIR
    truth_dir.mkdir(parents=True, exist_ok=True)
    (out / BUILDING_FILE).write_text(json.dumps(scenario.building, indent=2) + "\n")
    for phone in scenario.phones:
        stem = phone.metadata["device_id"]
        sensor.write_contract_csv(out / f"{stem}.csv", phone.recording)
        (out / f"{stem}.json").write_text(json.dumps(phone.metadata, indent=2) + "\n")
        _write_labels(truth_dir / f"{stem}.slip.csv", phone.recording.time_s, phone.labels)
    (truth_dir / "truth.json").write_text(json.dumps(scenario.truth, indent=2) + "\n")
    return out


def _write_labels(path: Path, time_s: np.ndarray, labels: np.ndarray) -> None:
    rows = [f"{t:.6f},{int(a)},{int(b)}" for t, (a, b) in zip(time_s, labels, strict=True)]
    path.write_text("time_s,sliding,sliding_vs_floor\n" + "\n".join(rows) + "\n")


def truth_table(truth: dict) -> str:
    """A plain-text table of a scenario's truth, for the terminal."""
    lines = [
        f"building {truth['building']['building_id']} ({truth['building']['structure_type']}), "
        f"T1 = {truth['building']['modal_periods_s'][0]:.2f} s, ground motion "
        f"{truth['ground_motion']['name']} PGA {truth['ground_motion']['pga_m_s2']:.2f} m/s^2",
        f"true tag: {truth['tag']}  (max peak IDR {truth['max_peak_idr']:.4f})",
        "",
        "story  peak_idr  residual_idr",
    ]
    lines += [
        f"{s['story']:>5}  {s['peak_idr']:8.4f}  {s['residual_idr']:+12.5f}"
        for s in truth["stories"]
    ]
    lines += ["", "floor  peak_disp_m  peak_acc_m_s2"]
    lines += [
        f"{f['floor']:>5}  {f['peak_relative_displacement_m']:11.4f}  "
        f"{f['peak_acceleration_m_s2']:13.2f}"
        for f in truth["floors"]
    ]
    lines += ["", "device            model      surface       furniture    mu_k   offset_s  slip"]
    for d in truth["devices"]:
        lines.append(
            f"{d['device_id']:<17} {d['model']:<10} {d['surface']:<13} {d['furniture']:<12} "
            f"{d['mu_k']:.3f}  {d['clock_offset_s']:+8.3f}  {d['slip_fraction']:5.1%}"
        )
    return "\n".join(lines)


def spec_dicts(phones: list[PhoneSpec]) -> list[dict]:
    """Phone specs as plain dicts (for provenance and ``--phones`` round trips)."""
    return [asdict(p) for p in phones]
