"""MAVLink packets cut out of received bytes by their header alone, before any decoding.

A read (a datagram, or a chunk of a stream) is split into whole packets by
the lengths in their headers, the way pymavlink's parser frames them, so that
the rate caps and signing can judge each packet by its sender (the system id
in the header) for a few byte reads, and only what they let through is
decoded. Header layouts:

    MAVLink 1: 0xFE, len, seq, sysid, compid, msgid, payload, crc(2)
    MAVLink 2: 0xFD, len, incompat, compat, seq, sysid, compid, msgid(3), payload, crc(2),
               signature(13) when incompat & 1: link id, 48-bit timestamp, 6-byte signature
"""

from __future__ import annotations

import re

from pymavlink.dialects.v20 import ardupilotmega as mavlink

V1 = 0xFE
V2 = 0xFD
SIGNED = 0x01
HEADER_V1 = 6
HEADER_V2 = 10
CRC_BYTES = 2
SIGNATURE_BLOCK = 13
_MAGIC = re.compile(rb"[\xfd\xfe]")


def split(data: bytes) -> tuple[list[bytes], list[tuple[str, str]], int]:
    """(whole packets, (reason, detail) for each stretch that is none, where an unfinished last packet starts).

    A run of bytes before a packet start is one "bad_data"; so is a MAVLink 2
    header with incompatibility flags this side does not know (its length
    still frames it, as in pymavlink). The last offset is len(data) when
    nothing is left over.
    """
    frames: list[bytes] = []
    bad: list[tuple[str, str]] = []
    pos, size = 0, len(data)
    while pos < size:
        magic = data[pos]
        if magic == V2:
            if size - pos < 3:
                break
            flags = data[pos + 2]
            end = pos + HEADER_V2 + CRC_BYTES + data[pos + 1] + (SIGNATURE_BLOCK if flags & SIGNED else 0)
            if end > size:
                break
            if flags & ~SIGNED:
                bad.append(("bad_data", f"unknown incompat_flags 0x{flags:02x}"))
            else:
                frames.append(data[pos:end])
            pos = end
        elif magic == V1:
            if size - pos < 3:
                break
            end = pos + HEADER_V1 + CRC_BYTES + data[pos + 1]
            if end > size:
                break
            frames.append(data[pos:end])
            pos = end
        else:
            found = _MAGIC.search(data, pos)
            start = size if found is None else found.start()
            bad.append(("bad_data", f"{start - pos} bytes before a packet start"))
            pos = start
    return frames, bad, pos


def sender(frame: bytes) -> int:
    """The system id in a packet's header."""
    return frame[5] if frame[0] == V2 else frame[3]


def component(frame: bytes) -> int:
    """The component id in a packet's header."""
    return frame[6] if frame[0] == V2 else frame[4]


def signed(frame: bytes) -> bool:
    return frame[0] == V2 and bool(frame[2] & SIGNED)


def damaged(frame: bytes) -> bool:
    """Whether a packet fails its checksum; False for a message id the dialect lacks (nothing to check it with)."""
    if frame[0] == V2:
        msg_id = int.from_bytes(frame[7:10], "little")
        end = len(frame) - CRC_BYTES - (SIGNATURE_BLOCK if frame[2] & SIGNED else 0)
    else:
        msg_id, end = frame[5], len(frame) - CRC_BYTES
    kind = mavlink.mavlink_map.get(msg_id)
    if kind is None:
        return False
    return mavlink.x25crc(frame[1:end] + bytes((kind.crc_extra,))).crc != int.from_bytes(frame[end:end + 2], "little")
