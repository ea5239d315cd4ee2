"""Kalman track per aircraft, the track table and its 1 Hz history.

Each aircraft has a Kalman filter over the state [e, n, u, ve, vn, vu] (m,
m/s, daemon ENU frame) with a constant-velocity model and discrete white-noise
acceleration process noise, horizontal and vertical apart. It measures
position, and velocity too when a report carries one. Every axis is
independent of the others (diagonal start, per-axis noise and measurements),
so the filter is three two-state filters in plain arithmetic (`KalmanState`):
a report costs microseconds.

Each track also keeps its filtered state on every whole second of message
time it has passed (the filter's prediction to that second, or its posterior
when a report falls on it), in a small ring buffer. A snapshot reads the last
11 of those seconds for all tracks at once: the past that a predictor needs.

One aircraft, one track (`airspace` rule 5): ids the config maps to another
are folded into it, and two tracks that have been together since they began
are fused into the one from the better source. A fused track takes its other
source's reports only while its own source is silent.

One identity, judged by position before time. Each report under an id is
compared with where its track expects it, in the combined uncertainty of the
track, of the report (the 95 % accuracy it declares, else its source's
default, `identity.default_accuracy_m`) and of its time (`TIME_RESOLUTION_S`,
along the velocity). Reports at the same instant are compared like any other:
only an identical one is a duplicate. A report that fits the track updates
it. One that does not is kept as evidence in a run of such reports that agree
with each other; within its source's uncertainty it still updates the track,
weighed by that uncertainty (multi-receiver ADS-B jitters by hundreds of
metres, independently at each report, and never forms a run). When a run has
gone on for SPLIT_AFTER_S while the track's own reports went on too, and its
mean lies beyond the reports' uncertainty (which shrinks as the run grows),
the id is two aircraft: a suspect twin `<id>~2` starts from the run, each
later report goes to the one it fits, both are checked for conflicts against
everyone else and never against each other (`airspace.twin_pairs`), so a
forged stream at the same instants, first or second, cannot hide the real
aircraft. Each split is one identity-conflict episode, logged and counted
(`identity_conflicts`), until one of the two is dropped. A track whose own
reports stopped while a run went on restarts where the run is.

The filter weighs fitting reports by the scatter they show: its tuned
measurement noise, or the measured scatter of a jittering feed once that is
well above it.

A full table keeps its tracks in `airspace` rule 6's order, whatever their
distance: a new id never takes a confirmed airborne track's place.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from utm_predict import airspace
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.config import Identity, Tracking
from utm_predict.core import AircraftClass, AircraftId, Observation
from utm_predict.rejects import Rejects

log = logging.getLogger("utm_predict.tracking")

HISTORY_STEPS = 11  # now-10 … now at 1 Hz
RING_SECONDS = 16  # whole seconds kept per track: the 11 of a snapshot plus room for a late snapshot time
MAX_GAP_S = 2.0  # a history with a longer silence between updates is not a real 1 Hz history
# A run of reports under a track's id that agree with each other, this long while none fitted
# the track itself, restarts the track where they are: one bad fix cannot lock a track out.
REINIT_AFTER_S = 5.0
# Velocity report noise (1 sigma). ADS-B NACv 2 bounds horizontal velocity error
# at 3 m/s (95 %); the vertical rate is often barometric and noisier for its size.
VELOCITY_NOISE_HORIZONTAL_MS = 1.5
VELOCITY_NOISE_VERTICAL_MS = 1.0
# Velocity uncertainty (1 sigma) of a track started from a position alone:
# anything from parked to a fast approach.
INITIAL_VELOCITY_SIGMA_MS = (60.0, 60.0, 10.0)
# Two tracks first seen together count as "together since both were tracked" when the
# younger began at most this long before the cycle that first compares them.
PAIR_START_GRACE_S = 2.0
# Positions closer in time than this (two receivers) are too close to difference into a velocity.
MIN_VELOCITY_BASE_S = 0.5
# A report is elsewhere than expected when its squared distance, in the combined uncertainty,
# is beyond this: chi-square with 3 degrees of freedom at 99.9 %.
GATE_CHI2 = 16.27
# The 95 % radius of a circular two-dimensional normal error, in standard deviations.
R95_SIGMAS = 2.448
# How finely a report's time is known, by source: ADSB_VEHICLE's time since last contact
# (tslc) is in whole seconds; our own link and Remote ID are stamped to about 0.1 s.
TIME_RESOLUTION_S = {"adsb": 1.0, "own_uav": 0.1, "remote_id": 0.1}
# Any report's altitude may be a step of ADS-B's coarsest encoding (Gillham, 100 ft) off: real
# tracks step by one or two at a time.
ALTITUDE_STEP_M = 30.48
# A run of reports that do not fit the track, consistent with each other, at least this long
# and this many, is a second aircraft under the same id when it also lies beyond their uncertainty.
SPLIT_AFTER_S = 5.0
SPLIT_MIN_REPORTS = 6
# The report scatter a track measures: the weight of each report in its running mean (once it has
# had as many), and the factor over the tuned measurement variance beyond which the filter weighs
# reports by it.
SCATTER_WEIGHT = 0.1
SCATTER_ADAPT_FACTOR = 4.0

_NO_SECOND = np.iinfo(np.int64).min  # ring slot never written


@dataclass(frozen=True)
class TrackSnapshot:
    """All tracks at one message time.

    positions:  (A, 11, 3) m ENU, filtered, at now-10, now-9, …, now.
    velocities: (A, 3) m/s ENU at now.
    complete:   (A,) bool, True when the 11 points are a real 1 Hz history: the
                track was updated throughout, never silent for more than 2 s.
                Otherwise the seconds before the track began are filled by
                back-extrapolating its earliest point with the current velocity.
    classes:    A aircraft classes.
    airspace:   who is on the ground, who is manned (`airspace.AirspaceRules.state`).
    pending:    (P, 2) int index pairs (i < j) that never alert against each other: tracks
                that may be one aircraft and are not fused yet, and an id with its suspect twin.
    """

    time: float
    ids: list[AircraftId]  # sorted
    positions: np.ndarray
    velocities: np.ndarray
    complete: np.ndarray
    classes: list[AircraftClass]
    airspace: AirspaceState
    pending: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


class KalmanState:
    """A track's filter: state x (6,) and, per axis (east, north, up), the position variance pp,
    position-velocity covariance pv and velocity variance vv of the block-diagonal covariance."""

    __slots__ = ("x", "pp", "pv", "vv", "_innovation", "_innovation_var")

    def __init__(self, x: np.ndarray, pp: list[float], pv: list[float], vv: list[float]) -> None:
        self.x = x
        self.pp, self.pv, self.vv = pp, pv, vv
        # Of the last update, per axis: position (and velocity) innovation, and its (a, b, d) covariance;
        # zero before the first.
        self._innovation: list[float] = [0.0, 0.0, 0.0]
        self._innovation_var: list[tuple[float, ...]] = [(0.0,), (0.0,), (0.0,)]

    @property
    def P(self) -> np.ndarray:
        """(6, 6) state covariance."""
        P = np.diag(np.concatenate([self.pp, self.vv]))
        P[range(3), range(3, 6)] = P[range(3, 6), range(3)] = self.pv
        return P

    @property
    def y(self) -> np.ndarray:
        """Innovation of the last update: position, then velocity when it was measured."""
        return np.array(self._innovation)

    @property
    def S(self) -> np.ndarray:
        """Covariance of the last update's innovation (benchmarks/tune_tracking.py reads it)."""
        if len(self._innovation_var[0]) == 1:
            return np.diag([a for (a,) in self._innovation_var])
        S = np.zeros((6, 6))
        for axis, (a, b, d) in enumerate(self._innovation_var):
            S[axis, axis], S[axis, axis + 3], S[axis + 3, axis], S[axis + 3, axis + 3] = a, b, b, d
        return S


class Run:
    """Reports under a track's id that do not fit the track and agree with each other."""

    __slots__ = ("first_time", "first_position", "time", "position", "velocity", "reports", "offset_sum", "followed")

    def __init__(self, time: float, position: np.ndarray, velocity: np.ndarray | None, offset: list[float]) -> None:
        self.first_time, self.first_position = time, position
        self.time, self.position = time, position
        self.velocity = velocity  # the last one reported
        self.reports = 1
        self.offset_sum = offset  # of each report from the track's expectation: a second aircraft keeps one
        self.followed = False  # the track follows it: nothing else under the id competes

    @property
    def span_s(self) -> float:
        return self.time - self.first_time


class Track:
    """One aircraft's filter, its 1 Hz ring of states, its identity evidence and its standing."""

    __slots__ = ("aircraft_id", "source", "aircraft_class", "callsign", "reported_on_ground",
                 "height_above_takeoff_m", "parked", "armed", "kf", "velocity_known", "time", "own_time",
                 "first_time", "continuous_since", "ring", "ring_second", "fit_time", "last_report_time", "last_report",
                 "last_misses", "scatter", "scatter_samples", "noise_h", "noise_peak", "reports", "on_ground",
                 "speed", "run")

    def __init__(self, aircraft_id: AircraftId, obs: Observation, kf: KalmanState, noise_h: float) -> None:
        self.aircraft_id = aircraft_id
        self.source = obs.source
        self.aircraft_class = obs.aircraft_class
        self.callsign = obs.callsign
        self.reported_on_ground = obs.reported_on_ground
        self.height_above_takeoff_m = obs.height_above_takeoff_m
        self.parked, self.armed = obs.parked, obs.armed
        self.kf = kf
        self.velocity_known = obs.velocity is not None
        self.time = obs.time  # of the last update
        self.own_time = obs.time  # of the last update under the track's own id (not a fused one)
        self.first_time = obs.time
        self.continuous_since = obs.time  # start of the history without a gap over MAX_GAP_S
        self.ring = np.zeros((RING_SECONDS, 6))
        self.ring_second = np.full(RING_SECONDS, _NO_SECOND, dtype=np.int64)
        self.fit_time = obs.time  # of the last report that fitted the track
        self.last_report_time, self.last_report = obs.time, obs.position  # an identical one is a duplicate
        self.last_misses: tuple[tuple[float, float], ...] = ()  # horizontal, of the last two whose scatter counted
        self.scatter = noise_h  # running mean of the reports' horizontal variance beyond the track's own
        self.scatter_samples = 0
        self.noise_h = noise_h  # horizontal measurement variance the filter weighs fitting reports by
        self.noise_peak = noise_h  # its highest since it last was the tuned one
        self.reports = 1  # taken into the track
        # From the last cycle (airspace rule 2): None until the track has been through one.
        self.on_ground: bool | None = None
        self.speed = math.nan
        self.run: Run | None = None
        self.record_posterior()

    @property
    def position(self) -> np.ndarray:
        return self.kf.x[:3]

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[3:]

    def repeats(self, time: float, position: np.ndarray) -> bool:
        """Whether a report is one already taken (same instant, same place)."""
        run = self.run
        return ((time == self.last_report_time and np.array_equal(position, self.last_report))
                or (run is not None and time == run.time and np.array_equal(position, run.position)))

    def record_prediction(self, until: float) -> None:
        """The prior state at each whole second after the last update and before `until`."""
        last = math.ceil(until) - 1
        # Usually one second; older ones than the ring holds would be overwritten anyway.
        seconds = range(max(math.floor(self.time) + 1, last - RING_SECONDS + 1), last + 1)
        if seconds:
            x = self.kf.x.tolist()
            for second in seconds:
                slot = second % RING_SECONDS
                ahead = second - self.time
                self.ring[slot] = [x[0] + ahead * x[3], x[1] + ahead * x[4], x[2] + ahead * x[5], *x[3:]]
                self.ring_second[slot] = second

    def record_posterior(self) -> None:
        if self.time == math.floor(self.time):
            slot = int(self.time) % RING_SECONDS
            self.ring[slot] = self.kf.x
            self.ring_second[slot] = int(self.time)


def _distance2(mx: float, my: float, mz: float, vx: float, vy: float, vz: float, var_h: float, var_v: float,
               time_var: float) -> float:
    """Squared distance of a miss (mx, my, mz) in an uncertainty of var_h per horizontal axis and var_v
    vertically, plus an error in time of variance time_var along the velocity (vx, vy, vz)."""
    along = time_var * (vx * vx + vy * vy)
    dot = mx * vx + my * vy
    # (var_h I + time_var v v^T)^-1 by Sherman-Morrison: no matrix for a scalar test.
    horizontal = (mx * mx + my * my - time_var * dot * dot / (var_h + along)) / var_h
    return horizontal + mz * mz / (var_v + time_var * vz * vz)


def configured_alias(identity: Identity) -> dict[AircraftId, AircraftId]:
    """`identity.same_aircraft` as folded id → the id it is folded into. Raises ValueError for text
    that names no aircraft."""
    try:
        return {AircraftId.from_text(folded): AircraftId.from_text(kept) for kept, folded in identity.same_aircraft}
    except ValueError as exc:
        raise ValueError(f"identity.same_aircraft: {exc}") from None


class TrackTable:
    """Tracks by aircraft id, fed one observation at a time."""

    def __init__(self, tracking: Tracking, identity: Identity, rules: AirspaceRules, rejects: Rejects) -> None:
        self.tracking = tracking
        self.identity = identity
        self.rules = rules
        self.rejects = rejects
        self._tracks: dict[AircraftId, Track] = {}
        self._configured_alias = configured_alias(identity)
        self._alias = dict(self._configured_alias)  # id → the track it is folded into
        self._together_since: dict[tuple[AircraftId, AircraftId], float] = {}  # pairs together since both began
        self._apart: set[tuple[AircraftId, AircraftId]] = set()  # pairs that were ever apart: two aircraft
        self.fusions = 0
        # One identity heard from two places at once: id → its suspect twin's id.
        self._twins: dict[AircraftId, AircraftId] = {}
        # (time, id, twin, metres apart), to drain
        self.identity_conflicts: list[tuple[float, AircraftId, AircraftId, float]] = []
        self.identity_conflicts_total = 0
        self.superseded = Counter()  # fused reports not used (the track's own source was live), by id
        # Rule 6's order of the tracks, lowest first, built when the table is full; ranks only rise
        # between cycles (more reports, later ones), so a stale entry is re-ranked when it comes up.
        self._keep: list[tuple[tuple, int, Track]] | None = None
        self._keep_seq = itertools.count()
        sh, sv = tracking.measurement_noise_horizontal_m, tracking.measurement_noise_vertical_m
        self._sh2, self._sv2 = sh * sh, sv * sv
        self._sv_source2 = self._sv2 + ALTITUDE_STEP_M**2
        self._default_h2 = {source: max(self._sh2, (metres / R95_SIGMAS) ** 2)
                            for source, metres in identity.default_accuracy_m.items()}
        self._fallback_h2 = max(self._default_h2.values())  # a source without a default of its own
        self._velocity_r = (VELOCITY_NOISE_HORIZONTAL_MS**2,) * 2 + (VELOCITY_NOISE_VERTICAL_MS**2,)
        # Process noise per axis: Q(dt) = σa² [[dt⁴/4, dt³/2], [dt³/2, dt²]].
        self._acc_var = (tracking.process_noise_horizontal_ms2**2,) * 2 + (tracking.process_noise_vertical_ms2**2,)

    def __len__(self) -> int:
        return len(self._tracks)

    def __iter__(self) -> Iterator[Track]:
        return iter(self._tracks.values())

    def __contains__(self, aircraft_id: AircraftId) -> bool:
        return aircraft_id in self._tracks

    def track(self, aircraft_id: AircraftId) -> Track | None:
        return self._tracks.get(aircraft_id)

    def track_id(self, aircraft_id: AircraftId) -> AircraftId:
        """The id of the track that reports under `aircraft_id` go to."""
        return self._alias.get(aircraft_id, aircraft_id)

    def reset(self) -> None:
        """Forget every track (a new recording starts); the configured id mapping stays."""
        self._tracks.clear()
        self._twins.clear()
        self._alias = dict(self._configured_alias)
        self._together_since.clear()
        self._apart.clear()
        self._keep = None

    def update(self, obs: Observation) -> bool:
        """Fold one report into its aircraft's track; False when it was rejected (and counted) or superseded."""
        position = np.asarray(obs.position, dtype=float)
        velocity = None if obs.velocity is None else np.asarray(obs.velocity, dtype=float)
        # A squared norm is finite only when every component is (and not absurdly large).
        if position.shape != (3,) or not math.isfinite(position @ position) or not math.isfinite(obs.time):
            self.rejects.add("non-finite or malformed report", str(obs.aircraft_id))
            return False
        if velocity is not None and (velocity.shape != (3,) or not math.isfinite(velocity @ velocity)):
            velocity = None  # the position is still good
        track_id = self.track_id(obs.aircraft_id)
        own = track_id == obs.aircraft_id
        if track_id in self._twins:
            track_id = self._nearer_of_twins(track_id, obs.time, position)
        track = self._tracks.get(track_id)
        if track is None:
            if len(self._tracks) >= self.tracking.max_aircraft and not self._make_room(obs, velocity):
                self.rejects.add("track table full", f"{obs.aircraft_id}: {self.tracking.max_aircraft} aircraft "
                                                     f"tracked, none of them below a new one in priority")
                return False
            self._add(Track(track_id, obs, self._new_filter(position, velocity), self._sh2))
            return True
        if not own and obs.time - track.own_time <= MAX_GAP_S:
            self.superseded[obs.aircraft_id] += 1
            return False
        dt = obs.time - track.time
        resolution = TIME_RESOLUTION_S.get(obs.source, 1.0)
        if dt < -resolution:
            self.rejects.add("out-of-order report", f"{obs.aircraft_id} {-dt:.1f} s older than its track")
            return False
        if track.repeats(obs.time, position):
            self.rejects.add("duplicate report", f"{obs.aircraft_id} at {obs.time}")
            return False
        return self._judge(track, obs, position, velocity, dt, resolution * resolution / 12.0, own)

    def _judge(self, track: Track, obs: Observation, position: np.ndarray, velocity: np.ndarray | None,
               dt: float, time_var: float, own: bool) -> bool:
        """Where a report fits: the track, a run beside it, or nowhere (the module notes)."""
        kf = track.kf
        step = dt if dt > 0.0 else 0.0
        declared = obs.horizontal_accuracy_m
        if declared > 0.0:  # NaN: declares none
            fit_h2 = source_h2 = max(self._sh2, (declared / R95_SIGMAS) ** 2)
        else:
            fit_h2, source_h2 = self._sh2, self._default_h2.get(obs.source, self._fallback_h2)
        if velocity is None and not track.velocity_known and dt >= MIN_VELOCITY_BASE_S:
            # A track begun from a position alone has no velocity yet: its second position gives one.
            jump = position - kf.x[:3]
            if math.sqrt(jump @ jump) / dt <= self.tracking.gate_speed_ms:
                kf.x[3:] = jump / dt
                kf.pv, kf.vv = [0.0, 0.0, 0.0], [2.0 * r / dt**2 for r in (self._sh2, self._sh2, self._sv2)]
                predicted = self._predict(kf, step)
                miss = (position - predicted[0][:3]).tolist()
                self._apply(track, obs, predicted, miss, None, step, self._sh2, self._sv2, own)
                track.velocity_known = True
                track.fit_time = obs.time
                return True
        predicted = self._predict(kf, step)
        x, pp, _, vv = predicted
        # A report a little older than the track (within its time resolution) is judged where the
        # track was then, and taken as a measurement of now.
        back = dt - step
        mx, my, mz = miss = [z - p - back * v for z, p, v in zip(position.tolist(), x[:3], x[3:])]
        vx, vy, vz = x[3:]
        ph, pv = 0.5 * (pp[0] + pp[1]), pp[2]
        noise_h = max(fit_h2, track.noise_h)
        # Whether it fits the track's own stream: the track's uncertainty and one clean report's, never
        # the scatter measured (two streams drifting apart would widen it as they go); an altitude
        # step of the coarsest encoding is no evidence of another place.
        if _distance2(mx, my, mz, vx, vy, vz, ph + fit_h2, pv + self._sv_source2, time_var) <= GATE_CHI2:
            self._apply(track, obs, predicted, miss, velocity, step, noise_h, self._sv2, own)
            track.fit_time = obs.time
            if track.run is not None and track.run.followed:
                track.run = None  # caught up with it
            self._note_scatter(track, mx, my, ph, source_h2)
            return True

        previous = track.run.time if track.run is not None else math.inf
        run = self._extend_run(track, obs.time, position, velocity, x, vv, miss, fit_h2, time_var)
        implied_speed = math.sqrt(mx * mx + my * my + mz * mz) / max(dt, 1.0)
        silent = obs.time - track.fit_time > MAX_GAP_S  # no report of its own fitted it lately
        if run.followed or (implied_speed <= self.tracking.gate_speed_ms
                            and (silent or (run.reports >= 2 and track.fit_time < previous))):
            # Nothing else competes (no report fitted the track between this run's last two): the
            # aircraft itself, beyond what the filter expected (a turn during a silence, a manoeuvre
            # harder than the process noise). Followed until it fits.
            self._apply(track, obs, predicted, miss, velocity, step, noise_h, self._sv2, own)
            track.fit_time = obs.time
            run.followed = True
            return True
        if (run.reports >= SPLIT_MIN_REPORTS and run.span_s >= SPLIT_AFTER_S and track.fit_time >= run.first_time
                and obs.time - track.fit_time <= MAX_GAP_S and track.aircraft_id not in self._twins
                and not track.aircraft_id.twin):
            # Two means, each of about as many reports: the run's, and the track's own over the run
            # (a track begun on a jittered report claims more than that).
            n = run.reports
            ox, oy, oz = (o / n for o in run.offset_sum)
            if _distance2(ox, oy, oz, vx, vy, vz, max(ph, source_h2 / n) + source_h2 / n,
                          max(pv, self._sv_source2 / n) + self._sv_source2 / n, 2.0 * time_var) > GATE_CHI2:
                self._split(track, obs, position, velocity)
                return True
        if silent and run.span_s > REINIT_AFTER_S:
            self._restart(track, obs, position, velocity)
            return True
        if _distance2(mx, my, mz, vx, vy, vz, ph + source_h2, pv + self._sv_source2, time_var) <= GATE_CHI2:
            # Within the report's own uncertainty (jitter, or a second aircraft not shown yet): it
            # counts, weighed as no better than that.
            self._apply(track, obs, predicted, miss, velocity, step, source_h2, self._sv_source2, own)
            if run.reports == 1:  # one that continues a run is another stream's, not the track's scatter
                self._note_scatter(track, mx, my, ph, source_h2)
            return True
        if implied_speed > self.tracking.gate_speed_ms:
            self.rejects.add("implausible jump", f"{obs.aircraft_id} implies {implied_speed:.0f} m/s")
            return False
        self.rejects.add("off-track report", f"{obs.aircraft_id} {math.sqrt(mx * mx + my * my + mz * mz):.0f} m "
                                             f"from its track, beyond the reports' uncertainty")
        return False

    def _predict(self, kf: KalmanState, step: float) -> tuple[list[float], list[float], list[float], list[float]]:
        """The state and covariance blocks `step` seconds on: F x and F P F^T + Q, per axis."""
        x = kf.x.tolist()
        if step == 0.0:
            return x, kf.pp, kf.pv, kf.vv
        for axis in range(3):
            x[axis] += step * x[axis + 3]
        s2 = step * step
        q_pp, q_pv = 0.25 * s2 * s2, 0.5 * s2 * step
        pp = [p + step * (2.0 * c + step * v) + q_pp * a for p, c, v, a in zip(kf.pp, kf.pv, kf.vv, self._acc_var)]
        pv = [c + step * v + q_pv * a for c, v, a in zip(kf.pv, kf.vv, self._acc_var)]
        vv = [v + s2 * a for v, a in zip(kf.vv, self._acc_var)]
        return x, pp, pv, vv

    def _apply(self, track: Track, obs: Observation, predicted: tuple, miss: list[float],
               velocity: np.ndarray | None, step: float, r_h: float, r_v: float, own: bool) -> None:
        """Update the track with a report: `miss` from the `predicted` state, weighed by r_h per
        horizontal axis and r_v vertically."""
        track.record_prediction(obs.time)
        kf = track.kf
        x, pp, pv, vv = predicted
        r_position = (r_h, r_h, r_v)
        new_pp, new_pv, new_vv, innovation, innovation_var = [], [], [], list(miss), []
        if velocity is None:
            for axis, (p, c, v, r, y) in enumerate(zip(pp, pv, vv, r_position, miss)):
                s = p + r
                k_p, k_v = p / s, c / s
                x[axis] += k_p * y
                x[axis + 3] += k_v * y
                new_pp.append(p - k_p * p)
                new_pv.append(c - k_p * c)
                new_vv.append(v - k_v * c)
                innovation_var.append((s,))
        else:
            velocity_miss = [m - u for m, u in zip(velocity.tolist(), x[3:])]
            innovation += velocity_miss
            for axis, (p, c, v, r, rv, y, yv) in enumerate(zip(pp, pv, vv, r_position, self._velocity_r,
                                                                 miss, velocity_miss)):
                # Per axis S = [[a, b], [b, d]], K = P S^-1, P' = P - K P.
                a, b, d = p + r, c, v + rv
                det = a * d - b * b
                k00, k01 = (p * d - c * b) / det, (c * a - p * b) / det
                k10, k11 = (c * d - v * b) / det, (v * a - c * b) / det
                x[axis] += k00 * y + k01 * yv
                x[axis + 3] += k10 * y + k11 * yv
                new_pp.append(p - (k00 * p + k01 * c))
                new_pv.append(c - (k00 * c + k01 * v))
                new_vv.append(v - (k10 * c + k11 * v))
                innovation_var.append((a, b, d))
        kf.x = np.array(x)
        kf.pp, kf.pv, kf.vv = new_pp, new_pv, new_vv
        kf._innovation, kf._innovation_var = innovation, innovation_var
        if step > MAX_GAP_S:
            track.continuous_since = obs.time
        if step > 0.0:
            track.time = obs.time
        # Two positions far enough apart in time give the filter a velocity of its own.
        track.velocity_known = track.velocity_known or velocity is not None or step >= MIN_VELOCITY_BASE_S
        track.reports += 1
        track.last_report_time, track.last_report = obs.time, obs.position
        if own:
            track.own_time = track.time
            track.reported_on_ground = obs.reported_on_ground
            track.height_above_takeoff_m = obs.height_above_takeoff_m
            track.parked, track.armed = obs.parked, obs.armed
            track.aircraft_class, track.callsign = obs.aircraft_class, obs.callsign or track.callsign
        track.record_posterior()

    def _note_scatter(self, track: Track, mx: float, my: float, ph: float, source_h2: float) -> None:
        """Measure the reports' scatter beyond the track's own uncertainty, from how a miss differs from
        the nearer of the two before it: a jittering feed's misses are independent; a manoeuvre's (a lag
        the process noise did not foresee) alike; two streams taking turns each alike its own. Only
        jitter is measurement noise. Once a feed jitters well beyond the tuned noise, the filter weighs
        its reports by the scatter, and the track's position, measured as if it were precise until
        then, is no better known than one report."""
        earlier = track.last_misses
        track.last_misses = ((mx, my), earlier[0]) if earlier else ((mx, my),)
        if len(earlier) < 2:
            return
        nearer = min((mx - ex) ** 2 + (my - ey) ** 2 for ex, ey in earlier)
        # Two independent misses differ by twice their variance per axis, over two axes; the nearer of
        # two such differences is, on average, half of one.
        excess = min(max(0.5 * nearer - ph, 0.0), source_h2)
        # A plain mean over the first few, so that a jittering feed shows before the track has
        # averaged many of its reports as if they were precise.
        track.scatter_samples += 1
        track.scatter += max(SCATTER_WEIGHT, 1.0 / track.scatter_samples) * (excess - track.scatter)
        noise_h = track.scatter if track.scatter > SCATTER_ADAPT_FACTOR * self._sh2 else self._sh2
        if noise_h > track.noise_peak:  # the scatter's highest yet: its growth was measured as if precise
            grown = noise_h - track.noise_peak
            track.kf.pp = [track.kf.pp[0] + grown, track.kf.pp[1] + grown, track.kf.pp[2]]
            track.noise_peak = noise_h
        elif noise_h == self._sh2:
            track.noise_peak = noise_h
        track.noise_h = noise_h

    def _extend_run(self, track: Track, time: float, position: np.ndarray, velocity: np.ndarray | None,
                    x: list[float], vv: list[float], miss: list[float], fit_h2: float, time_var: float) -> Run:
        """Add a report that does not fit the track to its run, or start a new run with it."""
        run = track.run
        if run is not None and 0.0 <= time - run.time <= REINIT_AFTER_S:
            gap = time - run.time
            if velocity is not None or run.velocity is not None:
                v = velocity if velocity is not None else run.velocity
                velocity_var_h, velocity_var_v = self._velocity_r[0], self._velocity_r[2]
            elif run.span_s >= MIN_VELOCITY_BASE_S:
                v = (run.position - run.first_position) / run.span_s
                velocity_var_h, velocity_var_v = 2.0 * fit_h2 / run.span_s**2, 2.0 * self._sv2 / run.span_s**2
            else:
                v = np.array(x[3:])
                velocity_var_h, velocity_var_v = 0.5 * (vv[0] + vv[1]), vv[2]
            rx, ry, rz = (position - run.position - gap * v).tolist()
            vx, vy, vz = v.tolist()
            drift = (0.5 * gap * gap) ** 2  # of an acceleration within the process noise
            # Two clean reports, one of them maybe an altitude step off.
            if _distance2(rx, ry, rz, vx, vy, vz,
                          2.0 * fit_h2 + drift * self._acc_var[0] + velocity_var_h * gap * gap,
                          self._sv2 + self._sv_source2 + drift * self._acc_var[2] + velocity_var_v * gap * gap,
                          2.0 * time_var) <= GATE_CHI2:
                run.time, run.position = time, position
                if velocity is not None:
                    run.velocity = velocity
                run.reports += 1
                run.offset_sum = [o + m for o, m in zip(run.offset_sum, miss)]
                return run
        track.run = Run(time, position, velocity, miss)
        return track.run

    def prune(self, now: float) -> list[AircraftId]:
        """Drop tracks silent for more than drop_after_s; returns their ids."""
        stale = [a for a, t in self._tracks.items() if now - t.time > self.tracking.drop_after_s]
        self._forget(stale)
        return stale

    def _add(self, track: Track) -> None:
        self._tracks[track.aircraft_id] = track
        if self._keep is not None:
            heapq.heappush(self._keep, (self._rank(track), next(self._keep_seq), track))

    def _forget(self, ids: list[AircraftId]) -> None:
        for aircraft_id in ids:
            del self._tracks[aircraft_id]
        if ids:
            gone = set(ids)
            # An episode ends with either twin; reports under the id go to the one left.
            for base, twin in [(a, t) for a, t in self._twins.items() if a in gone or t in gone]:
                del self._twins[base]
                if base in gone and twin not in gone:  # the original went silent: its twin carries the id on
                    self._tracks[base] = self._tracks.pop(twin)
                    self._tracks[base].aircraft_id = base
            self._alias = {a: k for a, k in self._alias.items() if k not in gone or a in self._configured_alias}
            self._together_since = {p: t for p, t in self._together_since.items() if not gone & set(p)}
            self._apart = {p for p in self._apart if not gone & set(p)}

    def _rank(self, track: Track) -> tuple:
        if track.on_ground is None:  # not through a cycle yet
            track.speed = float(np.linalg.norm(track.velocity)) if track.velocity_known else math.nan
            track.on_ground = self.rules.on_ground(track.aircraft_class, float(track.position[2]), track.speed,
                                                   track.reported_on_ground, track.height_above_takeoff_m,
                                                   track.parked, track.armed)
        return airspace.keep_rank(airspace.confirmed(track.reports, track.time - track.first_time),
                                  track.on_ground, track.speed, track.reports, track.time)

    def _lowest(self) -> tuple[tuple, Track] | None:
        """The track a full table gives up first (airspace rule 6), with its rank."""
        if self._keep is None:
            self._keep = [(self._rank(t), next(self._keep_seq), t) for t in self._tracks.values()]
            heapq.heapify(self._keep)
        keep = self._keep
        while keep:
            rank, _, track = keep[0]
            if self._tracks.get(track.aircraft_id) is not track:
                heapq.heappop(keep)  # dropped or replaced since
                continue
            now = self._rank(track)
            if now != rank:
                heapq.heapreplace(keep, (now, next(self._keep_seq), track))
                continue
            return rank, track
        return None

    def _make_room(self, obs: Observation, velocity: np.ndarray | None) -> bool:
        """The table is full: drop the lowest-ranked track if a new one from `obs` outranks it."""
        speed = math.nan if velocity is None else float(np.linalg.norm(velocity))
        rank = airspace.keep_rank(False, self.rules.on_ground(obs.aircraft_class, float(obs.position[2]), speed,
                                                              obs.reported_on_ground, obs.height_above_takeoff_m,
                                                              obs.parked, obs.armed),
                                  speed, 1, obs.time)
        lowest = self._lowest()
        if lowest is None or not lowest[0] < rank:
            return False
        heapq.heappop(self._keep)
        self.rejects.add("track table full: lower-priority track dropped",
                         f"{lowest[1].aircraft_id} for {obs.aircraft_id}")
        self._forget([lowest[1].aircraft_id])
        return True

    def snapshot(self, now: float) -> TrackSnapshot:
        """Every track at `now`. Also advances automatic fusion (rule 5): call once per cycle."""
        if self.identity.auto_fuse:
            self._fuse(now)
        ids = sorted(self._tracks)
        tracks = [self._tracks[a] for a in ids]
        n = len(tracks)
        classes = [t.aircraft_class for t in tracks]
        if n == 0:
            empty = np.zeros(0, dtype=bool)
            return TrackSnapshot(now, [], np.zeros((0, HISTORY_STEPS, 3)), np.zeros((0, 3)), empty, [],
                                 AirspaceState(empty, empty, empty, empty), np.zeros((0, 2), dtype=np.int64))
        x = np.array([t.kf.x for t in tracks])  # (A, 6)
        last = np.array([t.time for t in tracks])
        since = np.array([t.continuous_since for t in tracks])
        ring = np.stack([t.ring for t in tracks])  # (A, R, 6)
        ring_second = np.stack([t.ring_second for t in tracks])  # (A, R)

        times = now - (HISTORY_STEPS - 1) + np.arange(HISTORY_STEPS)  # (11,)
        seconds = np.floor(times).astype(np.int64)
        frac = (times - seconds)[None, :, None]
        slots = seconds % RING_SECONDS
        stored = ring[:, slots]  # (A, 11, 6)
        from_ring = stored[..., :3] + frac * stored[..., 3:]
        velocity = x[:, 3:]
        # Points at or after the last update are the filter's own prediction.
        ahead = times[None, :] >= last[:, None]
        current = x[:, None, :3] + (times[None, :] - last[:, None])[..., None] * velocity[:, None]
        in_ring = ring_second[:, slots] == seconds[None, :]
        valid = ahead | in_ring
        positions = np.where((in_ring & ~ahead)[..., None], from_ring, current)
        # Seconds before the track began: back from its earliest real point at the current velocity.
        first = np.argmax(valid, axis=1)
        anchor = positions[np.arange(n), first]
        steps = (np.arange(HISTORY_STEPS)[None, :] - first[:, None])[..., None]
        positions = np.where(valid[..., None], positions, anchor[:, None] + steps * velocity[:, None])

        complete = valid.all(axis=1) & (since <= times[0]) & (now - last <= MAX_GAP_S)
        state = self.rules.state(classes, positions[:, -1, 2], np.linalg.norm(velocity, axis=1),
                                 np.array([t.reported_on_ground for t in tracks]),
                                 np.array([t.height_above_takeoff_m for t in tracks]),
                                 np.array([t.parked for t in tracks]), np.array([t.armed for t in tracks]))
        speed = np.where([t.velocity_known for t in tracks], np.linalg.norm(velocity, axis=1), np.nan)
        for track, on_ground, track_speed in zip(tracks, state.on_ground.tolist(), speed.tolist()):
            track.on_ground, track.speed = on_ground, track_speed
        self._keep = None  # standings changed: rank again when the table is next full
        index = {a: k for k, a in enumerate(ids)}
        fusing = np.array([(index[a], index[b]) for a, b in self._together_since if a in index and b in index],
                          dtype=np.int64).reshape(-1, 2)
        pending = np.unique(np.sort(np.concatenate([fusing, airspace.twin_pairs(ids)]), axis=1), axis=0)
        return TrackSnapshot(now, ids, positions, velocity.copy(), complete, classes, state, pending)

    def _fuse(self, now: float) -> None:
        """Advance rule 5: note which candidate pairs are together, fuse those together long enough."""
        candidates = [t for t in self._tracks.values() if airspace.may_fuse(t.aircraft_class)]
        together_now: dict[tuple[AircraftId, AircraftId], float] = {}  # pair → when the younger of the two began
        if len(candidates) >= 2:
            # Each candidate's state at `now`, extrapolated from its last update.
            x = np.array([t.kf.x for t in candidates])
            x[:, :3] += (now - np.array([t.time for t in candidates]))[:, None] * x[:, 3:]
            near = cKDTree(x[:, :2]).query_pairs(self.identity.fuse_horizontal_m, output_type="ndarray")
            near = near.reshape(-1, 2)
            close = airspace.together(self.identity, x[near[:, 0], :3] - x[near[:, 1], :3],
                                      x[near[:, 0], 3:] - x[near[:, 1], 3:])
            for i, j in near[close].tolist():
                a, b = candidates[i], candidates[j]
                if airspace.may_be_one_aircraft(a.source, a.aircraft_class, b.source, b.aircraft_class):
                    together_now[tuple(sorted((a.aircraft_id, b.aircraft_id)))] = max(a.first_time, b.first_time)
        for pair, began in together_now.items():
            if pair in self._apart or pair in self._together_since:
                continue
            if now - began > PAIR_START_GRACE_S:
                self._apart.add(pair)  # they came together: two aircraft converging
            else:
                self._together_since[pair] = began
        # A pending pair that is apart now was two aircraft all along.
        self._apart |= {p for p in self._together_since if p not in together_now
                        and p[0] in self._tracks and p[1] in self._tracks}
        self._together_since = {p: t for p, t in self._together_since.items() if p in together_now}
        for pair, began in list(self._together_since.items()):
            if pair in self._together_since and now - began >= self.identity.fuse_after_s:
                self._merge(*pair)

    def _merge(self, a: AircraftId, b: AircraftId) -> None:
        """Fold the track from the less precise source into the other."""
        kept, folded = sorted((self._tracks[a], self._tracks[b]),
                              key=lambda t: (airspace.SOURCE_PRIORITY.get(t.source, 9), t.aircraft_id))
        del self._tracks[folded.aircraft_id]
        self._alias = {k: (kept.aircraft_id if v == folded.aircraft_id else v) for k, v in self._alias.items()}
        self._alias[folded.aircraft_id] = kept.aircraft_id
        self._together_since = {p: t for p, t in self._together_since.items() if folded.aircraft_id not in p}
        self.fusions += 1
        log.info("%s (%s) and %s (%s) have flown together since they were first heard: one aircraft, "
                 "tracked as %s", kept.aircraft_id, kept.source, folded.aircraft_id, folded.source, kept.aircraft_id)

    def _new_filter(self, position: np.ndarray, velocity: np.ndarray | None) -> KalmanState:
        pp, pv = [self._sh2, self._sh2, self._sv2], [0.0, 0.0, 0.0]
        if velocity is None:
            return KalmanState(np.concatenate([position, np.zeros(3)]), pp, pv,
                               [s * s for s in INITIAL_VELOCITY_SIGMA_MS])
        return KalmanState(np.concatenate([position, velocity]), pp, pv, list(self._velocity_r))

    def _nearer_of_twins(self, track_id: AircraftId, time: float, position: np.ndarray) -> AircraftId:
        """Of a track and its suspect twin, the one a report at `position` fits best."""
        candidates = [t for t in (track_id, self._twins[track_id]) if t in self._tracks]
        predicted = [self._tracks[t].kf.x[:3] + (time - self._tracks[t].time) * self._tracks[t].kf.x[3:]
                     for t in candidates]
        return candidates[int(np.argmin([np.linalg.norm(position - p) for p in predicted]))]

    def _split(self, track: Track, obs: Observation, position: np.ndarray, velocity: np.ndarray | None) -> None:
        """Reports under `track`'s id from two places at once: its run becomes a suspect twin."""
        twin = self._track_from_run(track.aircraft_id.twin_of(), track, obs, position, velocity)
        self._add(twin)
        self._twins[track.aircraft_id] = twin.aircraft_id
        apart_m = float(np.linalg.norm(position - track.kf.x[:3]))
        self.identity_conflicts.append((obs.time, track.aircraft_id, twin.aircraft_id, apart_m))
        self.identity_conflicts_total += 1
        log.warning("identity conflict: reports under %s come from two places %.0f m apart at once; both are "
                    "tracked (%s and %s, suspect) and both are checked for conflicts", track.aircraft_id, apart_m,
                    track.aircraft_id, twin.aircraft_id)

    def _track_from_run(self, track_id: AircraftId, track: Track, obs: Observation, position: np.ndarray,
                        velocity: np.ndarray | None) -> Track:
        """A new track at `position`, heard since its run began; its velocity from the run when the report has none."""
        run = track.run
        track.run = None
        started = Track(track_id, obs, self._new_filter(position, velocity), self._sh2)
        if velocity is None:
            started.kf.x[3:] = (position - run.first_position) / run.span_s
            started.kf.vv = [2.0 * r / run.span_s**2 for r in (self._sh2, self._sh2, self._sv2)]
            started.velocity_known = True
        started.first_time, started.reports = run.first_time, run.reports
        return started

    def _restart(self, track: Track, obs: Observation, position: np.ndarray, velocity: np.ndarray | None) -> None:
        first_time = track.run.first_time
        restarted = self._track_from_run(track.aircraft_id, track, obs, position, velocity)
        log.info("track %s restarted %.0f m from where it was after %.0f s of other reports",
                 track.aircraft_id, np.linalg.norm(position - track.kf.x[:3]), obs.time - first_time)
        self._add(restarted)
