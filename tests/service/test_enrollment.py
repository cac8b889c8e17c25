"""Registration throttling (RELIABILITY_TESTS E4): per client IP and per admin credential."""

from __future__ import annotations

import logging

import pytest
from sqlalchemy import func, select

from service.ratelimit import EnrollmentThrottle
from service.settings import Settings
from service.store.models import Device
from tests.service.helpers import ADMIN_KEY, BUILDING, admin, device_doc


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def throttle(app, rate_per_min: float, burst: int, clock: FakeClock) -> EnrollmentThrottle:
    app.state.enrollment_throttle = EnrollmentThrottle(
        rate_per_min, burst, alert_interval_s=60.0, clock=clock
    )
    return app.state.enrollment_throttle


def devices(sessions) -> int:
    with sessions() as session:
        return int(session.scalar(select(func.count()).select_from(Device)))


def test_a_burst_of_registrations_then_429_with_retry_after(app, client, sessions, caplog):
    clock = FakeClock()
    state = throttle(app, 6.0, 3, clock)  # one every 10 s after 3 at once
    assert client.post("/v1/buildings", json=BUILDING, headers=admin()).status_code == 201
    for i in range(2):
        r = client.post("/v1/devices", json=device_doc(f"b17-f1-p0{i}"), headers=admin())
        assert r.status_code == 201, r.text
    with caplog.at_level(logging.WARNING, logger="service.ratelimit"):
        for i in range(3):
            r = client.post("/v1/devices", json=device_doc(f"b17-f2-p0{i}", 2), headers=admin())
            assert r.status_code == 429
            assert r.headers["Retry-After"] == "10"
            assert r.json()["code"] == "enrollment_throttled"
            assert "client IP" in r.json()["detail"] and "6 per minute" in r.json()["detail"]
    assert devices(sessions) == 2  # nothing registered by a refused request
    assert state.refused["ip"] == 3
    # one warning for the flood, not one per refused request
    alerts = [r for r in caplog.records if "enrollment throttled" in r.getMessage()]
    assert len(alerts) == 1 and state.alerts == 1
    clock.t += 10.0  # one registration more
    r = client.post("/v1/devices", json=device_doc("b17-f2-p00", 2), headers=admin())
    assert r.status_code == 201
    assert (
        client.post("/v1/devices", json=device_doc("b17-f2-p01", 2), headers=admin()).status_code
        == 429
    )
    clock.t += 61.0  # past the alert interval: the next refusal warns again, with its count
    for _ in range(8):  # refill 6 (capped at 3), then 5 refused
        client.post("/v1/devices", json=device_doc("b17-f2-p01", 2), headers=admin())
    assert state.alerts == 2 and state.refused["ip"] == 1 + 3 + 5


def test_wrong_admin_keys_spend_the_ip_budget(app, client, sessions):
    throttle(app, 1.0, 2, FakeClock())
    for _ in range(2):
        r = client.post("/v1/buildings", json=BUILDING, headers=admin("guess"))
        assert r.status_code == 401
    # a guessing client is throttled before its key is even looked at
    assert client.post("/v1/buildings", json=BUILDING, headers=admin("guess")).status_code == 429
    assert client.post("/v1/buildings", json=BUILDING, headers=admin()).status_code == 429


def test_the_ip_and_the_credential_have_separate_buckets(app, client):
    state = throttle(app, 1.0, 2, FakeClock())
    assert client.post("/v1/buildings", json=BUILDING, headers=admin()).status_code == 201
    assert client.post("/v1/devices", json=device_doc(), headers=admin()).status_code == 201
    assert client.post("/v1/devices", json=device_doc(), headers=admin()).status_code == 429
    # another client IP still reaches the admin check; the same credential is spent anyway
    state.limiter.refill("ip:testclient")
    r = client.post("/v1/devices", json=device_doc(), headers=admin())
    assert r.status_code == 429
    assert "admin credential" in r.json()["detail"]
    assert state.refused == {"ip": 1, "admin": 1}


def test_reads_are_not_throttled(app, client):
    throttle(app, 1.0, 1, FakeClock())
    assert client.post("/v1/buildings", json=BUILDING, headers=admin()).status_code == 201
    for _ in range(5):
        assert client.get("/v1/buildings/b17").status_code == 200


def test_a_rate_of_zero_turns_throttling_off(app, client):
    throttle(app, 0.0, 1, FakeClock())
    assert client.post("/v1/buildings", json=BUILDING, headers=admin()).status_code == 201
    for i in range(5):
        r = client.post("/v1/devices", json=device_doc(f"b17-f1-p0{i}"), headers=admin())
        assert r.status_code == 201


def test_devices_enrolled_per_hour_under_the_default_policy():
    """One registration attempt a second for an hour from one key: what gets through."""
    defaults = Settings(database_url="sqlite://", admin_key=ADMIN_KEY)
    clock = FakeClock()
    state = EnrollmentThrottle(defaults.enroll_rate_per_min, defaults.enroll_burst, clock=clock)
    accepted = 0
    for _ in range(3601):  # t = 0 .. 3600 s, both ends included
        accepted += state.take("admin", "k") is None
        clock.t += 1.0
    expected = defaults.enroll_burst + 60 * defaults.enroll_rate_per_min
    assert accepted == state.per_hour() == pytest.approx(expected, abs=1)
    assert accepted == 420  # 300 at once, then 2 a minute
    assert accepted < 10_000 / 20  # an E4 flood of 10,000 in an hour is refused 95 % or more
    assert EnrollmentThrottle(0.0, 1).per_hour() is None
