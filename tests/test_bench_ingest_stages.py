"""bench/ingest_stages.py: a tiny run stores every chunk of every pass and reports each stage."""

from __future__ import annotations

import json

import pytest

from bench import ingest_stages


def test_a_tiny_run_reports_every_stage_and_stores_each_pass(tmp_path, capsys):
    ingest_stages.main(
        ["--phones", "4", "--seconds", "3", "--repeat", "2", "--store-passes", "2",
         "--out-dir", str(tmp_path)]
    )  # fmt: skip
    run = json.loads((tmp_path / "ingest_stages.json").read_text())["sqlite"]
    assert set(run["us_per_chunk"]) == set(ingest_stages.STAGES)
    assert all(v > 0 for v in run["us_per_chunk"].values())
    assert (run["phones"], run["seconds"], run["store_passes"]) == (4, 3, 2)
    assert "| sqlite | 4 x 3 |" in (tmp_path / "ingest_stages.md").read_text()
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("ingest_stages decode_frame=")


def test_a_pass_that_stores_fewer_chunks_than_sent_is_an_error(monkeypatch):
    # the bench checks its own bookkeeping: a store that keeps nothing must not pass as fast
    from service.transport import Ingestor

    monkeypatch.setattr(Ingestor, "store_checked", lambda self, batch: batch.outcomes)
    args = ingest_stages.parse_args(["--phones", "2", "--seconds", "1", "--repeat", "1"])
    with pytest.raises(RuntimeError, match="expected 6 chunks stored"):
        ingest_stages.run(args)
