"""The Cycle stage: a track snapshot → predicted futures → conflicts → alert events, once a cycle.

It is given, at construction, the predictor and the sinks its alert events go to; the daemon
hands it each cycle's `TrackSnapshot` and the wind. It knows nothing of MAVLink or of message
order (that is the Ingest stage's), nor of wall time (the daemon measures each cycle).
"""

from __future__ import annotations

import logging
import zlib
from collections import Counter
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import label

from utm_predict import geo
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.alerts import AlertEvent, AlertManager, Sink
from utm_predict.config import Config
from utm_predict.conflict import ConflictDetector, ConflictSet
from utm_predict.core import AircraftId
from utm_predict.predict import parallel
from utm_predict.predict.base import FUTURE_STEPS, PastBatch, Predictor
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.predict.domain import GuardedPredictor
from utm_predict.predict.registry import card_of
from utm_predict.tracking import TrackSnapshot

log = logging.getLogger("utm_predict.cycle")

# A reference point farther than this from the site a model was trained at is another
# airfield: the model says nothing about its traffic.
MODEL_SITE_TOLERANCE_M = 5000.0
# Aircraft this close (horizontally) are always neighbours in the model's scene; TrajAir's
# scenes are one terminal area, under 12 km across.
SCENE_CELL_KM = 12.0
MAX_SCENE_CELLS = 1_000_000


def scenes(now_km: np.ndarray) -> np.ndarray:
    """(A,) scene ids: aircraft in touching SCENE_CELL_KM grid cells share one.

    A model's scene is the traffic flying together (TrajAir: everything in one terminal area);
    aircraft at two airfields far apart are two scenes, and never attend to each other. Aircraft
    within SCENE_CELL_KM of each other always share a scene; a grid makes it linear in A.
    """
    if len(now_km) < 2:
        return np.zeros(len(now_km), dtype=np.int64)
    cell = np.floor(now_km[:, :2] / SCENE_CELL_KM).astype(np.int64)
    cell -= cell.min(axis=0)
    shape = tuple(cell.max(axis=0) + 1)
    if shape[0] * shape[1] > MAX_SCENE_CELLS:  # traffic over a continent: one scene per occupied cell
        return np.unique(cell, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)
    occupied = np.zeros(shape, dtype=bool)
    occupied[cell[:, 0], cell[:, 1]] = True
    labels, _ = label(occupied, structure=np.ones((3, 3)))
    return labels[cell[:, 0], cell[:, 1]].astype(np.int64)


def rota_phase(key: AircraftId) -> int:
    """An aircraft's place in the re-prediction rota, from its id: the same in every process and
    every run (Python's own str hash is salted per process)."""
    return zlib.crc32(str(key).encode())


def is_due(now: float | np.ndarray, cycle_s: float, phase: np.ndarray, every: int) -> np.ndarray:
    """(K,) bool: the aircraft of these phases whose turn it is to be predicted afresh at `now` (the
    cycle number, `now` in cycles rounded half to even as Python's round, plus the phase, is a
    multiple of `every`)."""
    return (np.rint(np.asarray(now) / cycle_s).astype(np.int64) + phase) % every == 0


def within_rota(elapsed_s: np.ndarray, cycle_s: float, every: int) -> np.ndarray:
    """(R,) bool: predictions made `elapsed_s` ago that may still be served: a whole number of
    seconds ago (so `shifted` applies), at least one, and no more cycles ago than the rota allows."""
    whole = np.rint(elapsed_s)
    return ((np.abs(elapsed_s - whole) < 1e-6) & (whole >= 1) & (whole < FUTURE_STEPS)
            & (elapsed_s <= (every - 1) * cycle_s + 1e-6))


def shifted(samples: np.ndarray, elapsed_s: np.ndarray) -> np.ndarray:
    """(R, S, 120, 3) futures predicted `elapsed_s` (R,) whole seconds ago → the same futures from
    now: each sample moved on by its own seconds, its last seconds extended by its final velocity."""
    out = np.empty_like(samples)
    last = FUTURE_STEPS - 1
    # Elapsed takes a few values (up to the rota's length): one block copy each.
    for elapsed in np.unique(elapsed_s):
        rows = np.flatnonzero(elapsed_s == elapsed)
        kept = FUTURE_STEPS - min(int(elapsed), FUTURE_STEPS)
        these = samples[rows]
        out[rows, :, :kept] = these[:, :, FUTURE_STEPS - kept:]
        final_velocity = these[:, :, last] - these[:, :, last - 1]
        beyond = (np.arange(kept, FUTURE_STEPS) + elapsed - last)[None, None, :, None]
        out[rows, :, kept:] = these[:, :, last, None] + beyond * final_velocity[:, :, None]
    return out


def strays(samples: np.ndarray, elapsed_s: np.ndarray, now_km: np.ndarray,
           limit_km: tuple[float, float]) -> np.ndarray:
    """(R,) bool: aircraft now farther from their samples' mean at this second than the
    (horizontal, vertical) limit, km; samples (R, S, 120, 3) predicted `elapsed_s` (R,) ago."""
    expected = samples[np.arange(len(samples)), :, elapsed_s - 1].mean(axis=1)  # (R, 3)
    off = now_km - expected
    return (np.hypot(off[:, 0], off[:, 1]) > limit_km[0]) | (np.abs(off[:, 2]) > limit_km[1])


class PredictionReuse:
    """The last prediction of each aircraft a learned model predicts, served again while it holds.

    Decided per aircraft: it is predicted afresh when its turn in the rota comes (`is_due`, from
    its id alone, so instances sharing the traffic predict it at the same cycles), when it strays
    from its reused samples (`strays`), when its class or the sample count changed, or when its
    last prediction is older than the rota allows (`within_rota`); otherwise it is served its
    last samples, `shifted` by the seconds elapsed. Where the model's aircraft attend to their
    scene (`SceneModel`), an aircraft predicted afresh attends to every member of its scene now:
    to those whose prediction still stands through the features that prediction was made with,
    kept with it, so that only the fresh aircraft pass through the network."""

    def __init__(self, every: int, cycle_s: float, stray_limit_km: tuple[float, float]) -> None:
        self.every, self.cycle_s, self.stray_limit_km = every, cycle_s, stray_limit_km
        self.clear()
        self.aircraft_predicted = 0  # aircraft-cycles predicted afresh by the model
        self.aircraft_reused = 0  # aircraft-cycles served from a reused prediction

    def clear(self) -> None:
        """Forget every prediction held (the recording ended)."""
        self._row: dict[AircraftId, int] = {}
        self._samples = np.zeros((0, 0, FUTURE_STEPS, 3))
        self._features = np.zeros((0, 0), dtype=np.float32)
        self._made_at = np.zeros(0)
        self._class = np.zeros(0, dtype=object)
        self._phase = np.zeros(0, dtype=np.int64)

    def predict(self, predictor: GuardedPredictor, snapshot: TrackSnapshot, batch: PastBatch, n_samples: int,
                rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
        """As `predictor.predict`, with the aircraft whose last prediction holds served from it."""
        now, ids = snapshot.time, snapshot.ids
        classes = np.array([c.value for c in snapshot.classes], dtype=object)
        by_model = predictor.by_model(batch, snapshot.complete, snapshot.classes)
        learned = np.flatnonzero(by_model)
        stored = np.array([self._row.get(ids[r], -1) for r in learned], dtype=np.int64)
        known = stored >= 0
        held = stored[known]
        phase = np.empty(len(learned), dtype=np.int64)
        phase[known] = self._phase[held]
        phase[~known] = [rota_phase(ids[r]) for r in learned[~known]]
        elapsed = np.zeros(len(learned), dtype=np.int64)
        fits = np.zeros(len(learned), dtype=bool)
        if len(held):
            elapsed_s = now - self._made_at[held]
            elapsed[known] = np.rint(elapsed_s)
            fits[known] = (within_rota(elapsed_s, self.cycle_s, self.every)
                           & (self._class[held] == classes[learned[known]]) & (self._samples.shape[1] == n_samples))
        fits &= ~is_due(now, self.cycle_s, phase, self.every)
        fitting = np.flatnonzero(fits)
        if len(fitting):
            fits[fitting] = ~strays(self._samples[stored[fitting]], elapsed[fitting],
                                    batch.positions[learned[fitting], -1], self.stray_limit_km)

        samples = np.empty((len(ids), n_samples, FUTURE_STEPS, 3))
        used = [predictor.name] * len(ids)
        others = np.flatnonzero(~by_model)
        if len(others):  # outside the model's domain: its fallback, every cycle
            samples[others], fallback_used = predictor.predict(batch.take(others), snapshot.complete[others],
                                                               [snapshot.classes[r] for r in others], n_samples, rng)
            for r, name in zip(others, fallback_used):
                used[r] = name
        reused, fresh = learned[fits], learned[~fits]
        if len(reused):
            samples[reused] = shifted(self._samples[stored[fits]], elapsed[fits])
        features = self._features[stored] if fits.all() else np.zeros((len(learned), 0), dtype=np.float32)
        if len(fresh) and predictor.scene_model:
            new = predictor.own_features(batch.take(fresh))
            features = np.empty((len(learned), new.shape[1]), dtype=np.float32)
            features[~fits] = new
            if len(reused):
                features[fits] = self._features[stored[fits]]
            # Every member of a scene with a fresh aircraft is attended to; only the fresh are drawn.
            attended = np.isin(batch.scene[learned], batch.scene[fresh])
            samples[fresh] = predictor.predict_members(batch.take(learned[attended]), features[attended],
                                                       ~fits[attended], n_samples, rng)
        elif len(fresh):
            samples[fresh] = predictor.predict(batch.take(fresh), snapshot.complete[fresh],
                                               [snapshot.classes[r] for r in fresh], n_samples, rng)[0]
        self.aircraft_predicted += len(fresh)
        self.aircraft_reused += len(reused)
        self._remember(now, ids, learned, fits, stored, samples, classes, features, phase)
        return samples, used

    def _remember(self, now: float, ids: list[AircraftId], learned: np.ndarray, fits: np.ndarray,
                  stored: np.ndarray, samples: np.ndarray, classes: np.ndarray, features: np.ndarray,
                  phase: np.ndarray) -> None:
        """Keep this cycle's learned predictions: the fresh ones as made now, the reused as they were."""
        new_samples = samples[learned]
        if fits.any():
            new_samples[fits] = self._samples[stored[fits]]
        made_at = np.full(len(learned), now)
        made_at[fits] = self._made_at[stored[fits]]
        self._row = {ids[r]: i for i, r in enumerate(learned)}
        self._samples, self._features, self._made_at = new_samples, features, made_at
        self._class, self._phase = classes[learned], phase


@dataclass(frozen=True, kw_only=True)
class CyclePrediction:
    """One cycle's aircraft and their predicted futures: what conflict detection reads."""

    ids: list[AircraftId]  # sorted
    positions_m: np.ndarray  # (N, 3) ENU now
    past_m: np.ndarray  # (N, 11, 3) ENU, the last 11 s of each track at 1 Hz
    samples_m: np.ndarray  # (N, S, 120, 3) ENU at t+1 … t+120 s
    airspace: AirspaceState  # who is on the ground, who is manned
    pending: np.ndarray  # (P, 2) index pairs that may be one aircraft: never compared
    predictor_of: dict[AircraftId, str]  # aircraft → the predictor that produced its samples
    class_of: dict[AircraftId, str]  # aircraft → its class


@dataclass(frozen=True, kw_only=True)
class CycleResult:
    """What one cycle produced: its prediction (None with fewer than two aircraft) and the alert
    events of the first alert settings."""

    time: float
    prediction: CyclePrediction | None
    events: list[AlertEvent]


class AlertPipeline:
    """Conflict detection and the alert lifecycle for one config's separation minima, alert levels
    and hysteresis (who is on the ground is the ingest's, from its own config)."""

    def __init__(self, cfg: Config, sinks: list[Sink]) -> None:
        self.detector = ConflictDetector(AirspaceRules.from_config(cfg), cfg.lookahead_s)
        self.alerts = AlertManager(cfg.alert_levels, cfg.alert_levels_uas, cfg.hysteresis, sinks)
        self.events: Counter[str] = Counter()
        # Pipelines with equal keys find the same conflicts in a cycle: the cycle numbers the keys
        # (`detection_slot`) and detects once per slot.
        self.detection_key = (cfg.separation, cfg.separation_uas, cfg.lookahead_s)
        self.detection_slot = 0

    def detect(self, prediction: CyclePrediction | None) -> ConflictSet:
        if prediction is None:
            return ConflictSet.of([])
        return self.detector.detect(prediction.ids, prediction.positions_m, prediction.samples_m,
                                    prediction.airspace, prediction.pending)

    def update(self, now: float, conflicts: ConflictSet, prediction: CyclePrediction | None) -> list[AlertEvent]:
        if prediction is None:
            events = self.alerts.update(now, conflicts, {})
        else:
            events = self.alerts.update(now, conflicts, prediction.predictor_of, prediction.class_of)
        self.count(events)
        return events

    def count(self, events: list[AlertEvent]) -> None:
        if events:
            self.events.update(event.event for event in events)


def usable_predictor(predictor: Predictor, site: geo.Site) -> tuple[Predictor, object | None]:
    """The predictor and its card, or constant velocity where the model was trained at another site."""
    card = card_of(predictor)
    if card is None:
        return predictor, None
    off_m = card.site.distance_m(site)
    if off_m > MODEL_SITE_TOLERANCE_M:
        log.warning("the %s model was trained at another site (%s) than the configured reference (%s), "
                    "%.0f km away: predicting every aircraft with constant velocity until a model trained "
                    "here is configured", predictor.name, card.site.describe(), site.describe(), off_m / 1000.0)
        return ConstantVelocityPredictor(), None
    return predictor, card


class Cycle:
    """Predict every tracked aircraft, detect conflicts, and run the alert lifecycle.

    `sinks` receive the alert events of `cfg`'s alert settings; `add_alert_settings` adds further
    settings alerting on the same predictions (one replay compares many)."""

    def __init__(self, cfg: Config, predictor: Predictor, sinks: list[Sink]) -> None:
        site = geo.Site.from_reference(cfg.reference)
        model, card = usable_predictor(predictor, site)
        # A model sees the traffic in the frame it was trained in; cv in the configured site's.
        self.frame_map = geo.FrameMap.between(site.local_frame(), (card.site if card else site).runway_frame())
        self.predictor = GuardedPredictor(model, card.domain if card else None)
        parallel.set_threads(cfg.prediction.threads)
        self.card = card
        self.pipeline = AlertPipeline(cfg, sinks)
        self.extra_pipelines: list[AlertPipeline] = []
        # Pipelines whose detection keys are equal share one detection per cycle; the key is hashed
        # here once, not per pipeline per cycle.
        self._detection_slots = {self.pipeline.detection_key: self.pipeline.detection_slot}
        self.rng = np.random.default_rng(cfg.seed)
        self.n_samples = cfg.samples if self.predictor.model.stochastic else 1
        self.predictions: Counter[str] = Counter()  # aircraft-cycles predicted, by predictor
        reuse = cfg.prediction.repredict_every
        self.reuse = (PredictionReuse(
            reuse, cfg.cycle_s, (cfg.prediction.stray_sigmas * cfg.tracking.measurement_noise_horizontal_m / 1000.0,
                                 cfg.prediction.stray_sigmas * cfg.tracking.measurement_noise_vertical_m / 1000.0))
            if reuse > 1 and not isinstance(self.predictor.model, ConstantVelocityPredictor) else None)

    @property
    def pipelines(self) -> tuple[AlertPipeline, ...]:
        return (self.pipeline, *self.extra_pipelines)

    def add_alert_settings(self, cfg: Config, sinks: list[Sink]) -> AlertPipeline:
        """Also detect conflicts and alert with `cfg`'s separation, alert levels, hysteresis and lookahead."""
        pipeline = AlertPipeline(cfg, sinks)
        pipeline.detection_slot = self._detection_slots.setdefault(pipeline.detection_key,
                                                                   len(self._detection_slots))
        self.extra_pipelines.append(pipeline)
        return pipeline

    def predict(self, snapshot: TrackSnapshot, wind_enu_ms: np.ndarray) -> CyclePrediction | None:
        """Every tracked aircraft's future, or None with fewer than two aircraft (no pair to check).

        `wind_enu_ms`: the wind of the moment, (east, north) m/s."""
        if len(snapshot.ids) < 2:
            return None
        past_km = self.frame_map.to_model(snapshot.positions)
        wind = np.broadcast_to(self.frame_map.velocity_to_model(wind_enu_ms), (len(snapshot.ids), past_km.shape[1], 2))
        batch = PastBatch(past_km, np.ascontiguousarray(wind), scenes(past_km[:, -1]))
        if self.reuse is None:
            samples_km, used = self.predictor.predict(batch, snapshot.complete, snapshot.classes, self.n_samples,
                                                      self.rng)
        else:
            samples_km, used = self.reuse.predict(self.predictor, snapshot, batch, self.n_samples, self.rng)
        self.predictions.update(used)
        return CyclePrediction(
            ids=snapshot.ids, positions_m=snapshot.positions[:, -1], past_m=snapshot.positions,
            samples_m=self.frame_map.to_enu(samples_km), airspace=snapshot.airspace, pending=snapshot.pending,
            predictor_of=dict(zip(snapshot.ids, used)),
            class_of={a: c.value for a, c in zip(snapshot.ids, snapshot.classes)})

    def run(self, now: float, snapshot: TrackSnapshot, wind_enu_ms: np.ndarray) -> CycleResult:
        prediction = self.predict(snapshot, wind_enu_ms)
        conflicts = [self.pipeline.detect(prediction)]
        events = self.pipeline.update(now, conflicts[0], prediction)
        for pipeline in self.extra_pipelines:
            if pipeline.detection_slot == len(conflicts):  # slots are numbered in order of first use
                conflicts.append(pipeline.detect(prediction))
            pipeline.update(now, conflicts[pipeline.detection_slot], prediction)
        return CycleResult(time=now, prediction=prediction, events=events)

    def notice(self, record: dict) -> None:
        """A record that is no alert (an identity conflict) to the first settings' sinks."""
        for sink in self.pipeline.alerts.sinks:
            sink.notice(record)

    def clear_all(self, now: float | None) -> None:
        """The recording ended (message time went back): its alerts and its predictions clear."""
        if self.reuse is not None:
            self.reuse.clear()
        for pipeline in self.pipelines:
            pipeline.count(pipeline.alerts.clear_all(now))

    def close(self, now: float) -> None:
        for pipeline in self.pipelines:
            pipeline.alerts.close(now)
