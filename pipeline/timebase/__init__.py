"""Putting a building's phones on one time base (seed Ch. 5 step 2, and step 4b).

- ``correlation``: NaN-aware masked cross-correlation of two records, lags and shifts;
- ``clock_offsets``: each phone's clock offset against the building's time base, in
  stages (``floor_subspace`` and ``observations`` hold two of them);
- ``clocks``: the chain's step 2 over its phones (the offsets, or MDTW's with
  ``sync.method``), and a floor re-anchored on its phones' own clocks where they
  contradict the cross-floor fit;
- ``modal``: each floor's delay from an input-output modal model; ``retime``: step 4b,
  those delays applied to the phones;
- ``grid``: the building's sample grid and every phone's record moved onto it.
"""
