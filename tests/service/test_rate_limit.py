"""Per-device ingest rate limits (service/ratelimit.py): 429 with Retry-After, nothing stored."""

from __future__ import annotations

import pytest

from service.ratelimit import RateLimiter
from tests.service.helpers import make_frame, register
from tests.service.test_api_ingest import n_chunks, post_frames

A, B = "b17-f1-p01", "b17-f2-p01"


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_bucket_refills_at_its_rate_and_caps_at_its_burst():
    clock = FakeClock()
    limiter = RateLimiter(2.0, 4, clock=clock)
    assert limiter.take("k", 4) is None  # the whole burst at once
    assert limiter.take("k", 1) == pytest.approx(0.5)  # empty: 1 chunk in 1 / 2 s
    clock.t += 1.0  # +2 chunks
    assert limiter.take("k", 2) is None
    assert limiter.take("other", 4) is None  # keys are independent
    clock.t += 100.0  # refills to the burst, no further
    assert limiter.take("k", 4) is None
    assert limiter.take("k", 0.5) is not None
    assert limiter.take("k", 10) == pytest.approx(2.0)  # over the burst: refill time of it
    assert RateLimiter.retry_after_header(0.2) == "1"
    assert RateLimiter.retry_after_header(2.01) == "3"


def test_a_rate_of_zero_is_off_and_a_bad_burst_is_refused():
    assert RateLimiter(0.0, 0).take("k", 10**6) is None
    with pytest.raises(ValueError, match="burst"):
        RateLimiter(5.0, 0)


def test_over_the_rate_a_device_gets_429_and_nothing_is_stored(app, client, sessions):
    tokens = register(client, A, B)
    clock = FakeClock()
    app.state.rate_limiter = RateLimiter(1.0, 3, clock=clock)
    frames = [make_frame(A, seq) for seq in range(4)]
    assert post_frames(client, tokens[A], frames[:3]).status_code == 200
    r = post_frames(client, tokens[A], frames[3:])
    assert r.status_code == 429
    assert r.headers["Retry-After"] == "1"
    assert r.json()["code"] == "rate_limited" and A in r.json()["detail"]
    assert n_chunks(sessions) == 3
    # another device's token has its own bucket
    assert post_frames(client, tokens[B], [make_frame(B, 0)]).status_code == 200
    clock.t += 1.0
    assert post_frames(client, tokens[A], frames[3:]).status_code == 200
    assert n_chunks(sessions) == 5


def test_the_http_sender_waits_out_a_429_and_resends():
    import httpx

    from protocol.http_sender import HttpSender
    from protocol.senders import DeviceRef

    answers = [
        httpx.Response(429, headers={"Retry-After": "0"}, json={"detail": "slow down"}),
        httpx.Response(200, json={"device_id": A, "accepted": [0], "duplicate": []}),
    ]
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.url.path)
        return answers[len(seen) - 1]

    sender = HttpSender("http://quaketag.test")
    sender.client = httpx.Client(
        base_url="http://quaketag.test", transport=httpx.MockTransport(handler)
    )
    device = DeviceRef(device_id=A, building_id="b17", floor=1, token="t")
    sender.send_chunks(device, [make_frame(A, 0)])
    assert seen == ["/v1/ingest/chunks", "/v1/ingest/chunks"]
    assert sender.confirm(device, {0}) == set()  # nothing left unconfirmed
