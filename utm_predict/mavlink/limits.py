"""Input rate caps: no one link, and no one sender on it, may take more than its share.

Counted per second of message time (the receive time live, the record time in
a tlog), per input link and per MAVLink system id on that link (an ADS-B
receiver forwards everything it hears under one system id, so its cap is set
for a busy sky, a few hundred reports a second). A live link applies them on
its reading thread to each packet's header, before the packet is queued or
decoded, so a flood costs the flooder its packets and little else, and cannot
crowd out the others or the cycle. The excess is counted as "rate cap: link"
or "rate cap: sender"; a sender over its own cap does not use up the link's.
"""

from __future__ import annotations

import math

from utm_predict.mavlink.tlog import MAX_BACKSTEP_S


class LinkCaps:
    """The counts of one link in the current second, kept by the one thread that reads it."""

    __slots__ = ("per_link_per_s", "per_sender_per_s", "_second", "_count", "_senders")

    def __init__(self, per_link_per_s: float, per_sender_per_s: float) -> None:
        self.per_link_per_s = per_link_per_s
        self.per_sender_per_s = per_sender_per_s
        self._second: float | None = None
        self._count = 0
        self._senders: dict[int, int] = {}

    def refusal(self, time: float, sender: int) -> str | None:
        """Count one packet of system id `sender` at `time`; the reason it is over a cap, or None."""
        second = math.floor(time)
        if second != self._second:
            # Records of a tlog's links interleave a little out of order: only a new recording
            # (far back) or the next second starts the counts again.
            if self._second is None or second > self._second or second < self._second - MAX_BACKSTEP_S:
                self._second, self._count = second, 0
                self._senders.clear()
        sender_count = self._senders.get(sender, 0) + 1
        if sender_count > self.per_sender_per_s:
            return "rate cap: sender"
        if self._count >= self.per_link_per_s:
            return "rate cap: link"
        self._count += 1
        self._senders[sender] = sender_count
        return None


class RateCaps:
    """The caps of every link, by link number (0-based, as in `connect`; a tlog is link 0)."""

    def __init__(self, per_link_per_s: float, per_sender_per_s: float) -> None:
        self.per_link_per_s = per_link_per_s
        self.per_sender_per_s = per_sender_per_s
        self._links: dict[int, LinkCaps] = {}

    def link(self, link: int) -> LinkCaps:
        """The counts of link `link`: hand each to its reading thread (created here, on the caller's)."""
        caps = self._links.get(link)
        if caps is None:
            caps = self._links[link] = LinkCaps(self.per_link_per_s, self.per_sender_per_s)
        return caps

    def refusal(self, time: float, link: int, sender: int) -> str | None:
        """Count one message of system id `sender` on link `link` at `time`; the reason it is over a cap, or None."""
        return self.link(link).refusal(time, sender)
