"""Putting a building's phones on one time base (seed Ch. 5 step 2, and step 4b).

- :mod:`.clocks`: each phone's clock offset (step 2) and the re-anchoring of a floor on
  its phones' own clocks;
- :mod:`.retime`: step 4b, each floor moved onto the ground floor's time base through an
  input-output modal model of the building;
- :mod:`.grid`: the building's grid and every phone's record moved onto it.
"""
