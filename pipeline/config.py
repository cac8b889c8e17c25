"""The chain's configuration: one typed, validated settings object per step.

The chain is data (STYLE.md): :data:`STEPS` names the steps in the order the
chain runs them, and each step's settings are a frozen dataclass whose fields
are the step's parameters with their defaults. :func:`chain_config` merges
overrides (a mapping of step name to parameters, as a user or the service
gives them) into the defaults and checks every value; an unknown step or key
is refused naming the step. :meth:`ChainConfig.as_dict` is the effective config
that travels with each result.

Configs carry a ``version``. A stored config of an older version is migrated to
this one (:func:`migrate`) by giving each parameter added since then the value
that reproduces the older chain, so an old assessment's config still replays;
versions whose change was in the code, not in a parameter, cannot be, and are
refused with that reason. What each version changed is in ``CHANGELOG.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pipeline import bridge, consensus, fusion, shear
from pipeline.tagging import DEFAULT_DRIFT_LIMITS

CONFIG_VERSION = 11
"""Version of :data:`STEPS`' parameters and of the chain they drive."""

OLDEST_REPLAYABLE_VERSION = 7
"""Versions before this changed the chain's code, not only its parameters (CHANGELOG.md)."""


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check(ok: bool, step: str, key: str, rule: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{step}.{key} must be {rule}, got {value!r}")


def _positive(step: str, key: str, value: object) -> None:
    _check(_number(value) and value > 0, step, key, "a positive number", value)


def _fraction(step: str, key: str, value: object, *, top: float = 1.0) -> None:
    _check(_number(value) and 0 < value <= top, step, key, f"a number in (0, {top:g}]", value)


def _share(step: str, key: str, value: object) -> None:
    _check(_number(value) and 0 <= value <= 1, step, key, "a number in [0, 1]", value)


def _flag(step: str, key: str, value: object) -> None:
    _check(isinstance(value, bool), step, key, "true or false", value)


def _count(step: str, key: str, value: object) -> None:
    _check(isinstance(value, int) and not isinstance(value, bool) and value >= 0, step, key,
           "a whole number >= 0", value)  # fmt: skip


@dataclass(frozen=True)
class StampsSettings:
    """Stamp cleaning and the grid (:mod:`pipeline.resample`)."""

    grid_fs_hz: float = 200.0
    max_gap_periods: float = 2.0
    """Gaps longer than this many of the phone's own periods stay missing."""

    def check(self) -> None:
        _positive("stamps", "grid_fs_hz", self.grid_fs_hz)
        _positive("stamps", "max_gap_periods", self.max_gap_periods)


@dataclass(frozen=True)
class PreEventSettings:
    """Where in each phone's own record its still noise is measured, s from its start."""

    start_s: float = 0.5
    end_s: float = 9.5

    def check(self) -> None:
        _check(_number(self.start_s) and self.start_s >= 0, "pre_event", "start_s",
               "a number >= 0", self.start_s)  # fmt: skip
        _check(_number(self.end_s) and self.end_s > self.start_s, "pre_event", "end_s",
               "a number above start_s", self.end_s)  # fmt: skip


@dataclass(frozen=True)
class DenoiseSettings:
    """Step 1: MODWPT shrinkage (:func:`pipeline.denoise.denoise_modwpt`)."""

    method: str = "modwpt"
    wavelet: str = "db4"
    level: int = 4

    def check(self) -> None:
        _check(self.method == "modwpt", "denoise", "method", '"modwpt"', self.method)
        _check(isinstance(self.wavelet, str), "denoise", "wavelet", "a wavelet name", self.wavelet)
        _check(isinstance(self.level, int) and not isinstance(self.level, bool) and self.level > 0,
               "denoise", "level", "a whole number >= 1", self.level)  # fmt: skip


@dataclass(frozen=True)
class SlipSettings:
    """Step 3: the slip method (:func:`pipeline.slip.slip_method`) and how far the fusion
    widens its mask, s."""

    method: str = "lstm"
    fusion_dilation_s: float = 0.015

    def check(self) -> None:
        from pipeline import slip  # the registry of methods

        _check(isinstance(self.method, str), "slip", "method", "a method name", self.method)
        slip.slip_method(self.method)
        _check(_number(self.fusion_dilation_s) and self.fusion_dilation_s >= 0, "slip",
               "fusion_dilation_s", "a number >= 0", self.fusion_dilation_s)  # fmt: skip


HORIZONTAL_MODES = ("both", "x")


@dataclass(frozen=True)
class OrientSettings:
    """The orientation step (:mod:`pipeline.orient`): which horizontal axes the chain uses.

    ``horizontal`` "both": every phone leveled and turned into one building frame, the
    drift a horizontal vector (CONTRACT v2); "x": each phone's x axis taken as lying
    along one building axis, the only one used (CONTRACT v1's promise, the chain before
    v11). ``compass_sd_deg``: a phone compass's error indoors (its ``heading_deg`` is
    only a prior). ``max_heading_sd_deg``: a phone whose heading is less certain than
    this is rejected with the reason."""

    horizontal: str = "both"
    compass_sd_deg: float = 30.0
    max_heading_sd_deg: float = 10.0

    def check(self) -> None:
        _check(self.horizontal in HORIZONTAL_MODES, "orient", "horizontal",
               f"one of {HORIZONTAL_MODES}", self.horizontal)  # fmt: skip
        _positive("orient", "compass_sd_deg", self.compass_sd_deg)
        _positive("orient", "max_heading_sd_deg", self.max_heading_sd_deg)


SYNC_METHODS = ("subspace", "mdtw")


@dataclass(frozen=True)
class SyncSettings:
    """Step 2 (clock offsets, :mod:`pipeline.timebase`) and step 4b (modal retiming)."""

    method: str = "subspace"
    """"subspace" (:func:`pipeline.timebase.clock_offsets.estimate_clock_offsets`) or "mdtw",
    the seed's step 2 (:func:`pipeline.seedrepro.mdtw_offsets.mdtw_clock_offsets`)."""
    max_offset_s: float = 2.0
    floor_band_top_hz: float = 1.5
    ntp_sd_s: float = 0.02
    modal: bool = True
    modal_min_explained: float = 0.93
    modal_min_observed_fraction: float = 0.95
    modal_max_sd_s: float = 0.01

    def check(self) -> None:
        _check(self.method in SYNC_METHODS, "sync", "method", f"one of {SYNC_METHODS}", self.method)
        for key in ("max_offset_s", "floor_band_top_hz", "ntp_sd_s"):
            _positive("sync", key, getattr(self, key))
        _flag("sync", "modal", self.modal)
        _fraction("sync", "modal_min_explained", self.modal_min_explained)
        _fraction("sync", "modal_min_observed_fraction", self.modal_min_observed_fraction)
        _fraction("sync", "modal_max_sd_s", self.modal_max_sd_s, top=math.inf)


@dataclass(frozen=True)
class FuseSettings:
    """Step 4: the floor's Kalman filter (:mod:`pipeline.fusion`)."""

    process_noise_m2_s4: float = fusion.DEFAULT_PROCESS_NOISE_M2_S4

    def check(self) -> None:
        _positive("fuse", "process_noise_m2_s4", self.process_noise_m2_s4)


@dataclass(frozen=True)
class BridgeSettings:
    """The bridge through intervals where all of a floor's phones slide (:mod:`pipeline.bridge`)."""

    max_bridge_s: float = bridge.MAX_BRIDGE_S

    def check(self) -> None:
        _positive("bridge", "max_bridge_s", self.max_bridge_s)


@dataclass(frozen=True)
class IntegrateSettings:
    """Step 5: the high-pass corner rule (:func:`pipeline.displacement.highpass_corner`)."""

    highpass: str | float | None = "snr"
    """"snr", a corner in Hz, or None (no high-pass)."""
    corner_cap_f1_fraction: float = 0.5
    """A zero-phase 4th-order Butterworth at f1/2 passes f1 at 0.996."""
    band_corner_fraction: float = 0.35

    def check(self) -> None:
        hp = self.highpass
        _check(hp is None or hp == "snr" or (_number(hp) and hp > 0), "integrate", "highpass",
               '"snr", a positive number or null', hp)  # fmt: skip
        _fraction("integrate", "corner_cap_f1_fraction", self.corner_cap_f1_fraction)
        _fraction("integrate", "band_corner_fraction", self.band_corner_fraction)


@dataclass(frozen=True)
class DriftSettings:
    """Step 6: coverage, story drift, the band (:mod:`pipeline.uncertainty`) and step 5b."""

    min_observed_fraction: float = 0.5
    max_unbridged_s: float = 0.1
    min_usable_fraction: float = 0.1
    max_outvoted_fraction: float = 0.25
    """A phone its floor mates outvoted on more of the shaking is rejected while two floor
    mates within it remain; the band's bootstrap leaves it out too."""
    band_level: float = 0.9
    band_replicates: int = 40
    band_seed: int = 0
    model_error_fraction: float = 0.10
    """Relative sd of the error the bootstrap cannot see."""
    noise_bias_correction: bool = True
    height_filter: bool = False
    """Step 6a (:mod:`pipeline.height_filter`), off by default."""
    restore_low_band: bool = True
    """Step 5b: the band under the high-pass restored from the story shear."""
    flow_fraction: float = shear.FLOW_FRACTION
    restore_min_r2: float = shear.MIN_R2
    restore_min_plastic_cut: float = shear.MIN_PLASTIC_CUT
    restore_min_ductility: float = shear.MIN_APPARENT_DUCTILITY
    restore_error_quantiles: tuple[float, float] = (-0.374, 0.074)
    """Step 5b's own error, 5 % / 95 % quantiles, once past the yellow limit
    (bench/results/restore_error.md)."""

    def check(self) -> None:
        for key in ("min_observed_fraction", "min_usable_fraction", "max_outvoted_fraction"):
            _share("drift", key, getattr(self, key))
        _check(_number(self.max_unbridged_s) and self.max_unbridged_s >= 0, "drift",
               "max_unbridged_s", "a number >= 0", self.max_unbridged_s)  # fmt: skip
        _check(_number(self.band_level) and 0 < self.band_level < 1, "drift", "band_level",
               "a number in (0, 1)", self.band_level)  # fmt: skip
        _count("drift", "band_replicates", self.band_replicates)
        _count("drift", "band_seed", self.band_seed)
        _check(_number(self.model_error_fraction) and self.model_error_fraction >= 0, "drift",
               "model_error_fraction", "a number >= 0", self.model_error_fraction)  # fmt: skip
        for key in ("noise_bias_correction", "height_filter", "restore_low_band"):
            _flag("drift", key, getattr(self, key))
        q = self.restore_error_quantiles
        _check(
            isinstance(q, (list, tuple))
            and len(q) == 2
            and all(_number(v) for v in q)
            and -1.0 < q[0] <= 0.0 <= q[1],
            "drift",
            "restore_error_quantiles",
            "[q05, q95] with -1 < q05 <= 0 <= q95",
            q,
        )


@dataclass(frozen=True)
class TagSettings:
    """The placard rule (:func:`pipeline.tagging.placard`)."""

    limits: Mapping[str, Mapping[str, float]] = field(
        default_factory=lambda: copy.deepcopy(DEFAULT_DRIFT_LIMITS)
    )
    contested_min_phones: int = 2
    """A floor where this many phones were outvoted on over ``contested_fraction`` of the
    shaking is contested: a non-green placard resting on it is not posted."""
    contested_fraction: float = 0.2

    def check(self) -> None:
        _check(isinstance(self.limits, Mapping), "tag", "limits",
               "an object of structure types", self.limits)  # fmt: skip
        _count("tag", "contested_min_phones", self.contested_min_phones)
        _share("tag", "contested_fraction", self.contested_fraction)


STEPS: dict[str, type] = {
    "stamps": StampsSettings,
    "pre_event": PreEventSettings,
    "denoise": DenoiseSettings,
    "slip": SlipSettings,
    "orient": OrientSettings,
    "sync": SyncSettings,
    "consensus": consensus.ConsensusParams,
    "fuse": FuseSettings,
    "bridge": BridgeSettings,
    "integrate": IntegrateSettings,
    "drift": DriftSettings,
    "tag": TagSettings,
}
"""Step name -> its settings class, in the order of the effective config."""


@dataclass(frozen=True)
class ChainConfig:
    """Every step's settings; build it with :func:`chain_config`."""

    stamps: StampsSettings = field(default_factory=StampsSettings)
    pre_event: PreEventSettings = field(default_factory=PreEventSettings)
    denoise: DenoiseSettings = field(default_factory=DenoiseSettings)
    slip: SlipSettings = field(default_factory=SlipSettings)
    orient: OrientSettings = field(default_factory=OrientSettings)
    sync: SyncSettings = field(default_factory=SyncSettings)
    consensus: consensus.ConsensusParams = field(default_factory=consensus.ConsensusParams)
    fuse: FuseSettings = field(default_factory=FuseSettings)
    bridge: BridgeSettings = field(default_factory=BridgeSettings)
    integrate: IntegrateSettings = field(default_factory=IntegrateSettings)
    drift: DriftSettings = field(default_factory=DriftSettings)
    tag: TagSettings = field(default_factory=TagSettings)

    def as_dict(self) -> dict[str, Any]:
        """The effective config as JSON-ready data: ``version`` and each step's parameters."""
        out: dict[str, Any] = {"version": CONFIG_VERSION}
        for step in STEPS:
            params = {}
            for f in dataclasses.fields(getattr(self, step)):
                value = getattr(getattr(self, step), f.name)
                if isinstance(value, tuple):
                    value = list(value)
                elif isinstance(value, Mapping):
                    value = copy.deepcopy(dict(value))
                params[f.name] = value
            out[step] = params
        return out


def default_config() -> ChainConfig:
    """Every step at its defaults."""
    return chain_config()


def chain_config(overrides: Mapping[str, Any] | None = None) -> ChainConfig:
    """The defaults with ``overrides`` merged in, every value checked.

    ``overrides`` maps step names to objects of parameters (one level deep per step).
    With a ``version`` key it is a stored effective config (:meth:`ChainConfig.as_dict`),
    migrated to :data:`CONFIG_VERSION` first (:func:`migrate`). Raises ValueError
    naming the step and the key of the first bad value.
    """
    if overrides is None:
        overrides = {}
    if not isinstance(overrides, Mapping):
        raise ValueError(
            f"chain overrides must be an object of steps, got {type(overrides).__name__}"
        )
    if "version" in overrides:
        overrides = migrate(overrides)
    steps = {}
    for step, params in overrides.items():
        if step == "version":
            continue
        if step not in STEPS:
            raise ValueError(f"unknown chain step {step!r}; steps are {sorted(STEPS)}")
        if not isinstance(params, Mapping):
            raise ValueError(f"parameters of step {step!r} must be an object, got {params!r}")
        known = {f.name for f in dataclasses.fields(STEPS[step])}
        unknown = set(params) - known
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)} for step {step!r}")
        values = {
            k: tuple(v) if isinstance(v, list) else copy.deepcopy(v) for k, v in params.items()
        }
        steps[step] = STEPS[step](**values)
    cfg = ChainConfig(**steps)
    for step in STEPS:
        check = getattr(getattr(cfg, step), "check", None)
        if check is not None:
            check()
    return cfg


def _to_v8(doc: dict) -> None:
    # v8 added step 5b's own error; none reproduces v7's band
    doc.setdefault("drift", {}).setdefault("restore_error_quantiles", [0.0, 0.0])


def _to_v9(doc: dict) -> None:
    # v9 added step 4b, the modal retiming
    doc.setdefault("sync", {}).setdefault("modal", False)


def _to_v10(doc: dict) -> None:
    # v10 made the step 2 method a choice; the only one before was the subspace fit
    doc.setdefault("sync", {}).setdefault("method", "subspace")


def _to_v11(doc: dict) -> None:
    # v11 turned every phone into the building frame and used both horizontal axes
    doc.setdefault("orient", {}).setdefault("horizontal", "x")


MIGRATIONS: dict[int, Callable[[dict], None]] = {
    8: _to_v8,
    9: _to_v9,
    10: _to_v10,
    11: _to_v11,
}
"""Target version -> the change that lifts a config of the version before it."""


def migrate(doc: Mapping[str, Any]) -> dict[str, Any]:
    """A stored config of an older version lifted to :data:`CONFIG_VERSION`, as overrides.

    Each parameter added since ``doc["version"]`` gets the value that reproduces the older
    chain. Raises ValueError for a version that is not a whole number, one newer than this
    chain, or one before :data:`OLDEST_REPLAYABLE_VERSION`.
    """
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ValueError(f"config version must be a whole number, got {version!r}")
    if version > CONFIG_VERSION:
        raise ValueError(f"config version {version} is newer than this chain ({CONFIG_VERSION})")
    if version < OLDEST_REPLAYABLE_VERSION:
        raise ValueError(
            f"config version {version} cannot be replayed: versions before "
            f"{OLDEST_REPLAYABLE_VERSION} changed the chain's code, not only its parameters"
        )
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in doc.items() if k != "version"}
    for target in range(version + 1, CONFIG_VERSION + 1):
        MIGRATIONS[target](out)
    return out
