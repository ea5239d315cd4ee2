"""Telemetry logs (.tlog) and building MAVLink packets from SI values.

A tlog is a sequence of records, each an 8-byte big-endian count of
microseconds since the Unix epoch followed by one raw MAVLink 1 or 2 packet,
the format written by MAVProxy, QGroundControl and Mission Planner.
"""

from __future__ import annotations

import math
import mmap
import os
import re
import struct
from collections.abc import Iterator
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict.rejects import Rejects

TIMESTAMP_BYTES = 8
# Message time may step back this far (records from several links interleave);
# more is a jump that the reader and the sources treat as corrupt.
MAX_BACKSTEP_S = 5.0
_MAGIC = re.compile(rb"[\xfd\xfe]")


class TlogWriter:
    """Writes (time, packet) records to a new tlog; usable as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")

    def write(self, packet, time: float) -> None:
        """`packet`: raw MAVLink bytes, or a message parsed from a link or a tlog; `time`: Unix s."""
        raw = packet if isinstance(packet, (bytes, bytearray, memoryview)) else packet.get_msgbuf()
        self._file.write(struct.pack(">Q", round(time * 1e6)) + bytes(raw))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_tlog(path: str | Path, rejects: Rejects) -> Iterator[tuple[float, mavlink.MAVLink_message]]:
    """Yield (time, message) for every intact record of a tlog, in file order.

    Corrupt records are counted in `rejects` ("crc", "bad_data") and reading
    resumes at the next intact record; a last record cut short ends the file
    after counting "truncated". A record whose time leaps more than
    MAX_BACKSTEP_S ahead of the latest is skipped as "time_jump" when the
    intact record after it is back at the earlier time: its timestamp is
    corrupt, and one time far in the future would make every later record
    look old. Backward steps are the caller's to judge.
    """
    with open(path, "rb") as file:
        if os.fstat(file.fileno()).st_size == 0:
            return
        with mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield from _records(data, rejects, str(path))


def _records(data: mmap.mmap, rejects: Rejects, name: str) -> Iterator[tuple[float, mavlink.MAVLink_message]]:
    parser = mavlink.MAVLink(None)
    pos, latest = 0, None
    while pos < len(data):
        time, msg, error, record_end = _record_at(data, pos, parser)
        if msg is not None and _is_unknown(msg) and not _framed(data, record_end, parser):
            msg, error = None, "bad_data"
        if msg is None:
            resume = _resync(data, pos + 1, parser)
            # A record that seemed to run past the end of the file had a corrupt length.
            rejects.add("bad_data" if error == "truncated" and resume is not None else error, f"{name} at byte {pos}")
            if resume is None:
                return
            pos = resume
            continue
        if (latest is None or time > latest + MAX_BACKSTEP_S) and _contradicted(data, record_end, parser, time):
            rejects.add("time_jump", f"{name} at byte {pos}: {time:.3f}")
        else:
            yield time, msg
            latest = time if latest is None else max(latest, time)
        pos = record_end


def _record_at(data: mmap.mmap, pos: int, parser: mavlink.MAVLink):
    """(time, message, error reason, end offset) of the record at `pos`; message None on error."""
    start = pos + TIMESTAMP_BYTES
    if len(data) < start + 3:
        return 0.0, None, "truncated", 0
    magic, payload_len, flags = data[start], data[start + 1], data[start + 2]
    if magic == mavlink.PROTOCOL_MARKER_V1:
        length = mavlink.HEADER_LEN_V1 + payload_len + 2
    elif magic == mavlink.PROTOCOL_MARKER_V2:
        if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return 0.0, None, "bad_data", 0
        signed = flags & mavlink.MAVLINK_IFLAG_SIGNED
        length = mavlink.HEADER_LEN_V2 + payload_len + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    else:
        return 0.0, None, "bad_data", 0
    end = start + length
    if end > len(data):
        return 0.0, None, "truncated", 0
    try:
        msg = parser.decode(bytearray(data[start:end]))
    except (mavlink.MAVError, struct.error) as exc:
        return 0.0, None, "crc" if "CRC" in str(exc) else "bad_data", 0
    return int.from_bytes(data[pos:start], "big") * 1e-6, msg, "", end


def _is_unknown(msg: mavlink.MAVLink_message) -> bool:
    return msg.get_type().startswith("UNKNOWN_")


def _framed(data: mmap.mmap, end: int, parser: mavlink.MAVLink) -> bool:
    """Whether a record ending at `end` is followed by the end of the file or by another record.

    A message id missing from the dialect has no CRC to check, so a corrupt
    id or length would go unnoticed and swallow the records after it; the
    next record starting exactly at `end` shows the framing was right.
    """
    _, msg, error, _ = _record_at(data, end, parser)
    return end == len(data) or msg is not None or error == "truncated"


def _contradicted(data: mmap.mmap, end: int, parser: mavlink.MAVLink, time: float) -> bool:
    """Whether the next intact record from `end` on is more than MAX_BACKSTEP_S before `time`."""
    next_time, msg, _, _ = _record_at(data, end, parser)
    if msg is None:
        resume = _resync(data, end + 1, parser)
        if resume is None:
            return False
        next_time, msg, _, _ = _record_at(data, resume, parser)
    return next_time < time - MAX_BACKSTEP_S


def _resync(data: mmap.mmap, start: int, parser: mavlink.MAVLink) -> int | None:
    """Offset of the next record that decodes with a valid CRC, or None."""
    for match in _MAGIC.finditer(data, start + TIMESTAMP_BYTES):
        pos = match.start() - TIMESTAMP_BYTES
        _, msg, _, _ = _record_at(data, pos, parser)
        # Unknown message ids carry no checkable CRC, so they cannot anchor a resync.
        if msg is not None and not _is_unknown(msg):
            return pos
    return None


def _pack(msg: mavlink.MAVLink_message, system_id: int, component_id: int, seq: int, mavlink1: bool) -> bytes:
    packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    packer.seq = seq % 256
    try:
        return bytes(msg.pack(packer, force_mavlink1=mavlink1))
    except struct.error as exc:
        raise ValueError(f"{msg.get_type()}: a value does not fit its MAVLink field ({exc})") from None


def _scaled(value: float, scale: float, name: str) -> int:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return round(value * scale)


def encode_adsb_vehicle(icao: int, lat_deg: float, lon_deg: float, alt_msl_m: float | None, *,
                        heading_deg: float | None = None, speed_ms: float | None = None,
                        climb_ms: float | None = None, callsign: str = "", report_age_s: float = 0.0,
                        altitude_type: int = mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH,
                        emitter_type: int = mavlink.ADSB_EMITTER_TYPE_NO_INFO, squawk: int | None = None,
                        flags: int | None = None, system_id: int = 1, component_id: int = 1,
                        seq: int = 0, mavlink1: bool = False) -> bytes:
    """One ADSB_VEHICLE packet, as a ground station's ADS-B receiver sends it.

    icao: 24-bit ICAO address. lat_deg, lon_deg: WGS84 degrees. alt_msl_m:
    metres above mean sea level, None when unknown. heading_deg: course over
    ground, degrees true. speed_ms: horizontal ground speed, m/s. climb_ms:
    vertical speed, m/s, positive up. report_age_s: seconds since the
    aircraft was last heard (saturates at 255). callsign: up to 8 ASCII characters.

    By default the validity flags say exactly which of these were given
    (coordinates always; altitude, heading, velocity, vertical velocity,
    callsign, squawk when present); pass `flags` to set the bitmask yourself.
    """
    if flags is None:
        flags = mavlink.ADSB_FLAGS_VALID_COORDS
        flags |= mavlink.ADSB_FLAGS_VALID_ALTITUDE if alt_msl_m is not None else 0
        flags |= mavlink.ADSB_FLAGS_VALID_HEADING if heading_deg is not None else 0
        flags |= mavlink.ADSB_FLAGS_VALID_VELOCITY if speed_ms is not None else 0
        flags |= mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID if climb_ms is not None else 0
        flags |= mavlink.ADSB_FLAGS_VALID_CALLSIGN if callsign else 0
        flags |= mavlink.ADSB_FLAGS_VALID_SQUAWK if squawk is not None else 0
    if len(callsign) > 8 or not callsign.isascii():
        raise ValueError(f"callsign must be at most 8 ASCII characters, got {callsign!r}")
    msg = mavlink.MAVLink_adsb_vehicle_message(
        ICAO_address=icao,
        lat=_scaled(lat_deg, 1e7, "lat_deg"),
        lon=_scaled(lon_deg, 1e7, "lon_deg"),
        altitude_type=altitude_type,
        altitude=_scaled(alt_msl_m or 0.0, 1e3, "alt_msl_m"),
        heading=_scaled((heading_deg or 0.0) % 360.0, 100, "heading_deg") % 36000,
        hor_velocity=_scaled(speed_ms or 0.0, 100, "speed_ms"),
        ver_velocity=_scaled(climb_ms or 0.0, 100, "climb_ms"),
        callsign=callsign.encode("ascii"),
        emitter_type=emitter_type,
        tslc=min(_scaled(report_age_s, 1, "report_age_s"), 255),
        flags=flags,
        squawk=squawk or 0,
    )
    return _pack(msg, system_id, component_id, seq, mavlink1)


def encode_global_position_int(system_id: int, lat_deg: float, lon_deg: float, alt_msl_m: float,
                               velocity_enu_ms: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
                               relative_alt_m: float = 0.0, heading_deg: float | None = None,
                               time_boot_s: float = 0.0, component_id: int = 1, seq: int = 0,
                               mavlink1: bool = False) -> bytes:
    """One GLOBAL_POSITION_INT packet, as an autopilot with system id `system_id` sends it.

    lat_deg, lon_deg: WGS84 degrees. alt_msl_m: metres above mean sea level.
    velocity_enu_ms: (east, north, up) m/s, written as the message's NED
    centimetres per second. relative_alt_m: height above home, metres.
    heading_deg: vehicle yaw, degrees true, None when unknown.
    time_boot_s: seconds since the autopilot booted.
    """
    east, north, up = velocity_enu_ms
    msg = mavlink.MAVLink_global_position_int_message(
        time_boot_ms=_scaled(time_boot_s, 1e3, "time_boot_s"),
        lat=_scaled(lat_deg, 1e7, "lat_deg"),
        lon=_scaled(lon_deg, 1e7, "lon_deg"),
        alt=_scaled(alt_msl_m, 1e3, "alt_msl_m"),
        relative_alt=_scaled(relative_alt_m, 1e3, "relative_alt_m"),
        vx=_scaled(north, 100, "north velocity"),
        vy=_scaled(east, 100, "east velocity"),
        vz=_scaled(-up, 100, "up velocity"),
        # UINT16_MAX is the message's "heading unknown".
        hdg=65535 if heading_deg is None else _scaled(heading_deg % 360.0, 100, "heading_deg") % 36000,
    )
    return _pack(msg, system_id, component_id, seq, mavlink1)
