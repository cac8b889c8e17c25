"""bench.snapshot: the comparison that says a change moved no number."""

import numpy as np

from bench.snapshot import differences


def test_only_what_moves_beyond_the_tolerance_is_listed():
    a = {"stories": [{"peak_idr": 0.01}], "records": {"acc": np.array([1.0, np.nan])}, "tag": "red"}
    same = {"stories": [{"peak_idr": 0.01 + 1e-12}], "records": {"acc": np.array([1.0, np.nan])},
            "tag": "red"}  # fmt: skip
    assert differences(a, same) == []
    moved = {"stories": [{"peak_idr": 0.0101}], "records": {"acc": np.array([1.0, 2.0])},
             "tag": "yellow", "extra": 1}  # fmt: skip
    paths = [p for p, _ in differences(a, moved)]
    assert paths == ["/extra", "/records/acc", "/stories[0]/peak_idr", "/tag"]
    assert differences([1, 2], [1]) == [("", "length 2 vs 1")]
