"""The one replay driver: a tlog's messages, on their message time, into a consumer.

`replay`, `plot`, alert scoring, training on recordings and the benchmarks all read a
recording through it, so each sees the messages exactly as the daemon does: opened
with the consumer's own rejects and rate caps, in file order, each once.
"""

from __future__ import annotations

import threading
import time as wallclock
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from utm_predict.ingest import Ingest
from utm_predict.mavlink.source import open_source


class Consumer(Protocol):
    """What a recording is fed to: the daemon, or training's row builder."""

    ingest: Ingest

    def handle(self, time: float, msg, link: int | None = 0) -> None: ...


@dataclass(frozen=True, kw_only=True)
class Replayed:
    """What a replay fed: messages, and the message times of the first and last (None if none)."""

    messages: int
    first_time: float | None
    last_time: float | None


def replay(tlog: str | Path, consumer: Consumer, *, realtime: bool = False, speed: float = 1.0,
           stop: threading.Event | None = None, lock: threading.Lock | None = None) -> Replayed:
    """Feed every message of `tlog` to `consumer`.

    realtime: at the recorded pace times `speed` (else as fast as the consumer takes them).
    stop:     set (by a signal) to end early, between messages.
    lock:     held while each message is handled, so that servers read the consumer between messages.
    """
    if not speed > 0:
        raise ValueError(f"--speed must be positive, got {speed}")
    guard = lock if lock is not None else nullcontext()
    pause = stop if stop is not None else threading.Event()
    first_time = first_wall = last_time = None
    count = 0
    with open_source(str(tlog), consumer.ingest.rejects, caps=consumer.ingest.caps) as source:
        for time, msg in source:
            if stop is not None and stop.is_set():
                break
            if first_time is None:
                first_time, first_wall = time, wallclock.monotonic()
            if realtime:
                delay = (time - first_time) / speed - (wallclock.monotonic() - first_wall)
                if delay > 0:
                    pause.wait(delay)
            with guard:
                consumer.handle(time, msg)
            count, last_time = count + 1, time
    return Replayed(messages=count, first_time=first_time, last_time=last_time)
