"""MAVLink input: a tlog file or live pymavlink links, as (message time, message).

The message time is the tlog timestamp when replaying and the receive time
when live; it is the daemon's only clock. A live source also yields
`(now, None)` ticks when no message has been yielded for `TICK_S`, so the
loop that consumes it can run its cycle and notice a shutdown request.
`MultiLinkSource` reads several live links at once, as (time, message, link).
"""

from __future__ import annotations

import abc
import contextlib
import logging
import math
import os
import queue
import sys
import threading
import time as clock
from collections.abc import Iterator, Mapping, Sequence
from itertools import chain, pairwise
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict.mavlink.signing import link_signing, refusal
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
# Reads (a datagram, or up to READ_BYTES of a stream) waiting for a daemon that
# has fallen behind, over all the links of a MultiLinkSource.
MAX_QUEUED_READS = 1024


def _print_to_stderr(*values, **kwargs) -> None:
    kwargs.setdefault("file", sys.stderr)
    print(*values, **kwargs)


# pymavlink reports a lost TCP peer and the like with print(): keep stdout for
# alerts. Swapping sys.stdout around each call instead is not safe with a
# reader thread per link (two overlapping swaps restore each other's).
mavutil.print = _print_to_stderr


class MessageSource(abc.ABC):
    """Iterable of (time, message), with message None for an idle tick (live only).

    `latest_time` is the latest message time yielded. Use as a context
    manager or call close().
    """

    live: bool = False

    def __init__(self, rejects: Rejects) -> None:
        self.rejects = rejects
        self.latest_time: float | None = None

    @abc.abstractmethod
    def __iter__(self) -> Iterator[tuple[float, mavlink.MAVLink_message | None]]: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> "MessageSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TlogSource(MessageSource):
    """Replays a tlog on its recorded timestamps, as fast as it is read.

    A record more than MAX_BACKSTEP_S behind the latest one yielded starts a
    new recording (two tlogs concatenated, a clock reset): it is logged,
    counted in `new_recordings`, and yielded with the ones after it. When the
    next record is back at the earlier time, it was a single corrupt
    timestamp instead, skipped as "time_backwards".
    """

    def __init__(self, path: str | Path, rejects: Rejects) -> None:
        super().__init__(rejects)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"tlog not found: {self.path}")
        self._records = read_tlog(self.path, rejects)
        self.new_recordings = 0

    def __iter__(self) -> Iterator[tuple[float, mavlink.MAVLink_message]]:
        # Each record with the one after it (None after the last), to tell a recording from a corrupt time.
        for number, ((time, msg), following) in enumerate(pairwise(chain(self._records, (None,))), 1):
            latest = self.latest_time
            if latest is not None and time < latest - MAX_BACKSTEP_S:
                if following is not None and following[0] >= latest - MAX_BACKSTEP_S:
                    self.rejects.add("time_backwards", f"{self.path.name} record {number}: {time:.3f} is "
                                                       f"{latest - time:.1f} s behind")
                    continue
                log.warning("tlog %s: message time jumps back %.1f s at record %d: a new recording starts; "
                            "tracks restart", self.path.name, latest - time, number)
                self.new_recordings += 1
                latest = None
            self.latest_time = time if latest is None else max(latest, time)
            yield time, msg

    def close(self) -> None:
        self._records.close()


class LinkSource(MessageSource):
    """A live pymavlink connection (UDP, TCP, serial), MAVLink 1 and 2.

    Bytes are parsed here rather than by the connection, so that every
    corrupt packet is counted ("crc", "bad_data") and none raises. A link
    that fails (a TCP peer gone, a serial adapter unplugged) is reopened
    every REOPEN_AFTER_S while ticks keep coming. A message more than
    MAX_BACKSTEP_S behind the latest one yielded is skipped as
    "time_backwards": a time far in the past would rewind every track and alert.

    MultiLinkSource reads it from a thread of its own (_read, reopening
    included) and parses what it read in the daemon's (_messages, counting).
    """

    live = True

    def __init__(self, url: str, rejects: Rejects, signing_key: bytes | None = None, require_signed: bool = False,
                 link_id: int = 0) -> None:
        """`signing_key`: the link's MAVLink 2 signing secret (`mavlink.signing`); None, no signing."""
        super().__init__(rejects)
        self.url = url
        self._closed = False
        self.signing_key = signing_key
        self.signing = None if signing_key is None else link_signing(signing_key, require_signed, link_id)
        # Times the connection was dropped: bytes read before and after a drop belong to different streams.
        self.drops = 0
        self._parser, self._parser_drops = self._new_parser(), 0
        # A COLLISION write from the daemon's thread must not iterate a UDP
        # listener's peers while the reader thread adds to them.
        self._io = threading.Lock()
        self._epoch = _receive_epoch()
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
            for msg in self._messages(data, self.drops):
                if self._in_order(now):
                    last_yield = now
                    yield now, msg
            if now - last_yield >= TICK_S and not self._closed:
                last_yield = now
                yield now, None

    def _in_order(self, time: float) -> bool:
        if self.latest_time is not None and time < self.latest_time - MAX_BACKSTEP_S:
            self.rejects.add("time_backwards", f"{time:.3f} is {self.latest_time - time:.1f} s behind")
            return False
        if self.latest_time is None or time > self.latest_time:
            self.latest_time = time
        return True

    def _messages(self, data: bytes, drops: int) -> list[mavlink.MAVLink_message]:
        """The intact messages in `data`, read after the link's `drops`-th drop; corrupt ones are counted."""
        if not data:
            return []
        if self._datagrams:
            # A datagram holds whole packets: what is left over is a broken
            # packet, and must not swallow the start of the next datagram.
            parser = self._new_parser()
            parsed = parser.parse_buffer(data) or []
            if parser.buf_len():
                self.rejects.add("bad_data", f"{parser.buf_len()} bytes of an incomplete packet in a datagram")
        else:
            if drops != self._parser_drops:
                # Bytes of the old connection cannot complete a packet of the new one.
                self._parser, self._parser_drops = self._new_parser(), drops
            parsed = self._parser.parse_buffer(data) or []
        messages = []
        for msg in parsed:
            if msg.get_type() != "BAD_DATA":
                messages.append(msg)
            elif self.signing is not None and msg.reason == "Invalid signature":
                self.rejects.add(refusal(msg.data, self.signing_key), self.url)
            else:
                self.rejects.add("crc" if "CRC" in msg.reason else "bad_data", msg.reason)
        return messages

    def _new_parser(self) -> mavlink.MAVLink:
        parser = _stream_parser()
        if self.signing is not None:
            parser.signing = self.signing  # one signing state: a replayed timestamp is caught across datagrams
        return parser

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
            with self._io:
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
        with self._io:
            if self._connection is not None:
                self._connection.write(packet)

    def _drop_connection(self) -> None:
        with self._io:
            connection, self._connection = self._connection, None
            self.drops += 1
        self._reopen_at = clock.monotonic() + REOPEN_AFTER_S
        if connection is not None:
            with contextlib.suppress(OSError):
                connection.close()

    def close(self) -> None:
        self._closed = True
        self._drop_connection()


def link_urls(connect: str | Sequence[str]) -> tuple[str, ...]:
    """The config's `connect` (one connection string, or several) as a tuple."""
    urls = (connect,) if isinstance(connect, str) else tuple(connect)
    if not urls:
        raise ValueError("connect: no MAVLink link given")
    return urls


class MultiLinkSource:
    """Live links read at once, as (time, message, link), `link` the 0-based index in `connect`.

    Messages come in arrival order, on one clock, their time never going
    back from one link to the next; ticks are (now, None, None), as from a
    LinkSource. One thread per link waits on it (and reopens it when it
    fails, so the other links keep going) and queues what it reads, stamped
    with the receive time; the iterating thread parses, so that every count
    in `rejects` is made on the daemon's thread. A daemon that falls behind
    finds at most `max_queued` reads waiting: the ones past that are dropped
    and counted as "input_overflow". write() sends on every link.

    `connect` may instead be a single tlog path, replayed on its recorded
    times as link 0. Use as a context manager or call close().
    """

    def __init__(self, connect: str | Sequence[str], rejects: Rejects, max_queued: int = MAX_QUEUED_READS,
                 links: Mapping | None = None) -> None:
        """`links`: connection string → its `config.Link` settings (signing); a link not in it is unsigned."""
        urls = link_urls(connect)
        links = links or {}
        self.rejects = rejects
        self.latest_time: float | None = None
        self.links: list[LinkSource] = []
        self._tlog: TlogSource | None = None
        self._closed = False
        self._epoch = _receive_epoch()
        self._inbox: queue.Queue[tuple[float, int, int, bytes]] = queue.Queue(max_queued)
        # Reads dropped on a full inbox, per link: each written by its reader thread alone.
        self._dropped = [0] * len(urls)
        self._dropped_counted = [0] * len(urls)
        self._readers: list[threading.Thread] = []
        if any(_is_log_file(url) for url in urls):
            if len(urls) > 1:
                raise ValueError(f"a tlog can only be the one link of a run, not one of {len(urls)}: {', '.join(urls)}")
            self._tlog = TlogSource(urls[0], rejects)
            return
        try:
            for index, url in enumerate(urls):
                settings = links.get(url)
                self.links.append(LinkSource(url, rejects, getattr(settings, "signing_key", None),
                                             getattr(settings, "require_signed", False), link_id=index))
        except ValueError:
            self.close()
            raise
        for index in range(len(urls)):
            reader = threading.Thread(target=self._read_link, args=(index,), name=f"mavlink-link-{index}", daemon=True)
            reader.start()
            self._readers.append(reader)

    @property
    def live(self) -> bool:
        return self._tlog is None

    def now(self) -> float:
        return self._epoch + clock.monotonic()

    def __iter__(self) -> Iterator[tuple[float, mavlink.MAVLink_message | None, int | None]]:
        if self._tlog is not None:
            for time, msg in self._tlog:
                yield time, msg, 0
            return
        last_yield = self.now()
        while not self._closed:
            try:
                received, index, drops, data = self._inbox.get(timeout=max(0.0, last_yield + TICK_S - self.now()))
            except queue.Empty:
                pass
            else:
                # Readers stamp and queue independently, and a tick may pass a queued read: never go back.
                time = received if self.latest_time is None else max(received, self.latest_time)
                for msg in self.links[index]._messages(data, drops):
                    self.latest_time = last_yield = time
                    yield time, msg, index
            self._count_dropped()
            now = self.now()
            if now - last_yield >= TICK_S and not self._closed:
                self.latest_time = last_yield = now
                yield now, None, None

    def _read_link(self, index: int) -> None:
        link = self.links[index]
        while not self._closed:
            data = link._read()
            if data:
                try:
                    self._inbox.put_nowait((self.now(), index, link.drops, data))
                except queue.Full:
                    self._dropped[index] += 1

    def _count_dropped(self) -> None:
        for index, dropped in enumerate(self._dropped):
            new = dropped - self._dropped_counted[index]
            if new:
                self._dropped_counted[index] = dropped
                self.rejects.add("input_overflow", f"{self.links[index].url}: the daemon fell behind")
                self.rejects.counts["input_overflow"] += new - 1  # add() counted the first

    def write(self, packet: bytes) -> None:
        """Write `packet` on every link (see LinkSource.write)."""
        for link in self.links:
            link.write(packet)

    def close(self) -> None:
        self._closed = True
        if self._tlog is not None:
            self._tlog.close()
        for link in self.links:
            link.close()
        # A reader wakes within TICK_S; one stuck reopening a link (a TCP connect) is a daemon thread, left behind.
        deadline = clock.monotonic() + 2 * TICK_S
        for reader in self._readers:
            reader.join(max(0.0, deadline - clock.monotonic()))

    def __enter__(self) -> "MultiLinkSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _receive_epoch() -> float:
    """Receive times are this plus the monotonic clock: one wall-clock reading, so that a system
    clock stepped back (NTP, an operator) does not make every later message look an hour old."""
    return clock.time() - clock.monotonic()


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
        # One TCP attempt (retries=0): pymavlink would otherwise sleep and retry.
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
