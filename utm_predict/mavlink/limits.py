"""Input rate caps: no one link, and no one sender on it, may take more than its share.

Counted per second of message time, per input link and per MAVLink system id on
that link (an ADS-B receiver forwards everything it hears under one system id,
so its cap is set for a busy sky, a few hundred reports a second). What is
over a cap is skipped before it is decoded and counted ("rate cap: link",
"rate cap: sender"), so a flood from one sender costs little and cannot crowd
out the others or the cycle.
"""

from __future__ import annotations

import math


class RateCaps:
    def __init__(self, per_link_per_s: float, per_sender_per_s: float) -> None:
        self.per_link_per_s = per_link_per_s
        self.per_sender_per_s = per_sender_per_s
        self._second: float | None = None
        self._links: dict[int, int] = {}
        self._senders: dict[tuple[int, int], int] = {}

    def refusal(self, time: float, link: int, sender: int) -> str | None:
        """Count one message; the reason it is over a cap, or None."""
        second = math.floor(time)
        if second != self._second:
            self._second = second
            self._links.clear()
            self._senders.clear()
        link_count = self._links.get(link, 0) + 1
        sender_count = self._senders.get((link, sender), 0) + 1
        if sender_count > self.per_sender_per_s:
            return "rate cap: sender"
        if link_count > self.per_link_per_s:
            return "rate cap: link"
        self._links[link] = link_count
        self._senders[(link, sender)] = sender_count
        return None
