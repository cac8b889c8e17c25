"""The restoration-error bench's pure parts: how its table's numbers are computed."""

from __future__ import annotations

import numpy as np
import pytest

from bench.assess import RECORDS as ASSESS_RECORDS
from bench.restore_error import RECORDS, YELLOW_LIMIT, main, past_yellow, summary


def test_summary_is_the_relative_error_against_the_truth():
    rows = [{"true_idr": 0.01, "restored_idr": x} for x in (0.008, 0.009, 0.010, 0.012)]
    s = summary(rows, "restored_idr")
    e = np.array([-0.2, -0.1, 0.0, 0.2])
    assert s["n"] == 4
    np.testing.assert_allclose(s["median"], -0.05)
    np.testing.assert_allclose(s["rms"], np.sqrt(np.mean(e**2)))
    np.testing.assert_allclose([s["q05"], s["q95"]], np.quantile(e, [0.05, 0.95]))
    assert summary([], "restored_idr") == {"n": 0}


def test_its_records_are_the_components_bench_assess_does_not_use():
    """Nothing here was seen when the band's model error was set on bench/assess.py."""
    assert len(RECORDS) == len(ASSESS_RECORDS)
    assert not set(RECORDS) & set(ASSESS_RECORDS)
    recordings = {r.rsplit("_", 1)[0] for r in ASSESS_RECORDS}  # RSN and event
    assert {r.rsplit("_", 1)[0] for r in RECORDS} == recordings  # the other component of each


def test_a_missing_record_is_named(tmp_path):
    with pytest.raises(SystemExit, match=r"RSN1111_KOBE_NIS090\.txt not found"):
        main(["--ground-motions", str(tmp_path), "--out-dir", str(tmp_path)])


def test_the_split_is_by_the_runs_largest_restored_drift():
    """The chain can only see its own estimate: a run counts as past the yellow limit when
    any of its restored story drifts reaches it, and then all its stories do."""

    def run(record, drifts):
        return [{"building": "b4", "record": record, "tag": "red", "story": k + 1,
                 "restored_idr": d} for k, d in enumerate(drifts)]  # fmt: skip

    past, under = past_yellow(run("a", [0.002, YELLOW_LIMIT]) + run("b", [0.9 * YELLOW_LIMIT]))
    assert [(r["record"], r["story"]) for r in past] == [("a", 1), ("a", 2)]
    assert [(r["record"], r["story"]) for r in under] == [("b", 1)]
