"""MAVLink 2 message signing on an input link: its key, and why a packet was refused.

A key file holds either 64 hex digits (the 32-byte secret itself) or a
passphrase, whose SHA-256 is the secret (MAVProxy's `signing setup`
convention), so the same file serves the ground station and the monitor. A
key file others can read is refused: a key anyone on the machine can read
signs nothing.

With `require_signed`, a link accepts only packets signed with its key, and
refuses the rest with their own reasons: "unsigned packet", "bad signature"
(the wrong key, or a forged one) and "signature replayed" (a correct
signature whose timestamp is not newer than the last one of its stream: a
recorded packet sent again). Without it, unsigned packets pass and signed
ones must still be right. COLLISION messages sent back on the link are
signed with the same key.
"""

from __future__ import annotations

import hashlib
import stat
import time as clock
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

# MAVLink signing timestamps count 10 µs units since 2015-01-01T00:00Z.
SIGNING_EPOCH = 1420070400
SIGNED_FLAG = mavlink.MAVLINK_IFLAG_SIGNED
SIGNATURE_BYTES = 6


def read_key(path: str | Path) -> bytes:
    """The 32-byte secret of a key file (ValueError, naming the file, when it cannot be used)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        text = path.read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read signing key file {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"signing key file {path} can be read by others (mode {stat.S_IMODE(mode):o}): "
                         f"chmod 600 {path}")
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode()).digest()


def link_signing(key: bytes, require_signed: bool, link_id: int = 0) -> mavlink.MAVLinkSigning:
    """Signing state for one link, shared by its parsers and its COLLISION packer."""
    signing = mavlink.MAVLinkSigning()
    signing.secret_key = key
    signing.link_id = link_id
    signing.sign_outgoing = True
    signing.timestamp = int((max(clock.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)
    if not require_signed:
        # pymavlink asks this of unsigned packets and also of signed ones whose signature failed,
        # which it has just counted in badsig_count: only the unsigned pass.
        bad_seen = [signing.badsig_count]

        def unsigned_only(_mav, _msg_id) -> bool:
            failed_signature = signing.badsig_count != bad_seen[0]
            bad_seen[0] = signing.badsig_count
            return not failed_signature

        signing.allow_unsigned_callback = unsigned_only
    return signing


def refusal(data: bytes, key: bytes) -> str:
    """Why a packet pymavlink refused as "Invalid signature" was refused."""
    if len(data) < 10 or data[0] != mavlink.PROTOCOL_MARKER_V2 or not data[2] & SIGNED_FLAG:
        return "unsigned packet"
    h = hashlib.sha256()
    h.update(key)
    h.update(bytes(data[:-SIGNATURE_BYTES]))
    if h.digest()[:SIGNATURE_BYTES] == bytes(data[-SIGNATURE_BYTES:]):
        return "signature replayed"
    return "bad signature"
