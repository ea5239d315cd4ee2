"""The `alerts` command: the alert stream → one JSON-lines file, as `run --alerts` writes it.

A durable pull consumer. The lines of each fetched batch are written, flushed and fsynced once,
and only then is the batch acked (the consumer acks all up to its last message), so a crash loses
nothing and one fsync carries a batch, not a line. A restart makes the consumer afresh from the
message after the last one acked, so that the file keeps the stream's order. What a crash wrote
but never acked comes again: those lines are the first ones redelivered, and the file's tail
ends with them, so the lines redelivered that the tail already holds, in order, are not written
again.

`--until-ended`: done once the consumer has nothing left and every cell of the cells bucket has
its END marker as the last message on its alert subject (a worker sends it after a recording's
last alert), read from the stream itself, so that a restart needs no state of its own.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
from pathlib import Path

from nats.errors import NoServersError, TimeoutError as NatsTimeout
from nats.js.api import AckPolicy, ConsumerConfig, DeliverPolicy
from nats.js.errors import NoKeysError, NotFoundError

from utm_predict.cluster import bus, wire
from utm_predict.config import Cluster

log = logging.getLogger("utm_predict.cluster.alerts")

DEFAULT_DURABLE = "alerts-file"
FETCH_BATCH = 256
FETCH_WAIT_S = 1.0
# A message not acked within this is delivered again (this consumer died while writing it).
ACK_WAIT_S = 30.0
# Read from the end of the file for its last batch of lines: far more than a batch of alert lines.
TAIL_BYTES = 1 << 20


class AlertFile:
    """The file, appended a batch at a time; it knows its tail to recognise lines delivered again."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._tail = _tail_lines(self.path)  # what a crash may have written unacked; emptied once passed
        self._expected: list[str] = []
        self.file = self.path.open("a", encoding="utf-8")
        self.written = 0
        self.skipped = 0

    def add(self, line: str) -> None:
        """One line, written at the next `sync`, unless it is the tail's next redelivered line."""
        if self._is_redelivered(line):
            return
        self.file.write(line + "\n")
        self.written += 1

    def sync(self) -> None:
        """Every line added is on disk."""
        self.file.flush()
        os.fsync(self.file.fileno())

    def _is_redelivered(self, line: str) -> bool:
        if self._tail is not None:  # the first line after opening: where the tail holds it, the rest of the
            tail, self._tail = self._tail, None  # tail after it is what comes next
            if line in tail:
                at = len(tail) - 1 - tail[::-1].index(line)
                self._expected = tail[at + 1:]
                return True
            return False
        if self._expected and line == self._expected[0]:
            self._expected.pop(0)
            return True
        self._expected = []
        return False

    def close(self) -> None:
        self.file.close()


def alert_line(payload: bytes) -> str | None:
    """The payload as one line, or None where it is not one JSON object on one line (anyone who can
    publish can send it)."""
    try:
        text = payload.decode("utf-8").strip()
        value = json.loads(text)
    except ValueError:  # UnicodeDecodeError is one
        return None
    return text if isinstance(value, dict) and "\n" not in text else None


def run(settings: Cluster, nats_url: str, out: str, durable: str = DEFAULT_DURABLE, until_ended: bool = False) -> int:
    return asyncio.run(_consume(settings, nats_url, out, durable, until_ended))


async def _consume(settings: Cluster, nats_url: str, out: str, durable: str, until_ended: bool) -> int:
    try:
        client, js = await bus.connect(nats_url, f"utm-alerts-{durable}")
    except (OSError, NoServersError) as exc:
        raise ValueError(f"cannot reach the NATS server at {nats_url}: {exc or type(exc).__name__}") from None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    alerts = AlertFile(out)
    try:
        cells, _, _ = await bus.ensure(js, settings)
        config = await _consumer_config(js, durable)
        subscription = await js.pull_subscribe(wire.alert_subject("*"), durable=durable, stream=wire.ALERT_STREAM,
                                               config=config)
        log.info("writing the alerts of %s to %s (consumer %s)", nats_url, out, durable)
        ended: set[str] = set()
        while not stop.is_set():
            try:
                messages = await subscription.fetch(FETCH_BATCH, timeout=FETCH_WAIT_S)
            except NatsTimeout:
                messages = []
            for msg in messages:
                if msg.headers and wire.END_HEADER in msg.headers:
                    ended.add(msg.subject.removeprefix(wire.alert_subject("")))
                    continue
                line = alert_line(msg.data)
                if line is None:
                    if not alerts.skipped:
                        log.warning("skipping a message on %s that is not one JSON object (%d bytes; further "
                                    "ones are only counted)", msg.subject, len(msg.data))
                    alerts.skipped += 1
                else:
                    alerts.add(line)
            if messages:
                alerts.sync()
                await messages[-1].ack_sync()  # acks the whole batch: the consumer acks all up to it
            if until_ended and not messages and await _all_ended(js, cells, subscription, durable, ended):
                break
    finally:
        alerts.close()
        # Every line written was acked and confirmed: nothing is left to drain, and draining a pull
        # subscription waits out its timeout.
        await client.close()
    log.info("stopped: %d lines written to %s, %d messages skipped as not one JSON object",
             alerts.written, out, alerts.skipped)
    return 0


async def _consumer_config(js, durable: str) -> ConsumerConfig:
    """The consumer, made afresh from the message after the last one acked: the messages an earlier
    run fetched but did not ack come again at once and in stream order, not after their ack wait
    behind newer ones, so that the file keeps the stream's order across a crash."""
    start = None
    try:
        info = await js.consumer_info(wire.ALERT_STREAM, durable)
    except NotFoundError:
        pass
    else:
        start = info.ack_floor.stream_seq + 1
        await js.delete_consumer(wire.ALERT_STREAM, durable)
    return ConsumerConfig(durable_name=durable, ack_policy=AckPolicy.ALL, ack_wait=ACK_WAIT_S,
                          deliver_policy=DeliverPolicy.ALL if start is None else DeliverPolicy.BY_START_SEQUENCE,
                          opt_start_seq=start, filter_subject=wire.alert_subject("*"), max_ack_pending=FETCH_BATCH)


async def _all_ended(js, cells, subscription, durable: str, ended: set[str]) -> bool:
    """Whether nothing is left for the consumer and every cell's last alert message is its END marker."""
    info = await js.consumer_info(wire.ALERT_STREAM, durable)
    if info.num_pending or info.num_ack_pending:
        return False
    try:
        every = set(await cells.keys())
    except NoKeysError:
        return False  # no cell yet: the gateway has not started
    for cell in every - ended:
        try:
            last = await js.get_last_msg(wire.ALERT_STREAM, wire.alert_subject(cell))
        except NotFoundError:
            return False
        if not (last.headers and wire.END_HEADER in last.headers):
            return False
        ended.add(cell)  # ended before a restart: its marker was acked then
    return True


def _tail_lines(path: Path) -> list[str] | None:
    """The file's last whole lines (up to a batch's worth); a line cut short by a crash while writing
    it is cut off (its message was not acked, so it comes again). None for no file or an empty one."""
    if not path.is_file():
        return None
    with path.open("rb+") as file:
        size = file.seek(0, os.SEEK_END)
        start = max(0, size - TAIL_BYTES)
        file.seek(start)
        tail = file.read()
        if tail and not tail.endswith(b"\n"):
            cut = start + tail.rfind(b"\n") + 1
            log.warning("%s ends in a line cut short; it is removed and written again", path)
            file.truncate(cut)
            tail = tail[:cut - start]
    lines = [line.decode("utf-8", "replace") for line in tail.split(b"\n")[:-1]]
    if start > 0:
        lines = lines[1:]  # the first may be the end of a longer line
    return lines[-FETCH_BATCH:] or None
