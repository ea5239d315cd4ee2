# utm_predict configuration. Every key is listed with its default.
# Override any key on the command line: --set separation.horizontal_m=300

# The site: a runway threshold and that runway's true heading. The daemon's ENU frame starts
# at the threshold, and the model frame is the runway frame there (km, x along the runway).
# A trained model records the site it was trained at and is used only within 5 km of it
# (`utm-predict model-info` shows it); elsewhere every aircraft is predicted by cv.
# Default: KBTP (Butler County, PA) runway 08, where the shipped models were trained.
reference:
  lat: 40.774548          # degrees north
  lon: -79.959237         # degrees east
  elevation_m: 380.4      # threshold elevation above mean sea level (1,248 ft)
  runway_heading_deg: 71.9001   # true bearing along the runway from this threshold (KBTP 08 toward 26)
  # Height of mean sea level above the WGS84 ellipsoid here (the geoid undulation, EGM96), m.
  # Remote ID's geodetic altitude is ellipsoid height: MSL = geodetic - geoid_height_m.
  # About -34 m at KBTP; look yours up for your site (e.g. NGA's EGM96 calculator).
  geoid_height_m: -34.0
  # Reports farther than this from the reference are rejected ("outside_site_area"): not this
  # site's traffic, and a flat local frame that far out distorts distances. A receiver network
  # feed covers a few hundred km.
  area_radius_km: 300.0

# MAVLink input for `run`: any pymavlink connection string
# (udpin:HOST:PORT, udpout:..., tcp:HOST:PORT, /dev/ttyUSB0,57600, file.tlog), or a list of
# them: several links are merged on arrival time. A UAV's system id names it only on its own
# link: on the second and later links of the list it is "sys<id>@<link number>".
# The default listens on the loopback only: a MAVLink router (mavlink-router, MAVProxy) on this
# machine forwards to it. Anyone who can reach a port can send reports to it, so listening on
# every interface (udpin:0.0.0.0:14550) is a choice to make on purpose, behind a firewall; the
# log warns at start when a link does.
connect: "udpin:127.0.0.1:14550"

# What each input link may carry, by its connection string as written in `connect`:
# - sources: the kinds of report it may bring (adsb: ADSB_VEHICLE; own_uav:
#   GLOBAL_POSITION_INT; remote_id: OPEN_DRONE_ID). A report of another kind arriving on it is
#   rejected, counted as "source not allowed on link".
# - signing_key: a MAVLink 2 signing key file (64 hex digits, or a passphrase whose SHA-256 is
#   the key, as MAVProxy's `signing setup` makes it), readable by its owner only (chmod 600).
#   COLLISION output on the link is signed with it.
# - require_signed: true takes only packets signed with that key; the rest are rejected as
#   "unsigned packet", "bad signature" or "signature replayed" (an old timestamp sent again).
#   false (the default) also takes unsigned packets, never a badly signed one. A signature is
#   checked before anything of the packet is used: a refused packet cannot make the real
#   sender's next ones look replayed.
# - max_future_s: a signed packet whose timestamp is more than this many seconds ahead of this
#   machine's clock is rejected as "signature from the future" (default 60).
# A link not listed may carry any source, unsigned. Example: the ADS-B receiver's link, which
# must not speak for UAVs, and the ground station's, signed:
#   links:
#     "udpin:127.0.0.1:14550": {sources: [adsb]}
#     "udpin:127.0.0.1:14551": {sources: [own_uav, remote_id], signing_key: /etc/utm-predict/gcs.key,
#                               require_signed: true}
links: {}

# Messages a second that one input link, and one MAVLink system id on it, may bring; the excess
# is skipped before decoding and counted ("rate cap: link", "rate cap: sender"). Live, each
# packet is judged by its header on the thread that reads its link, before it is queued, so a
# flood costs the flooder; a sender over its own cap does not use up its link's. A replay applies
# them on message time. What arrives faster than a UDP link can be read is dropped by the
# kernel and counted too ("kernel receive buffer overflow"). An ADS-B receiver forwards every
# aircraft under one system id: a busy sky is some 100 aircraft at 2 Hz, plus Remote ID.
rate_caps:
  per_link_per_s: 5000
  per_sender_per_s: 1000
  # New aircraft ids one sender (link, system id) may bring: a receiver coming up hears the whole
  # sky at once (the burst), then new traffic arrives a few aircraft a minute. Ids beyond it are
  # skipped and counted ("rate cap: new ids"), so forged addresses cannot churn the track table.
  new_ids_per_sender_per_s: 10
  new_ids_burst: 500        # a full track table (tracking.max_aircraft) heard at once

# Where alerts go: a JSON-lines file path (appended, flushed per event), or "-" for stdout.
alerts: "alerts.jsonl"

# Trajectory predictor: gmrnet (the TrajAirNet-guided mixture model, trained at KBTP; aircraft
# outside its domain fall back to cv), gmr (plain Gaussian mixture regression) or cv
# (constant velocity).
predictor: gmrnet
# Checkpoint file for gmr/gmrnet; null takes the model shipped with the package.
checkpoint: null
# Samples per aircraft drawn from a stochastic predictor (cv always uses one).
samples: 5
# Seed of the predictor's sampling, so a replay is repeatable to the byte.
seed: 0

# Seconds of message time between prediction cycles.
cycle_s: 1.0
# How far ahead conflicts are searched, seconds (at most 120, the prediction horizon).
lookahead_s: 120

# Loss of separation: horizontal AND vertical distance both under these at one instant.
# `separation` applies to every pair with a manned aircraft (ADS-B traffic without an emitter
# category counts as manned). Defaults: ASTM F3442 small-UAS well clear from manned aircraft,
# 2000 ft / 250 ft.
separation:
  horizontal_m: 609.6
  vertical_m: 76.2
# `separation_uas` applies when neither aircraft is manned (UAV against UAV, or against a
# surface vehicle or obstacle). No standard sets a UAS-to-UAS volume yet; the default,
# 250 ft / 100 ft, is about 4 s at the closing speed of two small UAVs head-on at 20 kt each,
# so the 1 Hz prediction grid cannot step across it, and it lies well outside the small-UAS
# near mid-air collision cylinder (100 ft radius; Weinert et al., "Well-Clear Recommendation
# for Small Unmanned Aircraft Systems Based on Unmitigated Collision Risk", JAT 2018).
separation_uas:
  horizontal_m: 76.2
  vertical_m: 30.5

# Alert levels, checked from the last (most severe) to the first. Each of the S x S pairs of
# the two aircraft's predicted samples has a first second of loss of separation (or none);
# a level is met when the share of sample pairs whose first loss comes within its
# max_time_to_los_s reaches its min_probability. Losses beyond a level's horizon never count
# for it. A pair gets the most severe level it meets (the last one while separation is lost);
# the first level decides when an alert is raised. An alert reports the probability of the
# level it is at, the median first-loss second over the sample pairs that lose separation
# (time_to_los_s) and the earliest. `alert_levels` judges every pair with a manned aircraft
# (the `separation` minima), `alert_levels_uas` every pair judged on `separation_uas`; both
# name the same levels in the same order, so a level means the same for every pair (the
# COLLISION threat level, the scoring by level).
# false_alerts_per_h: the budget of false alerts per hour of recording (hours in which any
# aircraft is reported) that the offline choice of the level's horizon and probability keeps
# within; the daemon does not read it. The choice (benchmarks/operating_curve.py, results in
# benchmarks/results/operating_curve_validation.md): replays of the validation part of the
# TrajAir train splits through a GMR-net trained without it, scored at 1 nmi / 500 ft; for
# each level, among the horizons of its band (advisory 45-90 s, caution 20-30 s, warning
# 8-15 s), the longest median lead over all losses of separation (a missed one as 0 s) within
# the budget, else the fewest false alerts, then the longest lead. No rule of any band kept
# within these budgets there: even an 8 s warning raised 5 false alerts in 23.6 hours of
# traffic (0.21/h), so each level is the fewest-false-alerts rule of its band.
alert_levels:
  - name: advisory
    min_probability: 1.0
    max_time_to_los_s: 45
    false_alerts_per_h: 0.2
  - name: caution
    min_probability: 0.3
    max_time_to_los_s: 20
    false_alerts_per_h: 0.1
  - name: warning
    min_probability: 0.1
    max_time_to_los_s: 12
    false_alerts_per_h: 0.05
# Small UAVs fly at about 10 m/s and turn or stop within seconds, and their volume is small
# (separation_uas, 76.2 m / 30.5 m): two of them head-on at 10 m/s each close at 20 m/s, so
# 30 s is 600 m, several times the volume's radius, 15 s is 300 m and 8 s is 160 m, twice
# it. A minute ahead they would be 1.2 km apart, where a prediction says little about
# aircraft that manoeuvre that quickly, while a multirotor still stops from 10 m/s in a few
# seconds of an 8 s warning. No recorded UAS traffic was there to choose them on: each level
# asks the probability of its manned counterpart, on its own horizon.
alert_levels_uas:
  - name: advisory
    min_probability: 1.0
    max_time_to_los_s: 30
  - name: caution
    min_probability: 0.3
    max_time_to_los_s: 15
  - name: warning
    min_probability: 0.1
    max_time_to_los_s: 8

# An alert clears only after it has stayed below the first level's probability times
# clear_probability_factor (or predicted no loss at all) for clear_after_s seconds.
# An alert is raised only once the pair has met the first level for raise_after_s seconds
# (0: at once), so one cycle's unlucky samples do not raise it; a loss of separation that
# is happening now is raised at once. On the TrajAir train splits 3 s cut the false
# alerts by half or more but detected 5-13% fewer losses of separation, so the default is 0.
hysteresis:
  clear_probability_factor: 0.5
  clear_after_s: 30.0
  raise_after_s: 0.0

# Who is on the ground (utm_predict/airspace.py has every rule). Two aircraft on the ground
# are never a conflict, nor is a manned aircraft on the ground and a manned one below
# max_height_m (a take-off or landing roll past it). A UAV whose own autopilot says it is
# disarmed and not in the air is parked: in conflict with nothing; once armed it is airborne
# where it stands. Any other UAV is on the ground only when its link says so (EXTENDED_SYS_STATE
# landed, Remote ID status ground) or it reports a height above its take-off point under 1.5 m
# without moving; never from these settings.
ground:
  # Manned traffic: slower than max_speed_ms and lower than max_height_m above the reference.
  max_speed_ms: 15.0
  max_height_m: 60.0
  # Rotorcraft and balloons hover: they must also be slower than this to be on the ground.
  rotorcraft_max_speed_ms: 1.0

# One aircraft heard on two sources (a UAV's GLOBAL_POSITION_INT and its own ADS-B Out or
# Remote ID) is one track and never alerts against itself.
identity:
  # Explicit pairs [kept id, id folded into it], e.g. [[sys1, AE2F02], [sys2, "rid:1581F5FKD"]].
  same_aircraft: []
  # Fuse automatically two tracks from different sources, neither declaring a manned class,
  # that have stayed within these distances and speed difference of each other at every cycle
  # since both were tracked, for fuse_after_s. Aircraft that were ever apart are never fused.
  auto_fuse: true
  fuse_horizontal_m: 25.0
  fuse_vertical_m: 50.0     # ADS-B pressure altitude and GNSS altitude differ by tens of metres
  fuse_speed_ms: 3.0
  fuse_after_s: 5.0
  # One id heard from two places (a forger under a real address, two transponders set alike) is
  # two aircraft only when a consistent run of its reports stays apart from the track beyond the
  # reports' own uncertainty for several seconds: the 95 % horizontal error a report declares
  # (Remote ID), else this one by source, plus the time resolution. ADSB_VEHICLE carries no
  # NACp, and multi-receiver network feeds place one aircraft a few hundred metres apart at once.
  default_accuracy_m:
    adsb: 300.0
    own_uav: 10.0
    remote_id: 30.0

tracking:
  # Seconds without a report after which a track is dropped, and no longer predicted. An
  # aircraft gone silent (landed and switched off, or out of coverage) extrapolated for
  # long raises false alerts: 10 s instead of 30 s removed a quarter of them on the
  # TrajAir train splits, and 1-2 of some 940 detections.
  drop_after_s: 10.0
  # Reports implying a faster move than this from the track are rejected as impossible.
  gate_speed_ms: 200.0
  # ADS-B reports whose receiver last heard the aircraft (tslc) longer ago than this are
  # rejected as stale; younger ones are placed at the time the aircraft was heard.
  max_report_age_s: 5.0
  # Reports lower than this height above the reference are rejected as implausible (a
  # receiver's 0 m MSL for "unknown", a GNSS without a fix). Pressure altitude reads up to
  # about 220 m low on the highest-pressure days (1040 hPa), hence the margin.
  min_height_m: -300.0
  # Aircraft tracked at once. Beyond it a new aircraft takes the place of a track that is new,
  # unconfirmed, stationary or on the ground, whatever its distance ("track table full:
  # lower-priority track dropped"); it never takes a confirmed airborne one's, and is then
  # rejected ("track table full"; each counted and logged once). With every aircraft in one
  # terminal area, a GMR-net cycle of 500 takes about the 1 s period on two cores
  # (benchmarks/results/scale_dense.txt).
  max_aircraft: 500
  # Kalman filter noise (constant-velocity model, 1 sigma), tuned on TrajAir tracks with
  # benchmarks/tune_tracking.py: these maximise the likelihood of the 1 s innovations on the
  # raw tracks (NIS 1.9 of 2 horizontally, 0.8 of 1 vertically), and the process noise is
  # also the one that minimises the error with known noise added to smoothed tracks.
  # A feed noisier than ADS-B from GPS (older encoders, 100 ft altitude steps) wants larger
  # measurement noise; keep the process noise, which describes how the aircraft move.
  measurement_noise_horizontal_m: 6.0
  measurement_noise_vertical_m: 5.0
  process_noise_horizontal_ms2: 3.0
  process_noise_vertical_ms2: 0.75

# Fixed wind used when the link carries no WIND message: direction it blows from
# (degrees true) and speed. Default calm.
wind:
  from_deg: 0.0
  speed_ms: 0.0

# Logging level: DEBUG, INFO, WARNING, ERROR.
log_level: INFO

# Alerts also sent as MAVLink COLLISION messages, for ground stations and autopilots:
# for each aircraft of the pair, one message naming the other as the threat (src ADSB
# with its ICAO address, or MAVLINK_GPS_GLOBAL_INT with its system id), threat level LOW
# for the lower alert levels, HIGH for the most severe, NONE once when the alert clears.
collision_output:
  enabled: false
  # A pymavlink connection string to send on (e.g. udpout:127.0.0.1:14551), or null to
  # send back on the input link of `run` (a replay has none, so it then sends nothing).
  connect: null

# Prometheus text metrics over HTTP for `run` (GET /metrics): messages, rejects, tracks,
# alerts, cycle times. `run --metrics-port PORT` sets the port.
metrics:
  port: null              # null: no endpoint
  bind: "127.0.0.1"       # address to listen on; 0.0.0.0 exposes it to the network

# The live traffic page (`run` / `replay --realtime` with --web-port): the aircraft, their
# predicted samples and the alerts, updated every cycle at http://BIND:PORT/ (with /metrics
# beside it). The page needs nothing from the internet.
web:
  port: null              # null: no page
  bind: "127.0.0.1"       # address to listen on; 0.0.0.0 exposes it to the network

# Reuse of an aircraft's last prediction by a learned model. An aircraft is predicted afresh
# once every `repredict_every` cycles (the cycle is chosen from its id, so every instance
# decides alike), and at once when its class changes or it strays from its reused samples'
# mean by more than `stray_sigmas` times the Kalman measurement noise (tracking). In between
# its samples are the last ones shifted by the seconds elapsed. An aircraft predicted afresh
# still attends to every aircraft of its scene (those within 12 km), to the others through the
# features their standing predictions were made with. Constant-velocity aircraft are predicted
# every cycle. 1: no reuse. benchmarks/results/reprediction.md says how the values were chosen
# on validation data.
prediction:
  repredict_every: 4
  stray_sigmas: 3.0
  # A learned model's aircraft are split across this many threads (one core each; torch's own
  # intra-op threads stay at one). 0: every core the process may run on.
  threads: 0

# More than one machine (`gateway`, `worker`, `alerts`; `run` and `replay` ignore it).
cluster:
  # Sets each cell's halo: 2 x 70 m/s x lookahead 120 s + the 610 m minimum = 17.4 km. Airspace
  # with UAS only can use 10 m/s (3.0 km), so that a report belongs to fewer cells.
  max_speed_ms: 70
  resolution: 4             # H3 hexagons about 50 km across
  lease_s: 5                # a dead worker's cells are taken over within this and one scan
  rebuild_s: 60             # a taken-over cell's tracks are rebuilt from the last minute of input
  stream_age_s: 600
