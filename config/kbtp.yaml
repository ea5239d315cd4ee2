# KBTP (Pittsburgh-Butler Regional, PA), runway 08: the site of the TrajAir data and of the
# shipped models. These are also the defaults; the file is here as the model of a site file
# (see example-site.yaml).
reference:
  lat: 40.774548            # runway 08 threshold (TrajAir's frame origin)
  lon: -79.959237
  elevation_m: 380.4        # 1,248 ft
  runway_heading_deg: 71.9001   # toward the runway 26 threshold (40.778630, -79.942803), true
  geoid_height_m: -34.0
