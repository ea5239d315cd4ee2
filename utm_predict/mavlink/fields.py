"""MAVLink field units and the limits of a plausible report, shared by the decoders.

Multiply a field by its unit to get SI: `msg.lat * DEGE7` is degrees.
"""

DEGE7 = 1e-7  # degrees
MM = 1e-3  # m
CM_S = 1e-2  # m/s
CDEG = 1e-2  # degrees

MAX_SPEED_MS = 400.0
MIN_ALTITUDE_M = -1000.0
MAX_ALTITUDE_M = 20000.0
