"""The service's configuration: one typed pydantic-settings object (env prefix ``QUAKETAG_``).

Every knob of ``quaketag serve`` lives here, in SI units with the unit in the
name. Values come from keyword arguments, then ``QUAKETAG_*`` environment
variables, then the defaults below. List settings accept JSON
(``'["tcp/127.0.0.1:7447"]'``) or a comma-separated string; mapping settings
(``QUAKETAG_DRIFT_LIMITS``, ``QUAKETAG_CHAIN_OVERRIDES``) are JSON. An unset
optional value reads ``null`` in the environment.

The app reads the object through the FastAPI dependency
:func:`service.api.deps.get_settings`, so tests override it there or pass
their own ``Settings`` to :func:`service.api.app.create_app`.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from pipeline.tagging import DEFAULT_DRIFT_LIMITS, drift_limits
from protocol.wire import HARD_MAX_FRAMES_PER_REQUEST, HARD_MAX_SAMPLES_PER_FRAME

DEV_ADMIN_KEY = "quaketag-dev-admin-key"
"""The admin key :func:`with_dev_admin_key` fills in when ``QUAKETAG_ADMIN_KEY`` is unset.

For a development machine only; ``quaketag serve`` prints it at start so the
operator sees that the service is not protected by a secret.
"""

EndpointList = Annotated[list[str], NoDecode]


class Settings(BaseSettings):
    """All settings of the quaketag service (see the module docstring for the sources)."""

    model_config = SettingsConfigDict(
        env_prefix="QUAKETAG_",
        env_parse_none_str="null",
        extra="forbid",
        validate_default=True,
    )

    # --- store -----------------------------------------------------------------
    data_dir: Path = Field(
        Path("quaketag-data"), description="folder of the embedded SQLite database"
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL; default sqlite:///<data_dir>/quaketag.db, "
        "PostgreSQL as postgresql+psycopg://user@host:5432/db",
    )

    # --- auth --------------------------------------------------------------------
    admin_key: SecretStr | None = Field(
        None,
        description="value of the X-Admin-Key header that registration needs; unset means "
        "no admin request is accepted (quaketag serve fills in a printed development key)",
    )

    # --- zenoh -------------------------------------------------------------------
    zenoh_config_file: Path | None = Field(None, description="zenoh JSON5 config file")
    zenoh_listen: EndpointList = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="zenoh listen endpoints"
    )
    zenoh_connect: EndpointList = Field(
        default_factory=list, description="zenoh endpoints (routers, peers) to connect to"
    )
    zenoh_multicast_scouting: bool = Field(
        False, description="zenoh multicast scouting; off so tests and demos stay on loopback"
    )

    # --- ingest limits -----------------------------------------------------------
    ingest_rate_chunks_per_s: float = Field(
        50.0,
        ge=0,
        description="per device token: chunks (a noise window counts as one) per second "
        "accepted over HTTP, a token bucket (service/ratelimit.py); 0 turns it off",
    )
    ingest_burst_chunks: int = Field(
        600, ge=1, description="per device token: chunks accepted at once before the rate applies"
    )
    enroll_rate_per_min: float = Field(
        2.0,
        ge=0,
        description="registrations (POST /v1/buildings and /v1/devices) per minute accepted "
        "per admin credential and, separately, per client IP, a token bucket "
        "(service/ratelimit.py, RELIABILITY_TESTS E4); 0 turns it off",
    )
    enroll_burst: int = Field(
        300,
        ge=1,
        description="registrations accepted at once per admin credential and per client IP "
        "before the rate applies (a large building's phones, registered twice)",
    )
    enroll_alert_interval_s: float = Field(
        60.0,
        gt=0,
        description="a throttled credential or IP is logged (warning) at most once this often, s",
    )
    max_request_bytes: int = Field(
        1024 * 1024, gt=0, description="largest accepted HTTP request body (413 beyond), bytes"
    )
    max_samples_per_chunk: int = Field(
        10_000, gt=0, le=HARD_MAX_SAMPLES_PER_FRAME, description="samples in one chunk"
    )
    max_noise_samples: int = Field(
        20_000, gt=1, le=HARD_MAX_SAMPLES_PER_FRAME, description="samples in one noise window"
    )
    max_chunks_per_request: int = Field(
        100, gt=0, le=HARD_MAX_FRAMES_PER_REQUEST, description="chunks in one HTTP batch"
    )
    max_future_skew_s: float | None = Field(
        300.0,
        gt=0,
        description="a stamp later than the server's clock plus this is rejected; "
        "null disables the check (replaying old recordings with future stamps)",
    )
    max_past_age_s: float | None = Field(
        None,
        gt=0,
        description="a stamp older than the server's clock minus this is rejected; "
        "null (default) accepts any stamp after 2000-01-01",
    )

    # --- event detection (per-building workers) ---------------------------------
    sta_s: float = Field(1.0, gt=0, description="STA window of the STA/LTA trigger, s")
    lta_s: float = Field(10.0, gt=0, description="LTA window of the STA/LTA trigger, s")
    trigger_ratio: float = Field(4.0, gt=1, description="STA/LTA ratio that triggers a device")
    detrigger_ratio: float = Field(1.5, gt=0, description="STA/LTA ratio that ends a trigger")
    coincidence_window_s: float = Field(
        5.0, gt=0, description="device triggers within this window count as coincident, s"
    )
    min_floors: int = Field(2, ge=1, description="coincident triggers needed on this many floors")
    min_devices: int = Field(2, ge=1, description="coincident triggers needed from this many")
    min_duration_s: float = Field(1.0, ge=0, description="shortest building trigger kept, s")
    quiet_end_s: float = Field(10.0, gt=0, description="the event ends after this long quiet, s")
    grace_s: float = Field(60.0, ge=0, description="late data within this re-assesses, s")
    buffer_s: float = Field(600.0, gt=0, description="per-device buffer horizon, s")
    probation_s: float = Field(
        86_400.0,
        ge=0,
        description="a phone registered on its building and floor less than this before an "
        "event's data window is on probation for it: its data can refine the assessment but "
        "not change the tag (pipeline/probation.py, RELIABILITY_TESTS E4); 0 turns it off "
        "(replaying recordings on phones registered for the replay), s",
    )

    # --- assessment -------------------------------------------------------------
    drift_limits: dict[str, dict[str, float]] = Field(
        default_factory=lambda: copy.deepcopy(DEFAULT_DRIFT_LIMITS),
        description="tag limits by structure type: {type: {yellow: idr, red: idr}}",
    )
    chain_overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="overrides of the assessment chain's config, by step name",
    )

    # --- scale-out (quaketag api / quaketag worker) ------------------------------
    worker_name: str | None = Field(
        None,
        max_length=128,
        description="this worker's lease owner name; default <hostname>-<pid>",
    )
    worker_lease_s: float = Field(
        15.0, gt=0, description="a building's lease lasts this long unless its worker renews it, s"
    )
    worker_poll_s: float = Field(
        0.5, gt=0, description="a worker polls for new chunks and renews its leases this often, s"
    )
    worker_lookback_s: float = Field(
        10.0,
        gt=0,
        description="a worker re-reads chunks received this long before its cursor (commits "
        "that land late), s",
    )
    worker_heartbeat_file: Path | None = Field(
        None, description="a file the worker touches every poll (container healthcheck)"
    )

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_endpoints(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                import json

                return json.loads(text)
            return [item.strip() for item in text.split(",") if item.strip()]
        return value

    @field_validator("drift_limits")
    @classmethod
    def _check_limits(cls, value: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
        if not value:
            raise ValueError("drift_limits is empty; it needs at least one structure type")
        for structure_type, entry in value.items():
            if set(entry) != {"yellow", "red"}:
                raise ValueError(
                    f"drift_limits[{structure_type!r}] needs exactly the keys yellow and red, "
                    f"got {sorted(entry)}"
                )
            drift_limits(structure_type, value)  # 0 < yellow < red, a sentence otherwise
        return value

    @model_validator(mode="after")
    def _derived(self) -> Settings:
        if self.database_url is None:
            self.database_url = f"sqlite:///{self.data_dir / 'quaketag.db'}"
        if self.detrigger_ratio >= self.trigger_ratio:
            raise ValueError(
                f"detrigger_ratio {self.detrigger_ratio} must be below "
                f"trigger_ratio {self.trigger_ratio}"
            )
        if self.sta_s >= self.lta_s:
            raise ValueError(f"sta_s {self.sta_s} must be shorter than lta_s {self.lta_s}")
        return self

    @property
    def admin_key_value(self) -> str | None:
        """The admin key in clear, or ``None`` when unset."""
        return None if self.admin_key is None else self.admin_key.get_secret_value()

    def chain_config(self) -> dict[str, Any]:
        """Overrides for :func:`pipeline.chain.assess`: ``chain_overrides`` and the limits."""
        overrides = copy.deepcopy(self.chain_overrides)
        overrides.setdefault("tag", {})["limits"] = copy.deepcopy(self.drift_limits)
        return overrides


def with_dev_admin_key(settings: Settings) -> tuple[Settings, bool]:
    """``settings`` with :data:`DEV_ADMIN_KEY` filled in when no admin key is set.

    Returns the settings and whether the development default was used, so the
    caller can print a warning.
    """
    if settings.admin_key is not None:
        return settings, False
    return settings.model_copy(update={"admin_key": SecretStr(DEV_ADMIN_KEY)}), True
