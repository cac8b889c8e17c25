"""bench/ingest.py: its last line, its phones, and one tiny run against a real ``quaketag serve``.

The tiny run (3 phones x 2 chunks over zenoh, SQLite) starts the service as a
subprocess like the full bench does; it checks the bookkeeping (every chunk
sent is counted in the store, the last line's format, the merged results
files), never a speed.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import pytest

from bench import ingest

LAST_LINE_RE = re.compile(
    r"^ingest transport=(zenoh|http) phones=(\d+) chunks=(\d+) stored=(\d+) lost=(-?\d+) "
    r"chunks_per_s=(\d+\.\d) raw_chunks_per_s=(\d+\.\d) ratio=(\d+\.\d{3})$"
)


def test_the_last_line_has_the_issue_format_and_its_arithmetic():
    line = ingest.last_line("http", 7, 70, 68, 1234.56, 4938.24)
    assert line == (
        "ingest transport=http phones=7 chunks=70 stored=68 lost=2 "
        "chunks_per_s=1234.6 raw_chunks_per_s=4938.2 ratio=0.250"
    )
    assert LAST_LINE_RE.match(line)
    # no baseline measured: the ratio is 0, not a division error
    assert ingest.last_line("zenoh", 1, 1, 1, 5.0, 0.0).endswith("ratio=0.000")


def test_phones_fill_buildings_in_order_and_spread_over_the_floors():
    phones = ingest.phones_of(23, 10)
    assert len({p.device_id for p in phones}) == 23
    assert [p.building_id for p in phones].count("bi0000") == 10
    assert {p.building_id for p in phones} == {"bi0000", "bi0001", "bi0002"}
    assert {p.floor for p in phones[:10]} == set(range(ingest.FLOORS))
    doc = ingest.device_doc(phones[0])
    assert doc["building_id"] == "bi0000" and doc["nominal_rate_hz"] == ingest.FS_HZ


def test_chunks_are_one_second_at_200_hz_and_continue_from_chunk_to_chunk():
    frames = ingest.chunks_of(0, "bi0000-p000", 3, 1_800_000_000 * 10**9)
    assert [f.seq for f in frames] == [0, 1, 2]
    assert all(f.n == 200 for f in frames)
    assert frames[1].t_first_ns - frames[0].t_last_ns == ingest.STEP_NS


def test_a_tiny_zenoh_run_stores_every_chunk_and_ends_with_the_last_line(tmp_path, capsys):
    ingest.main(
        ["--phones", "3", "--seconds", "2", "--transport", "zenoh", "--out-dir", str(tmp_path)]
    )
    last = capsys.readouterr().out.strip().splitlines()[-1]
    match = LAST_LINE_RE.match(last)
    assert match, last
    transport, phones, chunks, stored, lost = match.groups()[:5]
    assert (transport, phones, chunks, stored, lost) == ("zenoh", "3", "6", "6", "0")
    runs = json.loads((tmp_path / "ingest.json").read_text())
    run = runs["zenoh-sqlite-3x2"]
    assert run["last_line"] == last
    assert run["rss_kib_steps"][0]["phones_sent"] == 0
    assert run["rss_kib_end"]["VmHWM"] >= run["rss_kib_end"]["VmRSS"] > 0
    assert "| zenoh-sqlite-3x2 | 3 x 2 | 6 | 6 | 0 |" in (tmp_path / "ingest.md").read_text()
    # the end-to-end rate runs to the serve going idle, so it never beats the stored rate
    assert 0 < run["end_to_end_chunks_per_s"] <= run["chunks_per_s"]
    assert run["serve_cpu_s_to_idle"] >= run["serve_cpu_s_to_commit"] >= 0
    assert run["serve_cpu_us_per_chunk"] == pytest.approx(
        1e6 * run["serve_cpu_s_to_idle"] / run["stored"], abs=0.1
    )


def test_cpu_seconds_grow_with_work_and_idle_is_found_after_it():
    pid = os.getpid()
    before, own = ingest.cpu_s(pid), time.process_time()
    while time.process_time() - own < 0.3:  # 0.3 s of CPU, however loaded the machine
        pass
    # /proc counts in clock ticks (10 ms): the same 0.3 s, within a few ticks
    assert ingest.cpu_s(pid) - before == pytest.approx(time.process_time() - own, abs=0.05)
    # a process that only sleeps is idle at once: the window starts where polling began
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.5)  # past the interpreter's start-up
        t0 = time.time()
        assert ingest.wait_idle([sleeper.pid]) - t0 < 1.0
    finally:
        sleeper.kill()
        sleeper.wait()


def test_the_scale_out_topology_runs_an_api_and_a_worker_on_one_store(tmp_path, capsys):
    ingest.main(
        [
            "--phones", "3", "--seconds", "2", "--transport", "zenoh",
            "--serve", "api+worker", "--out-dir", str(tmp_path),
        ]
    )  # fmt: skip
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert LAST_LINE_RE.match(last).groups()[2:5] == ("6", "6", "0"), last
    run = json.loads((tmp_path / "ingest.json").read_text())["zenoh-sqlite-3x2-api+worker"]
    # the api and the worker, each measured; together the run's serve CPU
    assert len(run["serve_cpu_s_by_process"]) == 2
    assert sum(run["serve_cpu_s_by_process"]) == pytest.approx(run["serve_cpu_s_to_idle"], abs=0.02)
    assert " & python -m cli worker --database-url sqlite:///" in run["serve_command"]


def test_repeated_runs_keep_the_median_ratio_and_any_loss_fails_the_target():
    def doc(rate, raw, lost=0):
        return {
            "transport": "zenoh",
            "chunks_per_s": rate,
            "raw_chunks_per_s": raw,
            "ratio": rate / raw,
            "lost": lost,
        }

    runs = [doc(12_000, 100_000), doc(30_000, 100_000), doc(26_000, 100_000, lost=3)]
    chosen = ingest.median_run(runs)
    assert chosen["chunks_per_s"] == 26_000  # ratios 0.12, 0.30, 0.26: the middle one
    assert [r["ratio"] for r in chosen["repeats"]] == [0.12, 0.30, 0.26]  # in the order run
    assert ingest.spread_text(chosen) == " (0.12-0.30 over 3 runs)"
    assert ingest.verdict(chosen).startswith("missed")  # its own run lost 3
    chosen = ingest.median_run([doc(26_000, 100_000), doc(27_000, 100_000, lost=1)])
    assert chosen["chunks_per_s"] == 26_000 and chosen["lost"] == 0  # the lower middle
    assert ingest.verdict(chosen).startswith("missed")  # the other run lost one
    assert ingest.verdict(ingest.median_run([doc(26_000, 100_000)])).startswith("met")
    assert ingest.spread_text(ingest.median_run([doc(26_000, 100_000)])) == ""
