"""MAVLink input: a tlog file or a live pymavlink link, as (message time, message).

The message time is the tlog timestamp when replaying and the receive time
when live; it is the daemon's only clock. A live source also yields
`(now, None)` ticks when no message has been yielded for `TICK_S`, so the
loop that consumes it can run its cycle and notice a shutdown request.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import math
import os
import sys
import time as clock
from collections.abc import Iterator
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict.mavlink.tlog import MAX_BACKSTEP_S, read_tlog
from utm_predict.rejects import Rejects

log = logging.getLogger(__name__)

TICK_S = 0.5
REOPEN_AFTER_S = 1.0
READ_BYTES = 65536
# A udpin link sends (COLLISION output) to the senders heard within PEER_TIMEOUT_S,
# and remembers at most MAX_UDP_PEERS of them.
PEER_TIMEOUT_S = 30.0
MAX_UDP_PEERS = 64


class MessageSource(abc.ABC):
    """Iterable of (time, message), with message None for an idle tick (live only).

    A message whose time is more than MAX_BACKSTEP_S behind the latest one
    yielded is skipped as "time_backwards": a time far in the past would
    rewind every track and alert. Use as a context manager or call close().
    """

    live: bool = False

    def __init__(self, rejects: Rejects) -> None:
        self.rejects = rejects
        self.latest_time: float | None = None

    def _in_order(self, time: float) -> bool:
        if self.latest_time is not None and time < self.latest_time - MAX_BACKSTEP_S:
            self.rejects.add("time_backwards", f"{time:.3f} is {self.latest_time - time:.1f} s behind")
            return False
        if self.latest_time is None or time > self.latest_time:
            self.latest_time = time
        return True

    @abc.abstractmethod
    def __iter__(self) -> Iterator[tuple[float, mavlink.MAVLink_message | None]]: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> "MessageSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TlogSource(MessageSource):
    """Replays a tlog on its recorded timestamps, as fast as it is read."""

    def __init__(self, path: str | Path, rejects: Rejects) -> None:
        super().__init__(rejects)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"tlog not found: {self.path}")
        self._records = read_tlog(self.path, rejects)

    def __iter__(self) -> Iterator[tuple[float, mavlink.MAVLink_message]]:
        for time, msg in self._records:
            if self._in_order(time):
                yield time, msg

    def close(self) -> None:
        self._records.close()


class LinkSource(MessageSource):
    """A live pymavlink connection (UDP, TCP, serial), MAVLink 1 and 2.

    Bytes are parsed here rather than by the connection, so that every
    corrupt packet is counted ("crc", "bad_data") and none raises. A link
    that fails (a TCP peer gone, a serial adapter unplugged) is reopened
    every REOPEN_AFTER_S while ticks keep coming.
    """

    live = True

    def __init__(self, url: str, rejects: Rejects) -> None:
        super().__init__(rejects)
        self.url = url
        self._closed = False
        self._parser = _stream_parser()
        # Receive times come from one wall-clock reading advanced by the
        # monotonic clock: a system clock stepped back (NTP, an operator)
        # would otherwise make every later message look an hour old.
        self._epoch = clock.time() - clock.monotonic()
        self._connection = _connect(url)
        self._datagrams = isinstance(self._connection, (mavutil.mavudp, mavutil.mavmcast))
        self._reopen_at = 0.0

    def now(self) -> float:
        return self._epoch + clock.monotonic()

    def __iter__(self) -> Iterator[tuple[float, mavlink.MAVLink_message | None]]:
        last_yield = self.now()
        while not self._closed:
            data = self._read()
            now = self.now()
            for msg in self._parse(data):
                if msg.get_type() == "BAD_DATA":
                    self.rejects.add("crc" if "CRC" in msg.reason else "bad_data", msg.reason)
                elif self._in_order(now):
                    last_yield = now
                    yield now, msg
            if now - last_yield >= TICK_S and not self._closed:
                last_yield = now
                yield now, None

    def _parse(self, data: bytes) -> list:
        if not data:
            return []
        if not self._datagrams:
            return self._parser.parse_buffer(data) or []
        # A datagram holds whole packets: what is left over is a broken
        # packet, and must not swallow the start of the next datagram.
        parser = _stream_parser()
        messages = parser.parse_buffer(data) or []
        if parser.buf_len():
            self.rejects.add("bad_data", f"{parser.buf_len()} bytes of an incomplete packet in a datagram")
        return messages

    def _read(self) -> bytes:
        """Bytes received within TICK_S, possibly none."""
        connection = self._connection
        if connection is None:
            clock.sleep(TICK_S)
            if clock.monotonic() >= self._reopen_at and not self._closed:
                self._reopen_at = clock.monotonic() + REOPEN_AFTER_S
                with contextlib.suppress(ValueError):
                    self._connection = _connect(self.url)
            return b""
        try:
            if not connection.select(TICK_S):
                return b""
            # pymavlink reports a lost TCP peer with print(): keep stdout for alerts.
            with contextlib.redirect_stdout(sys.stderr):
                data = connection.recv(READ_BYTES)
            _forget_old_peers(connection)
        except (OSError, ValueError) as exc:
            data, reason = b"", str(exc)
        else:
            # Readable yet empty: the peer closed the stream or the device went away.
            reason = "" if data else "end of stream"
        if reason and not self._closed:
            log.warning("MAVLink link %s failed (%s); reopening every %.0f s", self.url, reason, REOPEN_AFTER_S)
            self._drop_connection()
        return bytes(data)

    def write(self, packet: bytes) -> None:
        """Write `packet` on the link (to its UDP peers of the last PEER_TIMEOUT_S); dropped while it is down."""
        connection = self._connection
        if connection is not None:
            connection.write(packet)

    def _drop_connection(self) -> None:
        connection, self._connection = self._connection, None
        self._parser = _stream_parser()  # bytes of the old link cannot complete a packet of the new one
        self._reopen_at = clock.monotonic() + REOPEN_AFTER_S
        if connection is not None:
            with contextlib.suppress(OSError):
                connection.close()

    def close(self) -> None:
        self._closed = True
        self._drop_connection()


def _forget_old_peers(connection) -> None:
    """Keep a UDP listener's senders to the MAX_UDP_PEERS heard most recently.

    pymavlink remembers every sender address of a udpin link forever (it
    sends to all of them); datagrams from ever new addresses would grow it
    without bound.
    """
    peers = getattr(connection, "clients", None)
    if not peers or len(peers) <= MAX_UDP_PEERS:
        return
    heard = connection.clients_last_alive
    keep = set(sorted(peers, key=lambda a: heard.get(a, 0.0))[-MAX_UDP_PEERS:])
    for address in peers - keep:
        heard.pop(address, None)
    connection.clients = keep


def _stream_parser() -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    # Corrupt packets come back as BAD_DATA messages instead of exceptions.
    parser.robust_parsing = True
    return parser


def _connect(url: str):
    device, baud = url, 115200
    head, comma, tail = url.rpartition(",")
    if comma and tail.isdigit():
        device, baud = head, int(tail)
    try:
        # One TCP attempt (retries=0): pymavlink would otherwise sleep and retry, printing to stdout.
        with contextlib.redirect_stdout(sys.stderr):
            return mavutil.mavlink_connection(device, baud=baud, source_system=255, source_component=0,
                                              autoreconnect=False, retries=0, udp_timeout=PEER_TIMEOUT_S)
    except (OSError, ValueError, ImportError) as exc:
        raise ValueError(f"cannot open MAVLink connection {url!r}: {exc}") from None


def _is_log_file(url: str) -> bool:
    return url.lower().endswith((".tlog", ".tlog.raw")) or os.path.isfile(url)


def open_source(url: str, rejects: Rejects) -> MessageSource:
    """A tlog path, or any pymavlink connection string: udpin:HOST:PORT, udpout:HOST:PORT,
    tcp:HOST:PORT, tcpin:HOST:PORT, or a serial device as DEVICE or DEVICE,BAUD."""
    if _is_log_file(url):
        return TlogSource(url, rejects)
    return LinkSource(url, rejects)


def feed(tlog_path: str | Path, to_url: str, speed: float = 1.0) -> int:
    """Send a tlog's packets to a MAVLink link; return how many were sent.

    Packets go out at the recorded pace divided by `speed`; `speed` <= 0 or
    infinite sends as fast as possible. Corrupt records are skipped and counted.
    """
    paced = math.isfinite(speed) and speed > 0
    sent = 0
    with TlogSource(tlog_path, Rejects()) as source:
        connection = _connect(to_url)
        try:
            first_time = start = None
            for time, msg in source:
                if paced:
                    if first_time is None:
                        first_time, start = time, clock.monotonic()
                    delay = start + (time - first_time) / speed - clock.monotonic()
                    if delay > 0:
                        clock.sleep(delay)
                connection.write(msg.get_msgbuf())
                sent += 1
        finally:
            connection.close()
    return sent
