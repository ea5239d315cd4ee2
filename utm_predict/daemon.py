"""The loop that ties the stages together, on message time.

Every stage runs on the time carried by the messages (the tlog timestamp when
replaying, the receive time when live), so a replay is the live daemon fed
from a file and is repeatable to the byte.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time as wallclock
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import label

from utm_predict import geo
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.alerts import AlertEvent, AlertManager, JsonlSink, LogSink
from utm_predict.config import Config
from utm_predict.conflict import Conflict, ConflictDetector
from utm_predict.core import AircraftId
from utm_predict.ingest import Ingest
from utm_predict.mavlink import collision
from utm_predict.mavlink.record import TlogRecorder
from utm_predict.mavlink.source import MultiLinkSource, open_source
from utm_predict.web import WebServer
from utm_predict.predict.base import PastBatch, Predictor
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.predict.domain import GuardedPredictor
from utm_predict.predict.registry import card_of, entry as registry_entry, load_predictor
from utm_predict.rejects import Rejects
from utm_predict.tracking import TrackTable

log = logging.getLogger("utm_predict.daemon")

STATUS_INTERVAL_S = 10.0
# A reference point farther than this from the site a model was trained at is another
# airfield: the model says nothing about its traffic.
MODEL_SITE_TOLERANCE_M = 5000.0
# Aircraft this close (horizontally) are always neighbours in the model's scene; TrajAir's
# scenes are one terminal area, under 12 km across.
SCENE_CELL_KM = 12.0
MAX_SCENE_CELLS = 1_000_000
# A forward jump in message time longer than this skips the missed cycles
# instead of running each one on stale tracks.
MAX_CATCH_UP_CYCLES = 5


@dataclass
class CycleStats:
    """Wall time of recent cycles (a measurement, not a clock the stages read)."""

    durations_s: deque = field(default_factory=lambda: deque(maxlen=10_000))
    count: int = 0
    overruns: int = 0  # cycles longer than the cycle period
    skipped: int = 0  # cycles not run, live, to catch up after an overrun

    def add(self, seconds: float) -> None:
        self.durations_s.append(seconds)
        self.count += 1

    def percentile_ms(self, q: float) -> float:
        if not self.durations_s:
            return float("nan")
        return float(np.percentile(np.fromiter(self.durations_s, float), q) * 1000.0)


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


@dataclass(frozen=True)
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


class AlertPipeline:
    """Conflict detection and the alert lifecycle for one config's separation minima, alert levels
    and hysteresis (who is on the ground is the daemon's, from its own config)."""

    def __init__(self, cfg: Config, sinks: list) -> None:
        self.detector = ConflictDetector(AirspaceRules.from_config(cfg),
                                         cfg.lookahead_s)
        self.alerts = AlertManager(cfg.alert_levels, cfg.alert_levels_uas, cfg.hysteresis, sinks)
        self.events = Counter()
        # Pipelines with equal keys find the same conflicts in a cycle: the daemon numbers the keys
        # (`detection_slot`) and detects once per slot.
        self.detection_key = (cfg.separation, cfg.separation_uas, cfg.lookahead_s)
        self.detection_slot = 0

    def detect(self, prediction: CyclePrediction | None) -> list[Conflict]:
        if prediction is None:
            return []
        return self.detector.detect(prediction.ids, prediction.positions_m, prediction.samples_m,
                                    prediction.airspace, prediction.pending)

    def update(self, now: float, conflicts: list[Conflict], prediction: CyclePrediction | None) -> list[AlertEvent]:
        if prediction is None:
            events = self.alerts.update(now, conflicts, {})
        else:
            events = self.alerts.update(now, conflicts, prediction.predictor_of, prediction.class_of)
        if events:
            self.events.update(event.event for event in events)
        return events


class Daemon:
    """Ingest → predict → detect → alert, one message at a time."""

    def __init__(self, cfg: Config, predictor: Predictor, sinks: list, clock=None) -> None:
        """`clock`: for a live daemon, the receive-time clock of its source (message time is receive
        time); a cycle that overruns its period then skips the cycles its input has passed."""
        self.cfg = cfg
        self.clock = clock
        self.ingest = Ingest(cfg)
        self.site = geo.Site.from_reference(cfg.reference)
        self.frame = self.site.local_frame()
        model, card = self._usable(predictor)
        # A model sees the traffic in the frame it was trained in; cv in the configured site's.
        self.frame_map = geo.FrameMap.between(self.frame, (card.site if card else self.site).runway_frame())
        self.predictor = GuardedPredictor(model, card.domain if card else None)
        self.pipeline = AlertPipeline(cfg, sinks)
        # Further settings alerting on the same predictions: one replay compares many.
        self.extra_pipelines: list[AlertPipeline] = []
        # Pipelines whose detection keys are equal share one detection per cycle; the key is hashed
        # here once, not per pipeline per cycle.
        self._detection_slots = {self.pipeline.detection_key: self.pipeline.detection_slot}
        self.rng = np.random.default_rng(cfg.seed)
        self.n_samples = cfg.samples if self.predictor.model.stochastic else 1
        self.next_cycle: float | None = None
        self.now: float | None = None
        self.cycle_stats = CycleStats()
        self.predictions = Counter()  # aircraft-cycles predicted, by predictor
        # Called after every cycle with (message time, its CyclePrediction or None): the live page.
        self.cycle_listeners: list = []

    @property
    def rejects(self) -> Rejects:
        return self.ingest.rejects

    @property
    def tracks(self) -> TrackTable:
        return self.ingest.tracks

    @property
    def messages(self) -> Counter:
        return self.ingest.messages

    @property
    def wind(self) -> np.ndarray:
        """The wind of the moment as (x, y) m/s along the model axes."""
        return self.frame_map.velocity_to_model(self.ingest.wind_ms)

    def _usable(self, predictor: Predictor):
        """The predictor and its card, or constant velocity where the model was trained at another site."""
        card = card_of(predictor)
        if card is None:
            return predictor, None
        off_m = card.site.distance_m(self.site)
        if off_m > MODEL_SITE_TOLERANCE_M:
            log.warning("the %s model was trained at another site (%s) than the configured reference (%s), "
                        "%.0f km away: predicting every aircraft with constant velocity until a model trained "
                        "here is configured", predictor.name, card.site.describe(), self.site.describe(),
                        off_m / 1000.0)
            return ConstantVelocityPredictor(), None
        return predictor, card

    def handle(self, time: float, msg, link: int | None = 0) -> None:
        """One message (or None, a heartbeat of the live clock, with link None) at message time
        `time`, from input link number `link` (0-based)."""
        if self.ingest.starts_recording(time):
            self._end_recording()
        self.advance(time)
        if msg is None:
            return
        self.ingest.receive(time, msg, 0 if link is None else link)
        if self.tracks.identity_conflicts:
            self._report_identity_conflicts()

    def _report_identity_conflicts(self) -> None:
        """Each new identity-conflict episode to the alerts file (the tracker logged it)."""
        for time, aircraft_id, twin_id, apart_m in self.tracks.identity_conflicts:
            record = {"time": time, "event": "identity_conflict", "aircraft": [str(aircraft_id), str(twin_id)],
                      "apart_m": round(apart_m, 1)}
            for sink in self.alerts.sinks:
                if hasattr(sink, "notice"):
                    sink.notice(record)
        self.tracks.identity_conflicts.clear()

    def advance(self, time: float) -> None:
        """Run every cycle due at or before `time`, before a message of `time` is applied."""
        if self.now is not None and time < self.now:
            return  # sub-second jitter between links just waits
        self.now = time
        cycle_s = self.cfg.cycle_s
        if self.next_cycle is None:
            self.next_cycle = math.ceil(time / cycle_s) * cycle_s
        if time - self.next_cycle > MAX_CATCH_UP_CYCLES * cycle_s:
            self.next_cycle = math.floor(time / cycle_s) * cycle_s
        while time >= self.next_cycle:
            self.cycle(self.next_cycle)
            self.next_cycle += cycle_s
            if self.clock is not None and self.cycle_stats.durations_s[-1] > cycle_s:
                # Live and behind: the reports that came in meanwhile go to the tracks, and the
                # next cycle is the next one due by the clock, not every one missed.
                due = math.floor(self.clock() / cycle_s) * cycle_s
                if due >= self.next_cycle:
                    self.cycle_stats.skipped += int(round((due - self.next_cycle) / cycle_s))
                    self.next_cycle = due

    def _end_recording(self) -> None:
        """Message time went back (a replay of concatenated recordings): the ingest started afresh;
        the alerts of the recording that ended clear."""
        for pipeline in (self.pipeline, *self.extra_pipelines):
            pipeline.events.update(event.event for event in pipeline.alerts.clear_all(self.now))
        self.now, self.next_cycle = None, None

    @property
    def alerts(self) -> AlertManager:
        return self.pipeline.alerts

    @property
    def events(self) -> Counter:
        return self.pipeline.events

    def add_alert_settings(self, cfg: Config, sinks: list) -> AlertPipeline:
        """Also detect conflicts and alert with `cfg`'s separation, alert levels, hysteresis and lookahead."""
        pipeline = AlertPipeline(cfg, sinks)
        pipeline.detection_slot = self._detection_slots.setdefault(pipeline.detection_key,
                                                                   len(self._detection_slots))
        self.extra_pipelines.append(pipeline)
        return pipeline

    def predict(self, now: float) -> CyclePrediction | None:
        """Every tracked aircraft's future, or None with fewer than two aircraft (no pair to check)."""
        snapshot = self.ingest.snapshot(now)
        if len(snapshot.ids) < 2:
            return None
        past_km = self.frame_map.to_model(snapshot.positions)
        wind = np.broadcast_to(self.wind, (len(snapshot.ids), past_km.shape[1], 2))
        batch = PastBatch(past_km, np.ascontiguousarray(wind), scenes(past_km[:, -1]))
        samples_km, used = self.predictor.predict(batch, snapshot.complete, snapshot.classes, self.n_samples,
                                                  self.rng)
        self.predictions.update(used)
        return CyclePrediction(snapshot.ids, snapshot.positions[:, -1], snapshot.positions,
                               self.frame_map.to_enu(samples_km),
                               snapshot.airspace, snapshot.pending, dict(zip(snapshot.ids, used)),
                               {a: c.value for a, c in zip(snapshot.ids, snapshot.classes)})

    def cycle(self, now: float) -> list[AlertEvent]:
        started = wallclock.perf_counter()
        prediction = self.predict(now)
        conflicts = [self.pipeline.detect(prediction)]
        events = self.pipeline.update(now, conflicts[0], prediction)
        for pipeline in self.extra_pipelines:
            if pipeline.detection_slot == len(conflicts):  # slots are numbered in order of first use
                conflicts.append(pipeline.detect(prediction))
            pipeline.update(now, conflicts[pipeline.detection_slot], prediction)
        duration = wallclock.perf_counter() - started
        self.cycle_stats.add(duration)
        if duration > self.cfg.cycle_s:
            self.cycle_stats.overruns += 1
        for listener in self.cycle_listeners:
            listener(now, prediction)
        return events

    def finish(self) -> None:
        """Run the cycle due at the last message time and flush the sinks."""
        if self.now is not None:
            self.advance(self.now)
            for pipeline in (self.pipeline, *self.extra_pipelines):
                pipeline.alerts.close(self.now)

    def status_line(self, messages_per_s: float) -> str:
        return (f"aircraft {len(self.tracks)}, "
                f"messages/s {messages_per_s:.1f}, rejects {self.rejects.total}, "
                f"alerts raised {self.events['raised']}, cycle p50 {self.cycle_stats.percentile_ms(50):.1f} ms "
                f"p99 {self.cycle_stats.percentile_ms(99):.1f} ms, cycle overruns {self.cycle_stats.overruns} "
                f"({self.cycle_stats.skipped} cycles skipped)")

    def summary(self) -> str:
        lines = [
            f"messages read: {sum(self.messages.values())} "
            f"({', '.join(f'{k} {v}' for k, v in self.messages.most_common())})",
            f"rejected: {self.rejects.total}" + "".join(f"\n  {reason}: {n}" for reason, n in sorted(self.rejects.counts.items())),
            f"aircraft tracked: {self.ingest.aircraft_seen}"
            + (f" ({self.tracks.fusions} fused with another source's track)" if self.tracks.fusions else ""),
            *([f"recordings: {self.ingest.recordings} (message time jumped back)"]
              if self.ingest.recordings > 1 else []),
            f"cycles: {self.cycle_stats.count} (p50 {self.cycle_stats.percentile_ms(50):.1f} ms, "
            f"p99 {self.cycle_stats.percentile_ms(99):.1f} ms"
            + (f", {self.cycle_stats.overruns} over the {self.cfg.cycle_s:g} s period, "
               f"{self.cycle_stats.skipped} skipped" if self.cycle_stats.overruns else "")
            + f"), predictor {self.predictor.name}"
            + (f" (aircraft-cycles: {', '.join(f'{k} {v}' for k, v in self.predictions.most_common())})"
               if self.predictions else ""),
            f"alerts: raised {self.events['raised']}, updated {self.events['updated']}, "
            f"losses of separation {self.events['loss']}, cleared {self.events['cleared']}",
        ]
        return "\n".join(lines)


def build(cfg: Config) -> Daemon:
    predictor = load_predictor(cfg.predictor, cfg.checkpoint)
    sinks = [JsonlSink(cfg.alerts), LogSink(logging.getLogger("utm_predict.alerts"))]
    return Daemon(cfg, predictor, sinks)


def add_collision_output(daemon: Daemon, source) -> None:
    """Also send the alerts as MAVLink COLLISION messages, when the config enables it.

    `source`: the input, whose live links (every one, each signed as it is) carry them when
    `collision_output.connect` is null."""
    if daemon.cfg.collision_output.enabled:
        daemon.alerts.sinks.extend(collision.open_sinks(daemon.cfg.collision_output, daemon.cfg.alert_levels, source))


class _StopFlag:
    """Set by SIGINT/SIGTERM; the loop checks it between messages."""

    def __init__(self) -> None:
        self.event = threading.Event()

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.event.set())


def _start(cfg: Config) -> tuple[Daemon | None, _StopFlag]:
    """The daemon, or None when a stop was asked while it started (loading a model takes seconds):
    the signal handlers come first, so that a SIGTERM then is a clean stop, not a traceback."""
    stop = _StopFlag()
    stop.install()
    log.info("starting: loading the %s predictor", cfg.predictor)
    daemon = build(cfg)
    card = card_of(daemon.predictor.model)  # None for cv, and for a model refused for another site
    if card is not None:
        source = Path(cfg.checkpoint).name if cfg.checkpoint else f"{registry_entry(cfg.predictor).shipped} (shipped)"
        log.info("starting: the %s predictor from %s, its card's site %s", cfg.predictor, source,
                 card.site.describe())
    if stop.event.is_set():
        log.warning("stopped during start-up")
        return None, stop
    return daemon, stop


def _listens_on_every_interface(url: str) -> bool:
    kind, _, rest = url.partition(":")
    return kind in ("udpin", "udp", "tcpin") and rest.rsplit(":", 1)[0] in ("0.0.0.0", "::", "")


def open_servers(daemon: Daemon, lock: threading.Lock) -> list[WebServer]:
    """The live page (with /metrics beside it) and the metrics endpoint the config asks for."""
    cfg, servers = daemon.cfg, []
    try:
        if cfg.web.port is not None:
            servers.append(WebServer(daemon, lock, cfg.web.bind, cfg.web.port))
        if cfg.metrics.port is not None and (cfg.metrics.port, cfg.metrics.bind) != (cfg.web.port, cfg.web.bind):
            servers.append(WebServer(daemon, lock, cfg.metrics.bind, cfg.metrics.port, page=False))
    except ValueError:
        close_servers(servers)
        raise
    return servers


def close_servers(servers: list[WebServer]) -> None:
    for server in servers:
        server.close()


def run_replay(cfg: Config, tlog_path: str, realtime: bool = False, speed: float = 1.0) -> int:
    """Replay a tlog on its message time; `realtime`: at the recorded pace times `speed`."""
    if not Path(tlog_path).is_file():
        raise FileNotFoundError(f"tlog not found: {tlog_path}")
    if not speed > 0:
        raise ValueError(f"--speed must be positive, got {speed}")
    # Checked here, not by every tlog reader: training and scoring take an empty hourly file in their stride,
    # but a replay of a file with nothing to replay is a wrong file given. Before the model loads for seconds.
    with open_source(tlog_path, Rejects()) as probe:  # a file opens as a TlogSource
        if not probe.holds_mavlink():
            raise ValueError(f"no MAVLink in {tlog_path}")
    daemon, stop = _start(cfg)
    if daemon is None:
        return 0
    source = open_source(tlog_path, daemon.rejects, caps=daemon.ingest.caps)
    lock = threading.Lock()  # the page and /metrics read between messages
    servers = open_servers(daemon, lock)
    first_msg_time = first_wall = None
    try:
        add_collision_output(daemon, source)
        for time, msg in source:
            if stop.event.is_set():
                break
            if realtime:
                if first_msg_time is None:
                    first_msg_time, first_wall = time, wallclock.monotonic()
                delay = (time - first_msg_time) / speed - (wallclock.monotonic() - first_wall)
                if delay > 0:
                    stop.event.wait(delay)
            with lock:
                daemon.handle(time, msg)
    finally:
        source.close()
        with lock:
            daemon.finish()
        close_servers(servers)
    print(f"replay of {tlog_path}\n{daemon.summary()}", file=sys.stderr if cfg.alerts == "-" else sys.stdout)
    return 0


def run_live(cfg: Config, record: str | Path | None = None) -> int:
    """Monitor the configured links; `record`: a folder to write every message received to (hourly tlogs)."""
    recorder = TlogRecorder(record) if record is not None else None
    daemon, stop = _start(cfg)
    if daemon is None:
        return 0
    source = MultiLinkSource(cfg.connect, daemon.rejects, links=cfg.links, caps=daemon.ingest.caps)
    if source.live:  # message time is receive time: an overrunning cycle skips what the clock has passed
        daemon.clock = source.now
        daemon.ingest.link_sources = Ingest.link_policy(cfg)
    for url in cfg.connect:
        if _listens_on_every_interface(url):
            log.warning("listening on every network interface (%s): anyone who can reach that port can send "
                        "traffic reports; prefer a loopback address behind a MAVLink router, or firewall it", url)
    log.info("listening on %s with predictor %s", ", ".join(cfg.connect), daemon.predictor.name)
    # Held while a message is handled, so that the page and /metrics read between messages.
    lock = threading.Lock()
    servers: list[WebServer] = []
    last_status = wallclock.monotonic()
    messages_at_status = 0
    try:
        add_collision_output(daemon, source)
        servers = open_servers(daemon, lock)
        for time, msg, link in source:
            if stop.event.is_set():
                break
            if recorder is not None and msg is not None:
                recorder.write(time, msg)
            with lock:
                daemon.handle(time, msg, link)
            elapsed = wallclock.monotonic() - last_status
            if elapsed >= STATUS_INTERVAL_S:
                total = sum(daemon.messages.values())
                log.info("status: %s", daemon.status_line((total - messages_at_status) / elapsed))
                last_status, messages_at_status = wallclock.monotonic(), total
    finally:
        close_servers(servers)
        source.close()
        daemon.finish()
        if recorder is not None:
            recorder.close()
    log.info("stopped\n%s", daemon.summary())
    return 0
