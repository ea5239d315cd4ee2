"""Kalman track per aircraft, the track table and its 1 Hz history.

Each aircraft has a filterpy `KalmanFilter` over the state
[e, n, u, ve, vn, vu] (m, m/s, daemon ENU frame) with a constant-velocity
model and discrete white-noise acceleration process noise, horizontal and
vertical apart. It measures position, and velocity too when a report carries
one.

Each track also keeps its filtered state on every whole second of message
time it has passed (the filter's prediction to that second, or its posterior
when a report falls on it), in a small ring buffer. A snapshot reads the last
11 of those seconds for all tracks at once: the past that a predictor needs.

One aircraft, one track (`airspace` rule 5): ids the config maps to another
are folded into it, and two tracks that have been together since they began
are fused into the one from the better source. A fused track takes its other
source's reports only while its own source is silent.

One identity, two aircraft: when reports under one id come from two places at
once (a forged stream under a real address, two transponders set alike), the
gated reports form a consistent run of their own while the track keeps being
updated. After SPLIT_AFTER_S of that run the tracker keeps both: a second,
suspect track `<id>~2` starts from the run, each later report goes to the
track it fits, and both take part in conflict detection, so a forged stream
cannot hide the real aircraft. Each split is one identity-conflict episode,
logged and counted (`identity_conflicts`), until one of the two is dropped.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.spatial import cKDTree

from utm_predict import airspace
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.core import TWIN_SUFFIX, AircraftClass, Observation
from utm_predict.config import Identity, Tracking
from utm_predict.rejects import Rejects

log = logging.getLogger("utm_predict.tracking")

HISTORY_STEPS = 11  # now-10 … now at 1 Hz
RING_SECONDS = 16  # whole seconds kept per track: the 11 of a snapshot plus room for a late snapshot time
MAX_GAP_S = 2.0  # a history with a longer silence between updates is not a real 1 Hz history
# A track whose reports have all been gated for this long, while they agree with
# each other, restarts where they are: one bad fix cannot lock a track out.
REINIT_AFTER_S = 5.0
# Velocity report noise (1 sigma). ADS-B NACv 2 bounds horizontal velocity error
# at 3 m/s (95 %); the vertical rate is often barometric and noisier for its size.
VELOCITY_NOISE_HORIZONTAL_MS = 1.5
VELOCITY_NOISE_VERTICAL_MS = 1.0
# Velocity uncertainty (1 sigma) of a track started from a position alone:
# anything from parked to a fast approach.
INITIAL_VELOCITY_SIGMA_MS = np.array([60.0, 60.0, 10.0])
# Two tracks first seen together count as "together since both were tracked" when the
# younger began at most this long before the cycle that first compares them.
PAIR_START_GRACE_S = 2.0
# Positions closer in time than this (two receivers) are too close to difference into a velocity.
MIN_VELOCITY_BASE_S = 0.5
# Gated reports consistent with each other for this long, while the track's own reports go on,
# are a second aircraft under the same id.
SPLIT_AFTER_S = 2.0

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
    pending:    (P, 2) int index pairs (i < j) of tracks that may be one aircraft and are
                not fused yet: they never alert against each other.
    """

    time: float
    ids: list[str]
    positions: np.ndarray
    velocities: np.ndarray
    complete: np.ndarray
    classes: list[AircraftClass]
    airspace: AirspaceState
    pending: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


class Track:
    """One aircraft's filter, its 1 Hz ring of states and its gating state."""

    __slots__ = ("aircraft_id", "source", "aircraft_class", "callsign", "reported_on_ground",
                 "height_above_takeoff_m", "kf", "velocity_known", "time", "own_time", "first_time",
                 "continuous_since", "ring", "ring_second", "gated_first", "gated_last", "reports_in_run")

    def __init__(self, aircraft_id: str, obs: Observation, kf: KalmanFilter) -> None:
        self.aircraft_id = aircraft_id
        self.source = obs.source
        self.aircraft_class = obs.aircraft_class
        self.callsign = obs.callsign
        self.reported_on_ground = obs.reported_on_ground
        self.height_above_takeoff_m = obs.height_above_takeoff_m
        self.kf = kf
        self.velocity_known = obs.velocity is not None
        self.time = obs.time  # of the last update
        self.own_time = obs.time  # of the last update under the track's own id (not a fused one)
        self.first_time = obs.time
        self.continuous_since = obs.time  # start of the history without a gap over MAX_GAP_S
        self.ring = np.zeros((RING_SECONDS, 6))
        self.ring_second = np.full(RING_SECONDS, _NO_SECOND, dtype=np.int64)
        # First and last (time, position) of the current run of gated reports.
        self.gated_first: tuple[float, np.ndarray] | None = None
        self.gated_last: tuple[float, np.ndarray] | None = None
        self.reports_in_run = 0
        self.record_posterior()

    @property
    def position(self) -> np.ndarray:
        return self.kf.x[:3]

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[3:]

    def record_prediction(self, until: float) -> None:
        """The prior state at each whole second after the last update and before `until`."""
        last = math.ceil(until) - 1
        # Usually one second; older ones than the ring holds would be overwritten anyway.
        for second in range(max(math.floor(self.time) + 1, last - RING_SECONDS + 1), last + 1):
            slot = second % RING_SECONDS
            self.ring[slot] = self.kf.x
            self.ring[slot, :3] += (second - self.time) * self.kf.x[3:]
            self.ring_second[slot] = second

    def record_posterior(self) -> None:
        if self.time == math.floor(self.time):
            slot = int(self.time) % RING_SECONDS
            self.ring[slot] = self.kf.x
            self.ring_second[slot] = int(self.time)


class TrackTable:
    """Tracks by aircraft id, fed one observation at a time."""

    def __init__(self, tracking: Tracking, identity: Identity, rules: AirspaceRules, rejects: Rejects) -> None:
        self.tracking = tracking
        self.identity = identity
        self.rules = rules
        self.rejects = rejects
        self._tracks: dict[str, Track] = {}
        self._configured_alias = {folded: kept for kept, folded in identity.same_aircraft}
        self._alias = dict(self._configured_alias)  # id → the track it is folded into
        self._together_since: dict[tuple[str, str], float] = {}  # pairs together since both began
        self._apart: set[tuple[str, str]] = set()  # pairs that were ever apart: two aircraft
        self.fusions = 0
        # One identity heard from two places at once: id → its suspect twin's id.
        self._twins: dict[str, str] = {}
        self.identity_conflicts: list[tuple[float, str, str, float]] = []  # (time, id, twin, metres apart), to drain
        self.identity_conflicts_total = 0
        self.superseded = Counter()  # fused reports not used (the track's own source was live), by id
        sh, sv = tracking.measurement_noise_horizontal_m, tracking.measurement_noise_vertical_m
        self._h_position = np.eye(3, 6)
        self._r_position = np.diag([sh**2, sh**2, sv**2])
        self._h_full = np.eye(6)
        self._r_full = np.diag([sh**2, sh**2, sv**2, VELOCITY_NOISE_HORIZONTAL_MS**2,
                                VELOCITY_NOISE_HORIZONTAL_MS**2, VELOCITY_NOISE_VERTICAL_MS**2])
        # Q(dt) = dt⁴/4 Qpp + dt³/2 Qpv + dt² Qvv, per axis σa² [[dt⁴/4, dt³/2], [dt³/2, dt²]].
        acc_var = np.array([tracking.process_noise_horizontal_ms2] * 2 + [tracking.process_noise_vertical_ms2]) ** 2
        self._q_pp = np.zeros((6, 6))
        self._q_pp[:3, :3] = np.diag(acc_var)
        self._q_pv = np.zeros((6, 6))
        self._q_pv[:3, 3:] = self._q_pv[3:, :3] = np.diag(acc_var)
        self._q_vv = np.zeros((6, 6))
        self._q_vv[3:, 3:] = np.diag(acc_var)
        self._eye = np.eye(6)
        self._shift = np.eye(6, k=3)

    def __len__(self) -> int:
        return len(self._tracks)

    def __iter__(self) -> Iterator[Track]:
        return iter(self._tracks.values())

    def __contains__(self, aircraft_id: str) -> bool:
        return aircraft_id in self._tracks

    def track(self, aircraft_id: str) -> Track | None:
        return self._tracks.get(aircraft_id)

    def track_id(self, aircraft_id: str) -> str:
        """The id of the track that reports under `aircraft_id` go to."""
        return self._alias.get(aircraft_id, aircraft_id)

    def reset(self) -> None:
        """Forget every track (a new recording starts); the configured id mapping stays."""
        self._tracks.clear()
        self._twins.clear()
        self._alias = dict(self._configured_alias)
        self._together_since.clear()
        self._apart.clear()

    def update(self, obs: Observation) -> bool:
        """Fold one report into its aircraft's track; False when it was rejected (and counted) or superseded."""
        position = np.asarray(obs.position, dtype=float)
        velocity = None if obs.velocity is None else np.asarray(obs.velocity, dtype=float)
        # A squared norm is finite only when every component is (and not absurdly large).
        if position.shape != (3,) or not math.isfinite(position @ position) or not math.isfinite(obs.time):
            self.rejects.add("non-finite or malformed report", obs.aircraft_id)
            return False
        if velocity is not None and (velocity.shape != (3,) or not math.isfinite(velocity @ velocity)):
            velocity = None  # the position is still good
        track_id = self.track_id(obs.aircraft_id)
        own = track_id == obs.aircraft_id
        if track_id in self._twins:
            track_id = self._nearer_of_twins(track_id, obs.time, position)
        track = self._tracks.get(track_id)
        if track is None:
            if len(self._tracks) >= self.tracking.max_aircraft and not self._make_room(position):
                self.rejects.add("track table full", f"{obs.aircraft_id}: {self.tracking.max_aircraft} aircraft "
                                                     f"tracked, all nearer the reference")
                return False
            self._tracks[track_id] = Track(track_id, obs, self._new_filter(position, velocity))
            return True
        if not own and obs.time - track.own_time <= MAX_GAP_S:
            self.superseded[obs.aircraft_id] += 1
            return False
        dt = obs.time - track.time
        if dt == 0:
            self.rejects.add("duplicate report", f"{obs.aircraft_id} at {obs.time}")
            return False
        if dt < 0:
            self.rejects.add("out-of-order report", f"{obs.aircraft_id} {-dt:.1f} s older than its track")
            return False
        x = track.kf.x
        # A track begun from a position alone has no velocity yet: its second position gives one.
        first_velocity = velocity is None and not track.velocity_known and dt >= MIN_VELOCITY_BASE_S
        miss = position - x[:3] - (0.0 if first_velocity else dt) * x[3:]
        # Reports a few ms apart (two receivers) are judged over one second, not on their jitter.
        implied_speed = math.sqrt(miss @ miss) / max(dt, 1.0)
        if implied_speed > self.tracking.gate_speed_ms:
            run_s = self._gated_run_s(track, obs.time, position)
            if run_s > REINIT_AFTER_S and obs.time - track.time > MAX_GAP_S:
                self._restart(track, obs, position, velocity)
                return True
            if (run_s >= SPLIT_AFTER_S and track.reports_in_run >= 3 and obs.time - track.time <= MAX_GAP_S
                    and track_id not in self._twins and not track_id.endswith(TWIN_SUFFIX)):
                self._split(track, obs, position, velocity)
                return True
            self.rejects.add("implausible jump", f"{obs.aircraft_id} implies {implied_speed:.0f} m/s")
            return False
        track.record_prediction(obs.time)
        kf = track.kf
        if first_velocity:
            kf.x[3:] = miss / dt
            kf.P[3:, 3:] = 2.0 * self._r_position / dt**2
        kf.predict(F=self._eye + dt * self._shift, Q=self._q(dt))
        if velocity is None:
            kf.update(position, R=self._r_position, H=self._h_position)
        else:
            kf.update(np.concatenate([position, velocity]), R=self._r_full, H=self._h_full)
        if dt > MAX_GAP_S:
            track.continuous_since = obs.time
        track.time = obs.time
        track.velocity_known = track.velocity_known or first_velocity or velocity is not None
        if own:
            track.own_time = obs.time
            track.reported_on_ground = obs.reported_on_ground
            track.height_above_takeoff_m = obs.height_above_takeoff_m
            track.aircraft_class, track.callsign = obs.aircraft_class, obs.callsign or track.callsign
        track.record_posterior()
        return True

    def prune(self, now: float) -> list[str]:
        """Drop tracks silent for more than drop_after_s; returns their ids."""
        stale = [a for a, t in self._tracks.items() if now - t.time > self.tracking.drop_after_s]
        self._forget(stale)
        return stale

    def _forget(self, ids: list[str]) -> None:
        for aircraft_id in ids:
            del self._tracks[aircraft_id]
        if ids:
            gone = set(ids)
            # An episode ends with either twin; reports under the id go to the one left.
            self._twins = {a: t for a, t in self._twins.items() if a not in gone and t not in gone}
            for base in [a[:-len(TWIN_SUFFIX)] for a in self._tracks if a.endswith(TWIN_SUFFIX)]:
                if base in gone:  # the original went silent: its twin carries the id on
                    self._tracks[base] = self._tracks.pop(base + TWIN_SUFFIX)
                    self._tracks[base].aircraft_id = base
            self._alias = {a: k for a, k in self._alias.items() if k not in gone or a in self._configured_alias}
            self._together_since = {p: t for p, t in self._together_since.items() if not gone & set(p)}
            self._apart = {p for p in self._apart if not gone & set(p)}

    def _make_room(self, position: np.ndarray) -> bool:
        """The table is full: drop the track farthest from the reference if `position` is nearer."""
        ids = list(self._tracks)
        distance = np.hypot(*np.array([self._tracks[a].kf.x[:2] for a in ids]).T)
        farthest = int(distance.argmax())
        if math.hypot(position[0], position[1]) >= distance[farthest]:
            return False
        self.rejects.add("track table full: farthest aircraft dropped", ids[farthest])
        self._forget([ids[farthest]])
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
                                 AirspaceState(empty, empty, empty), np.zeros((0, 2), dtype=np.int64))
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
                                 np.array([t.height_above_takeoff_m for t in tracks]))
        index = {a: k for k, a in enumerate(ids)}
        pending = np.array(sorted((index[a], index[b]) for a, b in self._together_since
                                  if a in index and b in index), dtype=np.int64).reshape(-1, 2)
        return TrackSnapshot(now, ids, positions, velocity.copy(), complete, classes, state, pending)

    def _fuse(self, now: float) -> None:
        """Advance rule 5: note which candidate pairs are together, fuse those together long enough."""
        candidates = [t for t in self._tracks.values() if airspace.may_fuse(t.aircraft_class)]
        together_now: dict[tuple[str, str], float] = {}  # pair → when the younger of the two began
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

    def _merge(self, a: str, b: str) -> None:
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

    def _q(self, dt: float) -> np.ndarray:
        dt2 = dt * dt
        return (0.25 * dt2 * dt2) * self._q_pp + (0.5 * dt2 * dt) * self._q_pv + dt2 * self._q_vv

    def _new_filter(self, position: np.ndarray, velocity: np.ndarray | None) -> KalmanFilter:
        kf = KalmanFilter(dim_x=6, dim_z=6)
        if velocity is None:
            kf.x = np.concatenate([position, np.zeros(3)])
            kf.P = np.diag(np.concatenate([np.diag(self._r_position), INITIAL_VELOCITY_SIGMA_MS**2]))
        else:
            kf.x = np.concatenate([position, velocity])
            kf.P = self._r_full.copy()
        return kf

    def _gated_run_s(self, track: Track, time: float, position: np.ndarray) -> float:
        """Note a gated report; how long the gated reports have agreed with each other.

        The run survives the track's own reports in between (a second aircraft under the same
        id reports all along), and restarts at a gated report that does not follow the last one.
        """
        previous = track.gated_last
        consistent = previous is not None and time - previous[0] <= REINIT_AFTER_S and (
            np.linalg.norm(position - previous[1]) / max(time - previous[0], 1.0) <= self.tracking.gate_speed_ms)
        if not consistent:
            track.gated_first, track.reports_in_run = (time, position), 0
        track.gated_last = (time, position)
        track.reports_in_run += 1
        return time - track.gated_first[0]

    def _nearer_of_twins(self, track_id: str, time: float, position: np.ndarray) -> str:
        """Of a track and its suspect twin, the one a report at `position` fits best."""
        candidates = [t for t in (track_id, self._twins[track_id]) if t in self._tracks]
        predicted = [self._tracks[t].kf.x[:3] + (time - self._tracks[t].time) * self._tracks[t].kf.x[3:]
                     for t in candidates]
        return candidates[int(np.argmin([np.linalg.norm(position - p) for p in predicted]))]

    def _split(self, track: Track, obs: Observation, position: np.ndarray, velocity: np.ndarray | None) -> None:
        """Reports under `track`'s id from two places at once: the gated run becomes a suspect twin."""
        twin_id = track.aircraft_id + TWIN_SUFFIX
        twin = self._track_from_run(twin_id, track, obs, position, velocity)
        self._tracks[twin_id] = twin
        self._twins[track.aircraft_id] = twin_id
        track.gated_first = track.gated_last = None
        apart_m = float(np.linalg.norm(position - track.kf.x[:3]))
        self.identity_conflicts.append((obs.time, track.aircraft_id, twin_id, apart_m))
        self.identity_conflicts_total += 1
        log.warning("identity conflict: reports under %s come from two places %.0f m apart at once; both are "
                    "tracked (%s and %s, suspect) and both are checked for conflicts", track.aircraft_id, apart_m,
                    track.aircraft_id, twin_id)

    def _track_from_run(self, track_id: str, track: Track, obs: Observation, position: np.ndarray,
                        velocity: np.ndarray | None) -> Track:
        """A new track at `position`, its velocity from the gated run when the report has none."""
        first_time, first_position = track.gated_first
        kf = self._new_filter(position, velocity)
        started = Track(track_id, obs, kf)
        if velocity is None:
            span = obs.time - first_time
            kf.x[3:] = (position - first_position) / span
            kf.P[3:, 3:] = 2.0 * self._r_position / span**2
            started.velocity_known = True
        return started

    def _restart(self, track: Track, obs: Observation, position: np.ndarray, velocity: np.ndarray | None) -> None:
        first_time = track.gated_first[0]
        restarted = self._track_from_run(track.aircraft_id, track, obs, position, velocity)
        log.info("track %s restarted %.0f m from where it was after %.0f s of gated reports",
                 track.aircraft_id, np.linalg.norm(position - track.kf.x[:3]), obs.time - first_time)
        self._tracks[track.aircraft_id] = restarted
