"""The `gateway` command: MAVLink links (or a recording) → the input stream, by airspace cell.

The links are read as `run` reads them (the same sources, signing, link policy, rate caps and
rejects), on a thread of their own, since a MAVLink source blocks; each accepted frame is routed
there (`routing`) and handed to the asyncio loop, which publishes it to JetStream. Live, a link
is never held up by the server: when the hand-over queue is full the frame is dropped and counted.
A recording instead waits for the server, and ends with an END envelope to every cell it reached.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import threading
import time as wallclock
from collections import Counter, deque
from collections.abc import Iterable

from nats.errors import NoServersError
from nats.js.errors import KeyWrongLastSequenceError

from utm_predict.cluster import bus, wire
from utm_predict.cluster.routing import Routed, Router
from utm_predict.config import Config
from utm_predict.ingest import Ingest
from utm_predict.mavlink.limits import RateCaps
from utm_predict.mavlink.source import MultiLinkSource, TlogSource
from utm_predict.rejects import Rejects

log = logging.getLogger("utm_predict.cluster.gateway")

STATUS_INTERVAL_S = 10.0
# Messages' routings waiting for the loop: a second or more of a busy link at the rate caps.
MAX_HANDED_OVER = 16384
# How long the last acknowledgements of a recording may take before the command gives up.
ACK_TIMEOUT_S = 60.0
_DONE = None  # put on the queue once the reader has no more
DRAIN_NOTICE = 256  # routings drained between two notices to a waiting recording reader


class Publisher:
    """Envelopes onto `utm.in.<cell>`, a cell's first one also into the cells bucket and announced."""

    def __init__(self, client, js, cells_bucket) -> None:
        self.client, self.js, self.cells_bucket = client, js, cells_bucket
        self.per_cell: Counter[str] = Counter()
        self.failed = 0
        self._pending: set[asyncio.Future] = set()

    @property
    def published(self) -> int:
        return self.per_cell.total()

    async def send(self, routed: Routed) -> None:
        payload = wire.encode(routed.envelope)
        for cell in routed.cells:
            if cell not in self.per_cell:
                await self._new_cell(cell, routed.envelope.time)
            # Bounded by the JetStream context's window of unacknowledged publishes.
            future = await self.js.publish_async(wire.in_subject(cell), payload)
            self._pending.add(future)
            future.add_done_callback(self._acked)
            self.per_cell[cell] += 1

    def _acked(self, future: asyncio.Future) -> None:
        self._pending.discard(future)
        if future.cancelled() or future.exception() is not None:
            if not self.failed:
                log.error("a publish was not acknowledged (%s); further ones are only counted",
                          "cancelled" if future.cancelled() else future.exception())
            self.failed += 1

    async def _new_cell(self, cell: str, time: float) -> None:
        try:
            await self.cells_bucket.create(cell, json.dumps({"first_time": time}).encode())
        except KeyWrongLastSequenceError:
            pass  # published to before (an earlier run, another gateway): its first time stays
        await self.client.publish(wire.NEW_CELL_SUBJECT, cell.encode())
        log.info("first message in cell %s", cell)

    async def settle(self, timeout_s: float = ACK_TIMEOUT_S) -> bool:
        """Wait for every publish to be acknowledged; False when some were not within `timeout_s`."""
        if self._pending:
            await asyncio.wait(set(self._pending), timeout=timeout_s)
        await self.client.flush()
        return not self._pending and not self.failed


class _Reader:
    """The thread reading a source: routes each message and hands the routings to the loop.

    The hand-over is a deque that the loop drains whole: the reader wakes the loop only when no
    wake-up is pending, so under load one wake-up carries hundreds of frames instead of each frame
    paying its own trip between the threads."""

    def __init__(self, loop: asyncio.AbstractEventLoop, router: Router, live: bool) -> None:
        self.loop, self.router, self.live = loop, router, live
        self.stop = threading.Event()
        self.messages = 0
        self.dropped = 0
        self.last_time: float | None = None
        self.finished = False  # the source ended (a recording read to its end), not stopped
        self.pending: deque[Routed | None] = deque()
        self.ready = asyncio.Event()  # set on the loop's thread when there is something to drain
        self.room = threading.Condition()  # a recording's reader waits on it for the loop to drain
        self._wake_pending = False

    def feed(self, items: Iterable[tuple[float, object, int | None]], speed: float | None = None) -> None:
        started = first = None
        try:
            for time, msg, link in items:
                if self.stop.is_set():
                    break
                if speed is not None:
                    if first is None:
                        first, started = time, wallclock.monotonic()
                    delay = started + (time - first) / speed - wallclock.monotonic()
                    if delay > 0 and self.stop.wait(delay):
                        break
                routed = self.router.ticks(time)
                if msg is not None:
                    self.messages += 1
                    self.last_time = time
                    routed += self.router.route(time, msg, link or 0)
                if routed:
                    self._hand_over(routed)
            else:
                self.finished = True
        finally:
            self.pending.append(_DONE)  # never dropped: the loop waits for it
            self._wake()

    def _hand_over(self, routed: list[Routed]) -> None:
        if len(self.pending) >= MAX_HANDED_OVER:
            if self.live:  # a link is never held up by the server
                if not self.dropped:
                    log.warning("the NATS server is slower than the links: frames are dropped (counted)")
                self.dropped += 1
                return
            with self.room:  # a recording waits for the server
                self.room.wait_for(lambda: len(self.pending) < MAX_HANDED_OVER // 2 or self.stop.is_set())
        self.pending.extend(routed)
        self._wake()

    def _wake(self) -> None:
        if not self._wake_pending:
            self._wake_pending = True
            self.loop.call_soon_threadsafe(self._woken)

    def _woken(self) -> None:
        self._wake_pending = False
        self.ready.set()

    def drained_some(self) -> None:
        """Called by the loop as it drains: a waiting recording reader may go on."""
        if not self.live:
            with self.room:
                self.room.notify_all()


def run(cfg: Config, nats_url: str, tlog: str | None = None, speed: float | None = None) -> int:
    """Publish the config's links (or the recording `tlog`, at `speed` times its pace or as fast as
    the server takes it) until stopped (or the recording ends)."""
    if speed is not None and not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"--speed must be positive, got {speed}")
    rejects = Rejects()
    caps = RateCaps(cfg.rate_caps.per_link_per_s, cfg.rate_caps.per_sender_per_s)
    if tlog is not None:
        source = TlogSource(tlog, rejects, caps)
        if not source.holds_mavlink():
            source.close()
            raise ValueError(f"no MAVLink in {tlog}")
        router = Router(cfg, rejects)
    else:
        source = MultiLinkSource(cfg.connect, rejects, links=cfg.links, caps=caps)
        router = Router(cfg, rejects, Ingest.link_policy(cfg))
    try:
        return asyncio.run(_run(cfg, nats_url, source, router, speed))
    finally:
        source.close()


async def _run(cfg: Config, nats_url: str, source: TlogSource | MultiLinkSource, router: Router,
               speed: float | None) -> int:
    try:
        client, js = await bus.connect(nats_url, "utm-gateway")
    except (OSError, NoServersError) as exc:
        raise ValueError(f"cannot reach the NATS server at {nats_url}: {exc or type(exc).__name__}") from None
    try:
        cells_bucket, _, _ = await bus.ensure(js, cfg.cluster)
        publisher = Publisher(client, js, cells_bucket)
        loop = asyncio.get_running_loop()
        live = isinstance(source, MultiLinkSource)
        reader = _Reader(loop, router, live)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, reader.stop.set)
        items = source if live else ((time, msg, 0) for time, msg in source)
        thread = threading.Thread(target=reader.feed, args=(items, speed), name="gateway-reader", daemon=True)
        thread.start()
        if live:
            log.info("listening on %s, publishing to %s", ", ".join(cfg.connect), nats_url)
        status = asyncio.create_task(_status_lines(reader, publisher, router))
        try:
            done = False
            while not done:
                await reader.ready.wait()
                reader.ready.clear()
                sent = 0
                while reader.pending and not done:
                    item = reader.pending.popleft()
                    if item is _DONE:
                        done = True
                    else:
                        await publisher.send(item)
                        sent += 1
                        if sent % DRAIN_NOTICE == 0:
                            reader.drained_some()
                reader.drained_some()
        finally:
            status.cancel()
            reader.stop.set()
        if not live and reader.finished and reader.last_time is not None:
            end = wire.Envelope(wire.Kind.END, reader.last_time)
            await publisher.send(Routed(tuple(sorted(publisher.per_cell)), end))
        settled = await publisher.settle()
    finally:
        await client.drain()
    log.info("stopped: %s", _status(reader, publisher, router))
    return 0 if settled else 1


async def _status_lines(reader: _Reader, publisher: Publisher, router: Router) -> None:
    while True:
        await asyncio.sleep(STATUS_INTERVAL_S)
        log.info("status: %s", _status(reader, publisher, router))


def _status(reader: _Reader, publisher: Publisher, router: Router) -> str:
    busiest = ", ".join(f"{cell} {n}" for cell, n in publisher.per_cell.most_common(5))
    rejects = dict(router.rejects.counts)  # one copy: the reader thread counts on meanwhile
    reasons = ", ".join(f"{reason} {n}" for reason, n in sorted(rejects.items()))
    return (f"messages in {reader.messages}, published {publisher.published} to {len(publisher.per_cell)} cells"
            f"{f' ({busiest})' if busiest else ''}, rejects {sum(rejects.values())}"
            f"{f' ({reasons})' if reasons else ''}, "
            f"senders without a position {len(router.waiting)}, dropped {reader.dropped}, "
            f"unacknowledged {publisher.failed}")
