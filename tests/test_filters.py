"""pipeline.filters: the cached Butterworth design is scipy's, and a caller cannot spoil it."""

import numpy as np
import pytest
from scipy import signal

from pipeline.filters import butter_sos


@pytest.mark.parametrize(
    ("order", "cutoff", "btype"),
    [(4, 0.5, "highpass"), (2, 3.0, "lowpass"), (4, (0.1, 1.5), "bandpass")],
)
def test_the_design_is_scipys(order, cutoff, btype):
    sos = butter_sos(order, cutoff, btype=btype, fs=200.0)
    np.testing.assert_array_equal(
        sos, signal.butter(order, cutoff, btype=btype, fs=200.0, output="sos")
    )


def test_a_caller_changing_its_copy_does_not_change_the_next_design():
    a = butter_sos(4, [0.1, 1.5], btype="bandpass", fs=200.0)
    a[0, 0] = 123.0
    b = butter_sos(4, (0.1, 1.5), btype="bandpass", fs=200)
    assert b[0, 0] != 123.0
    np.testing.assert_array_equal(
        b, signal.butter(4, [0.1, 1.5], btype="bandpass", fs=200.0, output="sos")
    )
