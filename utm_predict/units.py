"""Units: the factors that turn aviation units into the SI units used inside the daemon.

Multiply a value in the named unit by its factor to get SI: `500 * FOOT` is
152.4 m. MAVLink's own field units (degE7, mm, cm/s, cdeg) belong to
`mavlink/decode`, the only module that reads them.
"""

FOOT = 0.3048  # m, international foot
NAUTICAL_MILE = 1852.0  # m
KNOT = NAUTICAL_MILE / 3600.0  # m/s
