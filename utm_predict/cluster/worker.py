"""The worker: takes airspace cells by lease and runs the Ingest and Cycle stages of each.

Cells by lease. A worker joins the queue group `wire.WORKER_QUEUE` on `wire.NEW_CELL_SUBJECT`, so
one worker hears each new cell first, and every second scans the cells bucket for cells nobody
leases (the key absent from the leases bucket: never leased, or lapsed). It takes one with a
create, which fails while anyone holds it, after waiting `SPREAD_S` for each cell it holds or is
already trying: the idle workers win, and the cells spread. It renews each lease every second with
an update on the revision it last wrote; an update that fails means the lease lapsed and another
worker may hold it now, so the cell is dropped at once. A killed worker's leases lapse after
`cluster.lease_s`, and the others take its cells at their next scan. A stopped worker deletes its
leases, so they are taken at once.

One engine per cell. A held cell has its own `Daemon` (its own Ingest and Cycle; the predictor is
loaded once per worker and shared) and its own MAVLink parser, fed in order from the cell's input
subject by an ordered JetStream consumer, on message time as `replay` is. A frame is handed to the
daemon with its time and link; a tick advances its clock; the end of a recording finishes it and
puts an end marker on the cell's alert subject. An envelope or frame that cannot be read is skipped
and counted. The engines run on one thread of their own, so that a long cycle never delays a
lease renewal.

Each pair's events are published by exactly one cell. A cell's engine sees every aircraft in its
halo, so several engines see a pair and run its alert lifecycle alike. An alert episode (raised
to cleared) is owned by the cell holding the midpoint of its two aircraft at the cycle it is
raised (`Cells.owner`), and keeps that owner for the whole episode: every engine that sees the
pair computes the same owner from the same positions, and only the owner's engine publishes. If,
during the episode, the owner's halo no longer holds both aircraft (`Cells.holds`, judged by
whoever still sees them), the episode passes to the cell of their midpoint then. A `cleared` whose
aircraft have no position any more (lost, or the recording ended) keeps the episode's owner. An
identity-conflict notice is owned by the cell holding the first aircraft's position. Every message
carries a message id made of what the event is (cell, event, level, pair, time), not of the
alert_id, so two engines or two workers publishing one event make one message: JetStream drops
the second within its duplicate window.

Takeover without loss or duplicates. Once every event of a cycle is published and acknowledged,
the engine puts the cycle's time in the progress bucket. A worker that takes a cell with a
progress key (another worker had it) rebuilds the tracks from the input of the last
`cluster.rebuild_s` and publishes no event of a cycle at or before that time: those were
published. Later events go out with the same message ids as the earlier worker's, so the ones it
published before it died are dropped as duplicates. A cell with no progress key is read from the
start of its stream.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime
import json
import logging
import os
import signal
import socket
import struct
import time as wallclock
from collections.abc import Callable
from dataclasses import dataclass

import h3
import nats
import nats.errors
import numpy as np
from nats.js import JetStreamContext
from nats.js.api import ConsumerConfig, DeliverPolicy
from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError, NoKeysError
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import geo
from utm_predict.alerts import AlertEvent, Sink
from utm_predict.cluster import bus, wire
from utm_predict.cluster.cells import Cells
from utm_predict.config import Config
from utm_predict.core import AircraftId
from utm_predict.cycle import CycleResult
from utm_predict.daemon import Daemon, _load
from utm_predict.predict.base import Predictor
from utm_predict.stats import Stats

log = logging.getLogger("utm_predict.cluster.worker")

SCAN_S = 1.0  # cells scanned and leases renewed this often
SPREAD_S = 0.3  # a worker waits this long per cell it holds before trying another
STATUS_INTERVAL_S = 10.0
# Envelopes handed to a cell's engine at once, and waiting for it: the consumer stops delivering
# (flow control) while an engine is that far behind.
BATCH_MESSAGES = 256
QUEUED_MESSAGES = 4096
# NATS failures a worker rides out (a reconnect, a slow ack): the operation is retried later.
NATS_ERRORS = (nats.errors.Error, asyncio.TimeoutError)
UNREADABLE_FRAME = (mavlink.MAVError, struct.error, IndexError, ValueError)


def message_id(cell: str, event: str, level: str, aircraft: tuple[str, ...] | list[str], time: float) -> str:
    """The deduplication key of one published record: the same from every engine and worker."""
    return f"{cell}|{event}|{level}|{','.join(aircraft)}|{time!r}"


@dataclass(frozen=True)
class Outgoing:
    """One message for the alert stream, and the message time it belongs to (its cycle's)."""

    subject: str
    payload: bytes
    headers: dict[str, str]
    time: float
    end: bool = False  # the end marker of a recording, published whatever the progress


@dataclass
class Counts:
    """The worker's figures, over every cell it has held."""

    messages: int = 0
    skipped: int = 0  # envelopes or frames that could not be read
    cycles: int = 0
    published: int = 0
    suppressed: int = 0  # events of cycles the cell's previous worker had published
    publish_failures: int = 0

    def line(self, held: int) -> str:
        return (f"cells held {held}, messages {self.messages}, skipped {self.skipped}, cycles {self.cycles}, "
                f"events published {self.published}, suppressed during rebuild {self.suppressed}, "
                f"publish failures {self.publish_failures}")


Pair = tuple[AircraftId, AircraftId]


class CellPublisher(Sink):
    """Of one cell engine's alert events and notices, those its cell owns, as `Outgoing` messages.

    A sink (every event, and the notices) and a cycle listener (the positions of each cycle):
    the events of a cycle are placed when the cycle's result comes, with its positions; the few
    emitted between cycles (a recording that ended) by `settle`, with none."""

    def __init__(self, cell: str, cells: Cells, frame: geo.LocalFrame, counts: Counts,
                 position_of: Callable[[AircraftId], np.ndarray | None]) -> None:
        """position_of: an aircraft's ENU position now, None when it is not tracked."""
        self.cell = cell
        self.cells = cells
        self.frame = frame
        self.counts = counts
        self.position_of = position_of
        self.owners: dict[Pair, str] = {}  # every open episode this engine sees → its owner cell
        self.outbox: list[Outgoing] = []
        self.last_cycle: float | None = None
        self._emitted: list[AlertEvent] = []

    def emit(self, event: AlertEvent) -> None:
        self._emitted.append(event)

    def notice(self, record: dict) -> None:
        aircraft = [str(a) for a in record.get("aircraft", ())]
        owner = self.cell
        if aircraft:
            try:
                position = self.position_of(AircraftId.from_text(aircraft[0]))
            except ValueError:  # a Remote ID whose text form reads back as another id
                position = None
            if position is not None:
                lat, lon, _ = self.frame.to_wgs84(position)
                owner = self.cells.home(float(lat), float(lon))
        if owner == self.cell:
            key = message_id(owner, str(record.get("event")), "", aircraft, float(record["time"]))
            self.outbox.append(Outgoing(wire.alert_subject(owner), json.dumps(record).encode(),
                                        {wire.MSG_ID_HEADER: key}, float(record["time"])))

    def __call__(self, result: CycleResult, stats: Stats) -> None:
        in_cycle = {id(event) for event in result.events}
        self._place([e for e in self._emitted if id(e) not in in_cycle], {})
        self._emitted.clear()
        positions = self._positions(result)
        self._hand_over(positions)
        self._place(result.events, positions)
        self.last_cycle = result.time
        self.counts.cycles += 1

    def settle(self) -> None:
        """Place the events emitted since the last cycle (none have positions)."""
        self._place(self._emitted, {})
        self._emitted.clear()

    def end(self, time: float) -> None:
        """The end marker of a recording in this cell."""
        headers = {wire.END_HEADER: repr(time), wire.MSG_ID_HEADER: message_id(self.cell, "end", "", (), time)}
        self.outbox.append(Outgoing(wire.alert_subject(self.cell), b"", headers, time, end=True))

    def take(self) -> tuple[list[Outgoing], float | None]:
        """The messages to publish since the last take, and the last cycle's time."""
        outbox, self.outbox = self.outbox, []
        return outbox, self.last_cycle

    def _positions(self, result: CycleResult) -> dict[AircraftId, tuple[float, float]]:
        """(lat, lon) of the aircraft of this cycle's events and of the open episodes."""
        prediction = result.prediction
        wanted = {a for event in result.events for a in event.aircraft} | {a for pair in self.owners for a in pair}
        if prediction is None or not wanted:
            return {}
        rows = [i for i, a in enumerate(prediction.ids) if a in wanted]
        if not rows:
            return {}
        lat, lon, _ = self.frame.to_wgs84(prediction.positions_m[rows])
        return {prediction.ids[i]: (float(la), float(lo))
                for i, la, lo in zip(rows, np.atleast_1d(lat), np.atleast_1d(lon))}

    def _hand_over(self, positions: dict[AircraftId, tuple[float, float]]) -> None:
        for pair, owner in self.owners.items():
            a, b = positions.get(pair[0]), positions.get(pair[1])
            if a is not None and b is not None and not (self.cells.holds(owner, *a) and self.cells.holds(owner, *b)):
                self.owners[pair] = self.cells.owner(*a, *b)

    def _place(self, events: list[AlertEvent], positions: dict[AircraftId, tuple[float, float]]) -> None:
        for event in events:
            pair = event.aircraft
            owner = self.owners.get(pair)
            a, b = positions.get(pair[0]), positions.get(pair[1])
            if (event.event == "raised" or owner is None) and a is not None and b is not None:
                owner = self.cells.owner(*a, *b)
            # An episode this engine saw no raise of, with no positions either: its own cell is all it knows.
            owner = self.cell if owner is None else owner
            if event.event == "cleared":
                self.owners.pop(pair, None)
            else:
                self.owners[pair] = owner
            if owner == self.cell:
                key = message_id(owner, event.event, event.level, tuple(str(x) for x in pair), event.time)
                self.outbox.append(Outgoing(wire.alert_subject(owner), event.to_json().encode(),
                                            {wire.MSG_ID_HEADER: key}, event.time))


class CellEngine:
    """One held cell: its daemon, its MAVLink parser and its publisher. `feed` runs on the
    worker's engine thread only."""

    def __init__(self, cell: str, cfg: Config, predictor: Predictor, cells: Cells, counts: Counts,
                 resume_after: float | None) -> None:
        """resume_after: the progress time of the cell's previous worker (None: the cell is new)."""
        self.cell = cell
        self.counts = counts
        self.resume_after = resume_after
        frame = geo.Site.from_reference(cfg.reference).local_frame()
        self.publisher = CellPublisher(cell, cells, frame, counts, self._position_of)
        self.daemon = Daemon(cfg, predictor, [self.publisher], listeners=[self.publisher])
        self._parser = mavlink.MAVLink(None)
        self._skips = 0

    def _position_of(self, aircraft: AircraftId) -> np.ndarray | None:
        track = self.daemon.tracks.track(aircraft)
        return None if track is None else track.position

    def feed(self, payloads: list[bytes]) -> tuple[list[Outgoing], float | None]:
        """Hand envelopes to the daemon in order; the messages to publish and the last cycle's time."""
        for payload in payloads:
            self.counts.messages += 1
            try:
                envelope = wire.decode(payload)
            except ValueError as exc:
                self._skip(str(exc))
                continue
            if envelope.kind is wire.Kind.FRAME:
                try:
                    msg = self._parser.decode(bytearray(envelope.frame))
                except UNREADABLE_FRAME as exc:
                    self._skip(f"frame of {len(envelope.frame)} bytes is no MAVLink message: {exc}")
                    continue
                self.daemon.handle(envelope.time, msg, envelope.link)
            elif envelope.kind is wire.Kind.TICK:
                self.daemon.handle(envelope.time, None, None)
            else:
                self.daemon.finish()
                self.publisher.settle()
                self.publisher.end(envelope.time)
            self.publisher.settle()
        return self.publisher.take()

    def _skip(self, reason: str) -> None:
        self.counts.skipped += 1
        self._skips += 1
        if self._skips == 1:  # one line per cell: a flood of them must not flood the log
            log.warning("cell %s: skipped an unreadable envelope (%s); further ones are only counted", self.cell,
                        reason)


@dataclass
class Held:
    """A cell this worker leases: the lease's revision, its engine, and what feeds the engine."""

    revision: int
    engine: CellEngine
    queue: asyncio.Queue[bytes]
    subscription: JetStreamContext.PushSubscription | None = None
    task: asyncio.Task | None = None


class Worker:
    """Cells by lease, one engine each, their events to the alert stream (see the module's text)."""

    def __init__(self, cfg: Config, predictor: Predictor, name: str) -> None:
        self.cfg = cfg
        self.predictor = predictor
        self.name = name
        self.cells = Cells.from_config(cfg)
        self.counts = Counts()
        self.held: dict[str, Held] = {}
        self.trying: set[str] = set()
        self._ignored: set[str] = set()
        self.lease_value = json.dumps({"worker": name}).encode()
        # One thread for every engine: the predictor is shared, and the event loop stays free to renew leases.
        self._engines = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="cell-engines")
        self._tasks: set[asyncio.Task] = set()

    async def run(self, url: str, stop: asyncio.Event) -> None:
        # The client retries a server that is down for ever: a stop asked meanwhile ends the wait.
        connecting, stopping = asyncio.create_task(bus.connect(url, self.name)), asyncio.create_task(stop.wait())
        await asyncio.wait((connecting, stopping), return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not connecting.done():
            connecting.cancel()
            log.info("stopped before reaching %s", url)
            return
        client, self.js = connecting.result()
        try:
            self.cells_kv, self.leases, self.progress = await bus.ensure(self.js, self.cfg.cluster)
            await client.subscribe(wire.NEW_CELL_SUBJECT, queue=wire.WORKER_QUEUE, cb=self._new_cell)
            log.info("worker %s ready on %s", self.name, url)
            last_status = wallclock.monotonic()
            while not stop.is_set():
                await self._renew()
                await self._scan()
                if wallclock.monotonic() - last_status >= STATUS_INTERVAL_S:
                    last_status = wallclock.monotonic()
                    log.info("status: %s", self.counts.line(len(self.held)))
                try:
                    await asyncio.wait_for(stop.wait(), SCAN_S)
                except asyncio.TimeoutError:
                    pass
        finally:
            for task in list(self._tasks):
                task.cancel()
            for cell in list(self.held):
                await self._drop(cell, release=True)
            self._engines.shutdown(wait=False, cancel_futures=True)
            try:
                await client.drain()
            except NATS_ERRORS:
                await client.close()
        log.info("stopped: %s", self.counts.line(0))

    async def _new_cell(self, msg) -> None:
        self._try_later(msg.data.decode(errors="replace"))

    async def _scan(self) -> None:
        try:
            known = await self.cells_kv.keys()
        except NoKeysError:
            return
        except NATS_ERRORS as exc:
            log.warning("scanning the cells: %s", exc)
            return
        try:
            leased = set(await self.leases.keys())
        except NoKeysError:
            leased = set()
        except NATS_ERRORS as exc:
            log.warning("scanning the leases: %s", exc)
            return
        for cell in sorted(known):
            if cell not in leased:
                self._try_later(cell)

    def _try_later(self, cell: str) -> None:
        if cell in self.held or cell in self.trying:
            return
        if not (h3.is_valid_cell(cell) and h3.get_resolution(cell) == self.cells.resolution):
            if cell not in self._ignored:  # the scan finds it again every second: said once
                self._ignored.add(cell)
                log.warning("ignoring %r: no cell of this airspace", cell[:40])
            return
        delay = SPREAD_S * (len(self.held) + len(self.trying))
        self.trying.add(cell)
        task = asyncio.create_task(self._take(cell, delay))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _take(self, cell: str, delay: float) -> None:
        try:
            await asyncio.sleep(delay)
            try:
                revision = await self.leases.create(cell, self.lease_value)
            except KeyWrongLastSequenceError:
                return  # someone holds it
            except NATS_ERRORS as exc:
                log.warning("cell %s: could not take its lease: %s", cell, exc)
                return
            try:
                entry = await self.progress.get(cell)
                resume_after = float(json.loads(entry.value)["time"])
            except KeyNotFoundError:
                resume_after = None
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("cell %s: unreadable progress (%s); reading its input from the start", cell, exc)
                resume_after = None
            await self._start(cell, revision, resume_after)
        except NATS_ERRORS as exc:
            log.warning("cell %s: could not start it: %s", cell, exc)
            await self._drop(cell, release=True)
        finally:
            self.trying.discard(cell)

    async def _start(self, cell: str, revision: int, resume_after: float | None) -> None:
        engine = CellEngine(cell, self.cfg, self.predictor, self.cells, self.counts, resume_after)
        held = Held(revision, engine, asyncio.Queue(QUEUED_MESSAGES))
        self.held[cell] = held
        if resume_after is None:
            config = ConsumerConfig(deliver_policy=DeliverPolicy.ALL)
            log.info("took cell %s: reading its input from the start", cell)
        else:
            start = datetime.datetime.fromtimestamp(wallclock.time() - self.cfg.cluster.rebuild_s,
                                                    tz=datetime.timezone.utc)
            config = ConsumerConfig(deliver_policy=DeliverPolicy.BY_START_TIME, opt_start_time=start)
            log.info("took cell %s: rebuilding from its last %.0f s of input, publishing after %.1f", cell,
                     self.cfg.cluster.rebuild_s, resume_after)

        async def deliver(msg) -> None:
            await held.queue.put(msg.data)

        held.task = asyncio.create_task(self._feed(cell, held))
        held.subscription = await self.js.subscribe(wire.in_subject(cell), stream=wire.IN_STREAM, cb=deliver,
                                                    ordered_consumer=True, config=config)

    async def _feed(self, cell: str, held: Held) -> None:
        loop = asyncio.get_running_loop()
        try:
            while True:
                payloads = [await held.queue.get()]
                while len(payloads) < BATCH_MESSAGES and not held.queue.empty():
                    payloads.append(held.queue.get_nowait())
                outgoing, last_cycle = await loop.run_in_executor(self._engines, held.engine.feed, payloads)
                await self._publish(cell, held.engine, outgoing, last_cycle)
        except asyncio.CancelledError:
            raise
        except Exception:
            # A defect, not an input: stop this cell here and let the lease go to another worker.
            log.exception("cell %s: its engine failed; releasing it", cell)
            asyncio.create_task(self._drop(cell, release=True))

    async def _publish(self, cell: str, engine: CellEngine, outgoing: list[Outgoing], last_cycle: float | None) -> None:
        failed = False
        resume_after = engine.resume_after
        for item in outgoing:
            if resume_after is not None and item.time <= resume_after and not item.end:
                self.counts.suppressed += 1
                continue
            try:
                await self.js.publish(item.subject, item.payload, headers=item.headers)
            except NATS_ERRORS as exc:
                failed = True
                self.counts.publish_failures += 1
                log.warning("cell %s: publishing an alert event failed: %s", cell, exc)
            else:
                self.counts.published += 1
        # Progress only moves forward, and only past cycles whose every event is acknowledged.
        if failed or last_cycle is None or (resume_after is not None and last_cycle <= resume_after):
            return
        try:
            await self.progress.put(cell, json.dumps({"time": last_cycle, "worker": self.name}).encode())
        except NATS_ERRORS as exc:
            log.warning("cell %s: recording its progress failed: %s", cell, exc)

    async def _renew(self) -> None:
        for cell, held in list(self.held.items()):
            try:
                held.revision = await self.leases.update(cell, self.lease_value, last=held.revision)
            except KeyWrongLastSequenceError:
                log.warning("cell %s: its lease lapsed (another worker may hold it); dropping it", cell)
                await self._drop(cell, release=False)
            except NATS_ERRORS as exc:
                log.warning("cell %s: renewing its lease failed (%s); retrying", cell, exc)

    async def _drop(self, cell: str, release: bool) -> None:
        held = self.held.pop(cell, None)
        if held is None:
            return
        if held.task is not None:
            held.task.cancel()
        if held.subscription is not None:
            try:
                await held.subscription.unsubscribe()
            except NATS_ERRORS:
                pass  # the connection is gone: so is the subscription
        if release:
            try:
                await self.leases.delete(cell, last=held.revision)
            except NATS_ERRORS as exc:
                log.warning("cell %s: releasing its lease failed (%s); it lapses by itself", cell, exc)
        log.info("dropped cell %s", cell)


def default_name() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def run(cfg: Config, url: str = wire.DEFAULT_URL, name: str | None = None) -> int:
    """`utm-predict worker`: until SIGINT or SIGTERM."""
    predictor, stopped = _load(cfg)
    if predictor is None:
        return 0
    worker = Worker(cfg, predictor, name or default_name())

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if stopped.event.is_set():
            return
        await worker.run(url, stop)

    asyncio.run(main())
    return 0
