"""Physical constants and unit conversions used at the edges of quaketag.

Everything inside the code is SI (m, s, m/s^2, kg, N). Values in other units
(g, cm, mg, ns) are converted once, where they enter or leave, with these
named factors; no stray 9.81 anywhere else.
"""

STANDARD_GRAVITY_M_S2 = 9.80665
"""Standard acceleration of gravity (CGPM 1901), m/s^2."""

G_TO_M_S2 = STANDARD_GRAVITY_M_S2
"""One g expressed in m/s^2 (PEER records are stored in g)."""

MILLI_G_TO_M_S2 = STANDARD_GRAVITY_M_S2 / 1000.0
"""One milli-g in m/s^2 (phone noise levels, seed Table 4-1)."""

CM_TO_M = 0.01
"""Centimetres to metres (PEER .VT2/.DT2 files are in cm/s and cm)."""

MM_TO_M = 0.001
"""Millimetres to metres."""

NS_PER_S = 1_000_000_000
"""Nanoseconds per second (wire timestamps are int64 ns)."""
