# An airfield of your own: copy this file, set the four reference values for your runway, and
# pass it to every command that runs or trains there:
#
#   utm-predict run    --config my-site.yaml --record recordings/          # monitor and record
#   utm-predict train  --predictor gmrnet --tlogs recordings/ --config my-site.yaml \
#                      --init-from utm_predict/models/gmrnet.pt --out my-site-gmrnet.pt
#   utm-predict run    --config my-site.yaml --set checkpoint=my-site-gmrnet.pt
#
# Only the keys set here change; every other setting keeps its default (config/default.yaml).
# The values below are an example, not a real airfield.

# The site: the threshold the model frame starts at, and the runway's true heading from it.
# Take them from your aerodrome's published data (AIP or the FAA's airport data): threshold
# latitude and longitude, threshold elevation, and the runway's true (not magnetic) bearing.
reference:
  lat: 52.123456            # threshold latitude, degrees north
  lon: 5.234567             # threshold longitude, degrees east
  elevation_m: 12.0         # threshold elevation above mean sea level, metres
  runway_heading_deg: 84.3  # true bearing along the runway from this threshold
  # Mean sea level above the WGS84 ellipsoid here (EGM96 geoid undulation), for Remote ID's
  # geodetic altitudes; look it up for your site.
  geoid_height_m: 43.0

# Your receiver(s): an ADS-B receiver or a ground station forwarding MAVLink.
connect: "udpin:127.0.0.1:14550"

# The model trained here. Until there is one, leave this null: the shipped models know only
# KBTP, so at this site every aircraft is predicted by constant velocity (cv), and the log says so.
checkpoint: null

# Wind when no WIND message arrives (it is also what `train --tlogs` records for the traffic).
wind:
  from_deg: 0.0
  speed_ms: 0.0
