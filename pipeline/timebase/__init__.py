"""Putting every phone on one building-wide time base (step 2 and its refinements).

- ``correlation``: NaN-aware masked cross-correlation of two records, lags and shifts;
- ``clock_offsets``: each phone's clock offset against the building's time base, in
  stages (``floor_subspace`` and ``observations`` hold two of them);
- ``modal``: each floor's time base from an input-output modal model (step 4b).

From the chain, to come: ``grid`` (phones onto the building's sample grid),
``reanchor`` (a floor's own clocks over a cross-floor lag they contradict) and
``retime`` (the modal retiming applied to the phones).
"""
