"""The seed's own methods and the conventional yardstick, kept runnable beside the chain.

Not on the chain's default path: the benches (bench/sync.py, bench/assess.py) and the
tests compare the production steps against them.

- ``dtw`` (with its numba ``dtw_kernels``): DTW, DDTW, ADTW and MDTW (seed §5.2.2);
- ``xcorr``: cross-correlation alignment with duration scaling (seed Fig. 5-2);
- ``mdtw_offsets``: MDTW as a building's clock-offset estimator (seed Ch. 5 step 2),
  a drop-in for :func:`pipeline.timebase.clock_offsets.estimate_clock_offsets`;
- ``baseline``: what a strong-motion analyst would do with the phones.
"""
