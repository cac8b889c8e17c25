"""Settings: environment prefix, derived defaults, checks that name the bad value."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from pipeline.tagging import DEFAULT_DRIFT_LIMITS
from service.settings import DEV_ADMIN_KEY, Settings, with_dev_admin_key


def test_environment_with_prefix(monkeypatch, tmp_path):
    monkeypatch.setenv("QUAKETAG_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("QUAKETAG_ADMIN_KEY", "s3cret")
    monkeypatch.setenv("QUAKETAG_ZENOH_LISTEN", "tcp/127.0.0.1:7448, tcp/127.0.0.1:7449")
    monkeypatch.setenv("QUAKETAG_ZENOH_CONNECT", '["tcp/10.0.0.1:7447"]')
    monkeypatch.setenv("QUAKETAG_MAX_FUTURE_SKEW_S", "null")
    monkeypatch.setenv("QUAKETAG_MAX_REQUEST_BYTES", "2048")
    monkeypatch.setenv("QUAKETAG_DRIFT_LIMITS", '{"wood-frame": {"yellow": 0.01, "red": 0.02}}')
    settings = Settings()
    assert settings.database_url == f"sqlite:///{tmp_path / 'quaketag.db'}"
    assert settings.admin_key_value == "s3cret"
    assert "s3cret" not in repr(settings)
    assert settings.zenoh_listen == ["tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"]
    assert settings.zenoh_connect == ["tcp/10.0.0.1:7447"]
    assert settings.max_future_skew_s is None
    assert settings.max_request_bytes == 2048
    assert settings.chain_config() == {
        "tag": {"limits": {"wood-frame": {"yellow": 0.01, "red": 0.02}}}
    }


def test_defaults():
    settings = Settings(data_dir=Path("/srv/qt"))
    assert settings.database_url == "sqlite:////srv/qt/quaketag.db"
    assert settings.max_request_bytes == 1024 * 1024
    assert settings.drift_limits == DEFAULT_DRIFT_LIMITS
    assert settings.drift_limits is not DEFAULT_DRIFT_LIMITS  # a copy, not the module's dict
    assert settings.zenoh_listen == ["tcp/127.0.0.1:7447"]
    assert settings.zenoh_multicast_scouting is False


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"drift_limits": {"x": {"yellow": 0.03, "red": 0.02}}}, "0 < yellow < red"),
        ({"drift_limits": {"x": {"yellow": 0.01}}}, "exactly the keys yellow and red"),
        ({"drift_limits": {}}, "drift_limits is empty"),
        ({"trigger_ratio": 3.0, "detrigger_ratio": 3.0}, "detrigger_ratio 3.0 must be below"),
        ({"sta_s": 20.0, "lta_s": 10.0}, "sta_s 20.0 must be shorter"),
        ({"max_request_bytes": 0}, "greater than 0"),
        ({"max_samples_per_chunk": 10**6}, "less than or equal to 100000"),
        ({"no_such_setting": 1}, "Extra inputs are not permitted"),
    ],
)
def test_bad_values_are_named(kwargs, message):
    with pytest.raises(ValidationError, match=message):
        Settings(**kwargs)


def test_dev_admin_key_only_when_unset():
    unset, used = with_dev_admin_key(Settings(admin_key=None))
    assert used and unset.admin_key_value == DEV_ADMIN_KEY
    given, used = with_dev_admin_key(Settings(admin_key="mine"))
    assert not used and given.admin_key_value == "mine"
