"""The soak bench's pure parts: bucket statistics, the pass/fail rules, the last line.

No service runs here (``bench/soak.py`` itself is the soak); these pin how its numbers are
computed, so a report of "PASS" means what the module docstring says.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from bench.soak import (
    CommitPoller,
    bucket_stats,
    last_line,
    memory_kib,
    parse_args,
    rss_slope_mib_per_h,
    second_of_frames,
    verdicts,
)

T0 = 1_000_000.0


def _run(latency_s: np.ndarray, stored: np.ndarray | None = None, seconds: int = 4):
    """Two phones sending one chunk a second for ``seconds`` s; given latencies per chunk."""
    send = T0 + np.arange(seconds)[:, None] + np.array([0.0, 0.5])[None, :]
    commit = send + latency_s
    kept = np.ones(send.shape, dtype=bool) if stored is None else stored
    return send, commit, kept


def _samples(rss_mib: list[float], every_s: float = 1.0) -> list[dict]:
    """VmRSS as given, of which 60 MiB mapped files and the rest anonymous."""
    return [
        {
            "t_s": T0 + i * every_s,
            "rss_kib": round(m * 1024),
            "anon_kib": round((m - 60.0) * 1024),
            "file_kib": 60 * 1024,
            "fds": 40 + i,
            "load1": 1.0 + i,
        }
        for i, m in enumerate(rss_mib)
    ]


def test_bucket_stats_counts_and_percentiles_per_bucket():
    latency = np.array([[0.1, 0.2], [0.3, 0.4], [1.0, 1.0], [2.0, 3.0]])
    stored = np.ones((4, 2), dtype=bool)
    stored[3, 1] = False  # sent in bucket 1, never stored
    send, commit, _ = _run(latency)
    commit[3, 1] = np.nan
    rows = bucket_stats(send, commit, stored, T0, 2.0, 2, _samples([100, 101, 102, 103]))
    assert [r["sent"] for r in rows] == [4, 4]
    assert [r["stored"] for r in rows] == [4, 3]
    assert [r["lost"] for r in rows] == [0, 1]
    assert rows[0]["p50_ms"] == pytest.approx(250.0)
    assert rows[0]["max_ms"] == pytest.approx(400.0)
    assert rows[0]["p99_ms"] == pytest.approx(np.percentile([100, 200, 300, 400], 99))
    assert rows[1]["max_ms"] == pytest.approx(2000.0)
    assert rows[1]["latency_n"] == 3
    assert (rows[0]["rss_mib_min"], rows[0]["rss_mib_max"], rows[0]["rss_mib_last"]) == (
        100.0,
        101.0,
        101.0,
    )
    assert (rows[1]["anon_mib_min"], rows[1]["anon_mib_max"], rows[1]["anon_mib_last"]) == (
        42.0,
        43.0,
        43.0,
    )
    assert (rows[1]["file_mib_min"], rows[1]["file_mib_max"]) == (60.0, 60.0)
    assert (rows[1]["fds_min"], rows[1]["fds_max"], rows[1]["fds_last"]) == (42, 43, 43)
    assert [r["load1_max"] for r in rows] == [2.0, 4.0]


def test_bucket_stats_stored_but_unseen_is_not_lost_and_has_no_latency():
    send, commit, stored = _run(np.full((4, 2), 0.1))
    commit[0, 0] = np.nan  # committed, but the poll window had moved on
    rows = bucket_stats(send, commit, stored, T0, 2.0, 2, [])
    assert rows[0]["lost"] == 0
    assert rows[0]["late_unmeasured"] == 1
    assert rows[0]["latency_n"] == 3
    assert rows[0]["rss_mib_min"] is None


def test_bucket_stats_unsent_chunks_are_not_counted_and_late_batches_go_last():
    send, commit, stored = _run(np.full((4, 2), 0.1))
    send[0, 0] = np.nan  # never sent (the run stopped)
    send[3, 1] = T0 + 10.0  # a batch that ran past the end
    lag = np.array([0.0, 0.002, 0.5, 0.001])
    rows = bucket_stats(send, commit, stored, T0, 2.0, 2, [], lag)
    assert [r["sent"] for r in rows] == [3, 4]
    assert rows[0]["send_lag_max_ms"] == pytest.approx(2.0)
    assert rows[1]["send_lag_max_ms"] == pytest.approx(500.0)


def _buckets(p99_first, p99_last, lost=(0, 0)):
    return [
        {"sent": 10, "stored": 10 - lost[0], "lost": lost[0], "p99_ms": p99_first,
         "rss_mib_min": 100.0, "rss_mib_max": 101.0},
        {"sent": 10, "stored": 10 - lost[1], "lost": lost[1], "p99_ms": p99_last,
         "rss_mib_min": 102.0, "rss_mib_max": 104.0},
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("first", "last", "ok"),
    [
        (50.0, 140.0, True),  # more than 2x, but within +100 ms
        (300.0, 590.0, True),  # more than +100 ms, but within 2x
        (300.0, 610.0, False),  # both exceeded
        (50.0, 151.0, False),
        (200.0, 100.0, True),  # faster at the end
    ],
)
def test_latency_rule_is_2x_or_plus_100_ms(first, last, ok):
    checks = verdicts(_buckets(first, last), _samples([100, 100, 100]), T0, 1.0)
    assert checks["latency_p99_flat"]["ok"] is ok


def test_latency_rule_fails_without_measurements():
    checks = verdicts(_buckets(None, 10.0), _samples([100, 100]), T0, 1.0)
    assert checks["latency_p99_flat"]["ok"] is False


def test_rss_rule_ignores_the_warm_up_bucket_and_allows_10_percent():
    # first bucket (t < T0 + 2): 50 MiB, then 100 .. 110 MiB: flat after warm-up
    samples = _samples([50, 50, 100, 105, 110])
    assert verdicts(_buckets(10, 10), samples, T0, 2.0)["rss_flat"]["ok"] is True
    samples = _samples([50, 50, 100, 105, 110.5])
    assert verdicts(_buckets(10, 10), samples, T0, 2.0)["rss_flat"]["ok"] is False
    assert verdicts(_buckets(10, 10), _samples([50]), T0, 2.0)["rss_flat"]["ok"] is False


def test_rss_slope_is_the_least_squares_line_after_the_warm_up():
    # warm-up at 50 MiB, then +1 MiB every 10 s with +-0.5 MiB of alternating noise
    rss = [50.0, 50.0] + [100.0 + i + (0.5 if i % 2 else -0.5) for i in range(30)]
    samples = _samples(rss, every_s=10.0)
    t = np.arange(30) * 10.0 / 3600.0
    expected = np.polyfit(t, rss[2:], 1)[0]
    assert rss_slope_mib_per_h(samples, T0 + 20.0) == pytest.approx(expected)
    assert expected == pytest.approx(360.0, rel=0.01)  # 1 MiB per 10 s
    checks = verdicts(_buckets(10, 10), samples, T0, 20.0)
    assert checks["rss_flat"]["slope_mib_per_h"] == pytest.approx(expected)
    assert f"slope {expected:+.1f} MiB/h" in checks["rss_flat"]["detail"]
    assert checks["rss_flat"]["ok"] is False  # 99.5 .. 129.5 MiB: the 10 % rule still judges


def test_rss_slope_of_a_flat_run_is_zero_and_needs_two_samples():
    flat = _samples([50, 100, 100, 100])
    assert rss_slope_mib_per_h(flat, T0 + 1.0) == pytest.approx(0.0, abs=1e-9)
    assert rss_slope_mib_per_h(flat, T0 + 3.0) is None
    assert (
        verdicts(_buckets(10, 10), _samples([50]), T0, 2.0)["rss_flat"]["slope_mib_per_h"] is None
    )


def test_memory_kib_reads_vmrss_rssanon_and_rssfile():
    status = (
        "Name:\tpython\nVmHWM:\t  300000 kB\nVmRSS:\t  240000 kB\n"
        "RssAnon:\t  150000 kB\nRssFile:\t   70000 kB\nRssShmem:\t   20000 kB\nThreads:\t25\n"
    )
    assert memory_kib(status) == {"rss_kib": 240000, "anon_kib": 150000, "file_kib": 70000}
    with pytest.raises(ValueError, match="RssAnon, RssFile"):
        memory_kib("VmRSS:\t  240000 kB\n")


def test_loss_rule_and_verdict_in_the_last_line():
    good = _buckets(10.0, 12.0)
    checks = verdicts(good, _samples([100, 100, 100]), T0, 1.0)
    assert all(c["ok"] for c in checks.values())
    line = last_line("zenoh", 2, 2.0, good, checks)
    assert line == (
        "soak transport=zenoh phones=2 minutes=2 sent=20 stored=20 lost=0 p99_first_ms=10.0 "
        "p99_last_ms=12.0 rss_mib_min=102.0 rss_mib_max=104.0 rss_slope_mib_per_h=+0.0 "
        "verdict=PASS"
    )
    lossy = _buckets(10.0, 12.0, lost=(0, 1))
    checks = verdicts(lossy, _samples([100, 100, 100]), T0, 1.0)
    assert checks["zero_loss"]["ok"] is False
    line = last_line("http", 2, 2.0, lossy, checks)
    assert re.fullmatch(r"soak transport=http .* stored=19 lost=1 .* verdict=FAIL", line)


def test_last_line_without_measurements_says_n_a():
    empty = _buckets(None, None)
    for b in empty:
        b["rss_mib_min"] = b["rss_mib_max"] = None
    line = last_line("zenoh", 1, 2.0, empty, verdicts(empty, [], T0, 1.0))
    assert (
        "p99_first_ms=n/a p99_last_ms=n/a rss_mib_min=n/a rss_mib_max=n/a "
        "rss_slope_mib_per_h=n/a verdict=FAIL"
    ) in line


def test_second_of_frames_is_one_second_at_200_hz_ending_at_the_send():
    frames = second_of_frames(["a", "b"], 7, 10_000_000_000, np.random.default_rng(0))
    assert [f.seq for f in frames] == [7, 7]
    assert frames[0].time_ns.shape == (200,)
    assert frames[0].time_ns[-1] == 10_000_000_000 - 5_000_000
    assert np.all(np.diff(frames[0].time_ns) == 5_000_000)
    assert frames[0].acc_m_s2.shape == (200, 3)
    assert not np.array_equal(frames[0].acc_m_s2, frames[1].acc_m_s2)


def test_poll_window_starts_at_the_oldest_unseen_send():
    send = np.full((3, 2), np.nan)
    commit = np.full((3, 2), np.nan)
    poller = CommitPoller(None, {}, send, commit)
    now = T0 + 100.0
    send[0] = [now - 3.0, now - 2.9]
    commit[0] = [now - 2.8, np.nan]
    send[1, 0] = now - 2.0  # second 1 half sent
    assert poller.since(now) == pytest.approx(now - 2.9 - 0.5)
    commit[0, 1] = now - 1.0
    assert poller.since(now) == pytest.approx(now - 2.0 - 0.5)
    commit[1, 0] = now - 1.5
    assert poller.since(now) == pytest.approx(now - 0.5)  # every sent chunk seen
    assert poller.low == 1
    send[1, 1], send[2] = now - 100.0, [now - 1.0, now - 1.0]  # stale: leaves the window
    assert poller.since(now) == pytest.approx(now - 1.5)
    assert poller.low == 2


def test_parse_args_wants_two_buckets():
    assert parse_args(["--phones", "5", "--minutes", "2", "--bucket-min", "1"]).transport == (
        "zenoh"
    )
    with pytest.raises(SystemExit):
        parse_args(["--phones", "5", "--minutes", "1", "--bucket-min", "1"])
