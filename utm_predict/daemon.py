"""The daemon: the Ingest and Cycle stages on message time, and the `run` and `replay` commands.

Every stage runs on the time carried by the messages (the tlog timestamp when
replaying, the receive time when live), so a replay is the live daemon fed
from a file and is repeatable to the byte. The daemon owns no rule: it hands
each message to the Ingest stage, each due cycle's track snapshot to the Cycle
stage, and each cycle's result to the listeners given at construction (the live
page, a plot); `stats()` is the one snapshot every report renders.
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import sys
import threading
import time as wallclock
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

from utm_predict import geo
from utm_predict.alerts import JsonlSink, LogSink, Sink
from utm_predict.config import Config
from utm_predict.cycle import Cycle, CycleResult
from utm_predict.ingest import Ingest
from utm_predict.mavlink import collision
from utm_predict.mavlink.record import TlogRecorder
from utm_predict.mavlink.source import MultiLinkSource, open_source
from utm_predict.predict.base import Predictor
from utm_predict.predict.registry import entry as registry_entry, load_predictor
from utm_predict.rejects import Rejects
from utm_predict.replay import replay
from utm_predict.stats import ALERT_EVENTS, CycleTimes, Stats
from utm_predict.tracking import TrackTable
from utm_predict.web import LiveView, WebServer

log = logging.getLogger("utm_predict.daemon")

STATUS_INTERVAL_S = 10.0
# A forward jump in message time longer than this skips the missed cycles
# instead of running each one on stale tracks.
MAX_CATCH_UP_CYCLES = 5


class CycleListener(Protocol):
    """Told every cycle's result, with the figures after it (the live page, an encounter plot)."""

    def __call__(self, result: CycleResult, stats: Stats) -> None: ...


class Daemon:
    """Ingest → Cycle, one message at a time, on message time.

    `sinks` receive the alert events; `listeners` every cycle's result. `ingest`: the Ingest stage
    where the caller opened its source with it (its rejects and rate caps), else a new one.
    `clock`: for a live daemon, the receive-time clock of its source (message time is receive
    time); a cycle that overruns its period then skips the cycles its input has passed."""

    def __init__(self, cfg: Config, predictor: Predictor, sinks: Sequence[Sink], *,
                 listeners: Sequence[CycleListener] = (), ingest: Ingest | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self.cfg = cfg
        self.clock = clock
        self.ingest = Ingest(cfg) if ingest is None else ingest
        self.cycle = Cycle(cfg, predictor, list(sinks))
        self.listeners = tuple(listeners)
        self.times = CycleTimes()
        self.next_cycle: float | None = None
        self.now: float | None = None

    @property
    def rejects(self) -> Rejects:
        return self.ingest.rejects

    @property
    def tracks(self) -> TrackTable:
        return self.ingest.tracks

    def handle(self, time: float, msg, link: int | None = 0) -> None:
        """One message (or None, a heartbeat of the live clock, with link None) at message time
        `time`, from input link number `link` (0-based)."""
        if self.ingest.starts_recording(time):
            self.cycle.clear_all(self.now)  # the alerts of the recording that ended clear
            self.now, self.next_cycle = None, None
        self.advance(time)
        if msg is None:
            return
        self.ingest.receive(time, msg, 0 if link is None else link)
        if self.tracks.identity_conflicts:
            self._report_identity_conflicts()

    def _report_identity_conflicts(self) -> None:
        """Each new identity-conflict episode to the alert sinks (the tracker logged it)."""
        for time, aircraft_id, twin_id, apart_m in self.tracks.identity_conflicts:
            self.cycle.notice({"time": time, "event": "identity_conflict", "aircraft": [str(aircraft_id), str(twin_id)],
                               "apart_m": round(apart_m, 1)})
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
            self.run_cycle(self.next_cycle)
            self.next_cycle += cycle_s
            if self.clock is not None and self.times.durations_s[-1] > cycle_s:
                # Live and behind: the reports that came in meanwhile go to the tracks, and the
                # next cycle is the next one due by the clock, not every one missed.
                due = math.floor(self.clock() / cycle_s) * cycle_s
                if due >= self.next_cycle:
                    self.times.skipped += int(round((due - self.next_cycle) / cycle_s))
                    self.next_cycle = due

    def run_cycle(self, now: float) -> CycleResult:
        started = wallclock.perf_counter()
        result = self.cycle.run(now, self.ingest.snapshot(now), self.ingest.wind_ms)
        self.times.add(wallclock.perf_counter() - started, self.cfg.cycle_s)
        if self.listeners:
            stats = self.stats()
            for listener in self.listeners:
                listener(result, stats)
        return result

    def finish(self) -> None:
        """Run the cycle due at the last message time and flush the sinks."""
        if self.now is not None:
            self.advance(self.now)
            self.cycle.close(self.now)

    def stats(self) -> Stats:
        """Every figure now; take it between messages (live: under the lock the loop holds)."""
        tracks, events = self.tracks, self.cycle.pipeline.events
        now = math.nan if self.now is None else self.now
        return Stats(
            now=self.now, messages=dict(self.ingest.messages), rejects=dict(self.rejects.counts),
            aircraft=len(tracks),
            report_ages_s=tuple(sorted((t.aircraft_id, now - t.time) for t in tracks)),
            aircraft_seen=self.ingest.aircraft_seen, fusions=tracks.fusions,
            identity_conflicts=tracks.identity_conflicts_total, superseded=sum(tracks.superseded.values()),
            recordings=self.ingest.recordings, alert_events={e: events[e] for e in ALERT_EVENTS},
            alerts_active=len(self.cycle.pipeline.alerts.active), cycles=self.times.count,
            cycle_p50_ms=self.times.percentile_ms(50), cycle_p99_ms=self.times.percentile_ms(99),
            overruns=self.times.overruns, skipped=self.times.skipped, cycle_s=self.cfg.cycle_s,
            predictor=self.cycle.predictor.name, predictions=dict(self.cycle.predictions))


class _StopFlag:
    """Set by SIGINT/SIGTERM; the loop checks it between messages."""

    def __init__(self) -> None:
        self.event = threading.Event()

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.event.set())


def _load(cfg: Config) -> tuple[Predictor | None, _StopFlag]:
    """The predictor, or None when a stop was asked while it loaded (a model takes seconds):
    the signal handlers come first, so that a SIGTERM then is a clean stop, not a traceback."""
    stop = _StopFlag()
    stop.install()
    log.info("starting: loading the %s predictor", cfg.predictor)
    predictor = load_predictor(cfg.predictor, cfg.checkpoint)
    if stop.event.is_set():
        log.warning("stopped during start-up")
        return None, stop
    settle_start_up()
    return predictor, stop


def settle_start_up() -> None:
    """Keep what start-up made (the modules, the model, the config) out of every later garbage
    collection: it lives as long as the process, and a full collection walking it all would cost
    tens of milliseconds in the middle of a cycle."""
    gc.collect()
    gc.freeze()


def _assemble(cfg: Config, predictor: Predictor, ingest: Ingest, collision_sinks: list[Sink], *,
              mode: str, clock: Callable[[], float] | None = None) -> tuple[Daemon, LiveView | None]:
    """The daemon of `run` and `replay` with every sink and listener the config asks for."""
    view = LiveView(geo.Site.from_reference(cfg.reference), mode=mode) if cfg.web.port is not None else None
    sinks = [JsonlSink(cfg.alerts), LogSink(logging.getLogger("utm_predict.alerts")), *collision_sinks]
    if view is not None:
        sinks.append(view)
    daemon = Daemon(cfg, predictor, sinks, listeners=[view.publish] if view is not None else (),
                    ingest=ingest, clock=clock)
    card = daemon.cycle.card  # None for cv, and for a model refused for another site
    if card is not None:
        source = Path(cfg.checkpoint).name if cfg.checkpoint else f"{registry_entry(cfg.predictor).shipped} (shipped)"
        log.info("starting: the %s predictor from %s, its card's site %s", cfg.predictor, source,
                 card.site.describe())
    return daemon, view


def _listens_on_every_interface(url: str) -> bool:
    kind, _, rest = url.partition(":")
    return kind in ("udpin", "udp", "tcpin") and rest.rsplit(":", 1)[0] in ("0.0.0.0", "::", "")


def open_servers(cfg: Config, stats: Callable[[], Stats], view: LiveView | None,
                 lock: threading.Lock) -> list[WebServer]:
    """The live page (with /metrics beside it) and the metrics endpoint the config asks for;
    `stats` is read under `lock`."""
    servers = []
    try:
        if view is not None:
            servers.append(WebServer(stats, lock, cfg.web.bind, cfg.web.port, view=view))
        if cfg.metrics.port is not None and (cfg.metrics.port, cfg.metrics.bind) != (cfg.web.port, cfg.web.bind):
            servers.append(WebServer(stats, lock, cfg.metrics.bind, cfg.metrics.port))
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
    predictor, stop = _load(cfg)
    if predictor is None:
        return 0
    collision_sinks = collision.open_sinks(cfg.collision_output, cfg.alert_levels, None)
    daemon, view = _assemble(cfg, predictor, Ingest(cfg), collision_sinks, mode="replay")
    lock = threading.Lock()  # the page and /metrics read between messages
    servers = open_servers(cfg, daemon.stats, view, lock)
    try:
        replay(tlog_path, daemon, realtime=realtime, speed=speed, stop=stop.event, lock=lock)
    finally:
        with lock:
            daemon.finish()
        close_servers(servers)
    print(f"replay of {tlog_path}\n{daemon.stats().summary()}", file=sys.stderr if cfg.alerts == "-" else sys.stdout)
    return 0


def run_live(cfg: Config, record: str | Path | None = None) -> int:
    """Monitor the configured links; `record`: a folder to write every message received to (hourly tlogs)."""
    recorder = TlogRecorder(record) if record is not None else None
    predictor, stop = _load(cfg)
    if predictor is None:
        return 0
    ingest = Ingest(cfg, link_sources=Ingest.link_policy(cfg))
    source = MultiLinkSource(cfg.connect, ingest.rejects, links=cfg.links, caps=ingest.caps)
    try:
        collision_sinks = collision.open_sinks(cfg.collision_output, cfg.alert_levels, source)
        # Live, message time is receive time: an overrunning cycle skips what the clock has passed.
        daemon, view = _assemble(cfg, predictor, ingest, collision_sinks, mode="live",
                                 clock=source.now if source.live else None)
    except BaseException:
        source.close()
        raise
    for url in cfg.connect:
        if _listens_on_every_interface(url):
            log.warning("listening on every network interface (%s): anyone who can reach that port can send "
                        "traffic reports; prefer a loopback address behind a MAVLink router, or firewall it", url)
    # Held while a message is handled, so that the page and /metrics read between messages.
    lock = threading.Lock()
    servers: list[WebServer] = []
    last_status = wallclock.monotonic()
    messages_at_status = 0
    try:
        servers = open_servers(cfg, daemon.stats, view, lock)
        # Last: every link is bound and every server up, so nothing sent or asked after this line is lost.
        log.info("listening on %s with predictor %s", ", ".join(cfg.connect), daemon.cycle.predictor.name)
        for time, msg, link in source:
            if stop.event.is_set():
                break
            if recorder is not None and msg is not None:
                recorder.write(time, msg)
            with lock:
                daemon.handle(time, msg, link)
            elapsed = wallclock.monotonic() - last_status
            if elapsed >= STATUS_INTERVAL_S:
                with lock:
                    stats = daemon.stats()
                log.info("status: %s", stats.status_line((stats.messages_total - messages_at_status) / elapsed))
                last_status, messages_at_status = wallclock.monotonic(), stats.messages_total
    finally:
        close_servers(servers)
        source.close()
        daemon.finish()
        if recorder is not None:
            recorder.close()
    log.info("stopped\n%s", daemon.stats().summary())
    return 0
