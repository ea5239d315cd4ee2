"""Counting and logging of skipped input, shared by every stage.

Each reason is logged once at WARNING with its first example, then only
counted, so a flood of bad packets cannot flood the log.
"""

from __future__ import annotations

import logging
from collections import Counter

log = logging.getLogger("utm_predict.rejects")


class Rejects:
    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def add(self, reason: str, detail: str = "") -> None:
        if reason not in self.counts:
            log.warning("skipping input: %s%s (further ones are only counted)", reason, f" ({detail})" if detail else "")
        self.counts[reason] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())
