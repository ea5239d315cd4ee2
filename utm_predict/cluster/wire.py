"""What travels on NATS between the gateway, the workers and the alert consumer: names and envelopes.

Input: one JetStream stream, `UTM_IN`, subject `utm.in.<cell>`; each message is one envelope, a
MAVLink frame as it was accepted with its arrival (or recorded) time and input link number, or a
marker with only a time: a tick (live message time goes on while a cell is quiet) or the end of a
recording. Output: the stream `UTM_ALERTS`, subject `utm.alerts.<cell>`, each message one line of
the alerts file with a message id that JetStream deduplicates on.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

DEFAULT_URL = "nats://127.0.0.1:4222"

IN_STREAM = "UTM_IN"
ALERT_STREAM = "UTM_ALERTS"
CELLS_BUCKET = "utm_cells"  # every cell the gateway has published to → when it first did
LEASES_BUCKET = "utm_leases"  # cell → the worker holding it; lapses unless renewed
PROGRESS_BUCKET = "utm_progress"  # cell → the last cycle whose alert events were all published
NEW_CELL_SUBJECT = "utm.cells.new"
WORKER_QUEUE = "utm-workers"


# On a message of the alert stream: not an alert line but the end of a recording in that cell
# (its value: the recording's last message time). The alert consumer writes no line for it.
END_HEADER = "Utm-End"
# The key JetStream deduplicates alert events on: the same event of the same pair at the same
# second in the same cell, whichever worker publishes it.
MSG_ID_HEADER = "Nats-Msg-Id"


def in_subject(cell: str) -> str:
    return f"utm.in.{cell}"


def alert_subject(cell: str) -> str:
    return f"utm.alerts.{cell}"


class Kind(IntEnum):
    FRAME = 0
    TICK = 1
    END = 2


_HEADER = struct.Struct("<BdH")


@dataclass(frozen=True)
class Envelope:
    kind: Kind
    time: float  # message time, Unix s
    link: int = 0
    frame: bytes = b""  # the MAVLink frame's bytes, signature included


def encode(envelope: Envelope) -> bytes:
    return _HEADER.pack(envelope.kind, envelope.time, envelope.link) + envelope.frame


def decode(payload: bytes) -> Envelope:
    """An envelope, or ValueError for a payload that is none (anyone who can publish can send one)."""
    if len(payload) < _HEADER.size:
        raise ValueError(f"envelope of {len(payload)} bytes, shorter than its {_HEADER.size}-byte header")
    kind, time, link = _HEADER.unpack_from(payload)
    try:
        kind = Kind(kind)
    except ValueError:
        raise ValueError(f"envelope of unknown kind {kind}") from None
    if time != time or abs(time) > 1e11:
        raise ValueError(f"envelope time {time} is not a Unix time")
    return Envelope(kind, time, link, bytes(payload[_HEADER.size:]))
