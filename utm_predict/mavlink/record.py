"""`run --record DIR`: every MAVLink message received, written to hourly tlogs that `replay` reads.

A file holds one UTC hour of receive time and is named after it
(`20260101T1300Z.tlog`); a file of that name already there (a restart within
the hour) gets a numbered sibling (`20260101T1300Z_1.tlog`, after it in name
order), so nothing recorded is ever overwritten.
Each record is written to the file as it arrives (no buffer to lose on a
SIGTERM or a crash). Several links are merged into one file on arrival time
(the tlog format has no link number).

A write that fails (a full disk, a removed folder) is logged once and
counted; recording pauses and is tried again RETRY_AFTER_S later, while the
daemon goes on monitoring.
"""

from __future__ import annotations

import logging
import math
import time as wallclock
from pathlib import Path

from utm_predict.mavlink.tlog import TlogWriter

log = logging.getLogger(__name__)

ROTATE_S = 3600.0
RETRY_AFTER_S = 60.0


class TlogRecorder:
    def __init__(self, directory: str | Path, rotate_s: float = ROTATE_S) -> None:
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"cannot create the recording folder {self.directory}: {exc.strerror}") from None
        if not self.directory.is_dir():
            raise ValueError(f"--record {self.directory} is not a folder")
        self.rotate_s = rotate_s
        self.files: list[Path] = []  # every file opened, in order
        self.records = 0
        self.failed_writes = 0
        self._writer: TlogWriter | None = None
        self._period: int | None = None
        self._paused_until = -math.inf

    def write(self, time: float, msg) -> None:
        """Record one message received at Unix time `time`."""
        if time < self._paused_until:
            self.failed_writes += 1
            return
        try:
            period = math.floor(time / self.rotate_s)
            if self._writer is None or period != self._period:
                self._open(period)
            self._writer.write(msg, time)
            self.records += 1
        except OSError as exc:
            self._fail(time, exc)

    def _open(self, period: int) -> None:
        self._close_writer()
        stamp = wallclock.strftime("%Y%m%dT%H%MZ", wallclock.gmtime(period * self.rotate_s))
        path = self.directory / f"{stamp}.tlog"
        number = 1
        while path.exists():
            path = self.directory / f"{stamp}_{number}.tlog"
            number += 1
        self._writer = TlogWriter(path, buffered=False)
        self._period = period
        self.files.append(path)
        log.info("recording to %s", path)

    def _fail(self, time: float, exc: OSError) -> None:
        self.failed_writes += 1
        log.error("recording paused for %.0f s: cannot write to %s (%s); monitoring goes on",
                  RETRY_AFTER_S, self.directory, exc.strerror or exc)
        self._paused_until = time + RETRY_AFTER_S
        try:
            self._close_writer()
        except OSError:
            self._writer = None

    def _close_writer(self) -> None:
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def close(self) -> None:
        try:
            self._close_writer()
        except OSError as exc:
            self.failed_writes += 1
            log.error("the last records could not be written to %s: %s", self.directory, exc.strerror or exc)
        if self.files:
            log.info("recorded %d messages in %d file(s) under %s", self.records, len(self.files), self.directory)
