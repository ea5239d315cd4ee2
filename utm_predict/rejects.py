"""Counting and logging of skipped input, shared by every stage.

Each reason is logged once at WARNING with its first example, then only
counted, so a flood of bad packets cannot flood the log. Every reason is
listed in `REASONS`, by the stage that gives it (the README's table is this
list): a reason not listed is a programming error and raises.
"""

from __future__ import annotations

import logging
from collections import Counter

log = logging.getLogger("utm_predict.rejects")

REASONS: dict[str, tuple[str, ...]] = {
    "link, tlog": ("crc", "bad_data", "truncated", "time_jump", "time_backwards", "input_overflow",
                   "kernel receive buffer overflow"),
    "signing (`links`)": ("unsigned packet", "bad signature", "signature replayed", "signature from the future"),
    "who may report": ("source not allowed on link", "rate cap: link", "rate cap: sender", "rate cap: new ids"),
    "decoding": ("unknown_message_type", "wind_out_of_range", "adsb_icao_out_of_range", "adsb_icao_zero",
                 "adsb_report_too_old", "adsb_coords_not_valid", "adsb_altitude_not_valid", "non_finite_value",
                 "latitude_out_of_range", "longitude_out_of_range", "null_island", "altitude_out_of_range",
                 "altitude_below_field", "speed_out_of_range", "outside_site_area"),
    "Remote ID": ("remote_id_id_type_none", "remote_id_id_type_unknown", "remote_id_uas_id_empty",
                  "remote_id_uas_id_not_printable", "remote_id_no_basic_id", "remote_id_position_unknown",
                  "remote_id_altitude_unknown", "remote_id_non_finite_value", "remote_id_latitude_out_of_range",
                  "remote_id_longitude_out_of_range", "remote_id_altitude_out_of_range",
                  "remote_id_height_out_of_range", "remote_id_speed_out_of_range", "remote_id_climb_out_of_range",
                  "remote_id_direction_out_of_range", "remote_id_timestamp_out_of_range",
                  "remote_id_system_failure"),
    "tracking": ("non-finite or malformed report", "duplicate report", "out-of-order report", "implausible jump",
                 "off-track report", "track table full", "track table full: lower-priority track dropped"),
    "any message": ("internal error",),
}
_LISTED = frozenset(reason for reasons in REASONS.values() for reason in reasons)


class Rejects:
    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def add(self, reason: str, detail: str = "", n: int = 1) -> None:
        """Count `n` skipped inputs for `reason`; the first of a reason is logged with `detail`."""
        if reason not in _LISTED:
            raise ValueError(f"reject reason {reason!r} is not listed in rejects.REASONS")
        if reason not in self.counts:
            log.warning("skipping input: %s%s (further ones are only counted)", reason, f" ({detail})" if detail else "")
        self.counts[reason] += n

    @property
    def total(self) -> int:
        return sum(self.counts.values())
