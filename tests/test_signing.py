"""Signed links with real pymavlink signing on both sides, over a real UDP socket."""

from __future__ import annotations

import contextlib
import hashlib
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config
from utm_predict.alerts import AlertEvent
from utm_predict.config import Link
from utm_predict.mavlink.collision import CollisionSink
from utm_predict.mavlink.signing import link_signing
from utm_predict.mavlink.source import MultiLinkSource
from utm_predict.rejects import Rejects
from tests.test_live_udp import _free_udp_port

KEY = hashlib.sha256(b"correct horse battery staple").digest()


def _key_file(tmp_path, text="correct horse battery staple", mode=0o600):
    path = tmp_path / "link.key"
    path.write_text(text + "\n")
    path.chmod(mode)
    return path


def _packer(key: bytes | None, system_id: int = 1) -> mavlink.MAVLink:
    packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
    if key is not None:
        packer.signing = link_signing(key, require_signed=True, link_id=3)
    return packer


def _adsb(packer: mavlink.MAVLink, icao: int) -> bytes:
    msg = mavlink.MAVLink_adsb_vehicle_message(icao, 407_745_480, -799_592_370, 0, 800_000, 0, 5000, 0, b"TEST", 0, 1,
                                               mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE, 0)
    return bytes(msg.pack(packer))


def _receive(source: MultiLinkSource, seconds: float) -> list:
    """Messages the source yields within `seconds` (ticks dropped)."""
    got, deadline = [], time.monotonic() + seconds
    for _, msg, _ in source:
        if msg is not None:
            got.append(msg)
        if time.monotonic() > deadline:
            break
    return got


def test_a_key_file_others_can_read_is_refused_naming_it(tmp_path) -> None:
    loose = _key_file(tmp_path, mode=0o644)
    settings = tmp_path / "site.yaml"
    settings.write_text(f'links:\n  "udpin:127.0.0.1:14550": {{signing_key: "{loose}", require_signed: true}}\n')
    with pytest.raises(config.ConfigError, match=r"can be read by others \(mode 644\): chmod 600"):
        config.load(settings)
    loose.chmod(0o600)
    link = config.load(settings).links["udpin:127.0.0.1:14550"]
    assert link.signing_key == KEY and link.require_signed  # a passphrase's SHA-256, as MAVProxy makes it
    assert KEY.hex() not in repr(link) and repr(KEY) not in repr(link)  # a logged config shows no secret


@contextlib.contextmanager
def _signed_link(require_signed: bool):
    """A live UDP link signed with KEY, its rejects, and a socket sending to it (and hearing back)."""
    port = _free_udp_port()
    url = f"udpin:127.0.0.1:{port}"
    rejects = Rejects()
    source = MultiLinkSource([url], rejects, links={url: Link(frozenset({"adsb"}), KEY, require_signed)})
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.settimeout(5)
    sender.connect(("127.0.0.1", port))
    try:
        yield source, rejects, sender
    finally:
        sender.close()
        source.close()


def test_a_signed_link_takes_only_packets_signed_with_its_key_and_signs_its_collisions() -> None:
    with _signed_link(require_signed=True) as (source, rejects, sender):
        signed = _packer(KEY)
        good = [_adsb(signed, 0xA00001 + k) for k in range(3)]
        for packet in good:
            sender.send(packet)
        sender.send(_adsb(_packer(None), 0xB00001))  # unsigned
        sender.send(_adsb(_packer(hashlib.sha256(b"wrong").digest(), system_id=2), 0xB00002))
        sender.send(good[0])  # recorded and sent again
        got = _receive(source, 2.0)
        assert sorted(m.ICAO_address for m in got) == [0xA00001, 0xA00002, 0xA00003]
        assert rejects.counts["unsigned packet"] == 1
        assert rejects.counts["bad signature"] == 1
        assert rejects.counts["signature replayed"] == 1

        # COLLISION back on the link carries the link's signature.
        sink = CollisionSink(config.load().alert_levels, source.links[0], close_link=False,
                             signing=source.links[0].signing)
        sink.emit(AlertEvent(0.0, "raised", "caution", ("A00001", "A00002"), 0.5, 30.0, 25.0, 400.0, 50.0,
                             "cv", False, "abc", ("light", "light")))
        checker = mavlink.MAVLink(None)
        checker.signing.secret_key = KEY  # and no unsigned packet allowed
        data, _ = sender.recvfrom(4096)
        msg = checker.parse_buffer(data)[0]
        assert msg.get_type() == "COLLISION" and data[2] & mavlink.MAVLINK_IFLAG_SIGNED


def test_without_require_signed_unsigned_packets_pass_and_bad_signatures_do_not() -> None:
    with _signed_link(require_signed=False) as (source, rejects, sender):
        sender.send(_adsb(_packer(None), 0xB00001))
        sender.send(_adsb(_packer(hashlib.sha256(b"wrong").digest()), 0xB00002))
        sender.send(_adsb(_packer(KEY), 0xA00001))
        got = _receive(source, 2.0)
        assert sorted(m.ICAO_address for m in got) == [0xA00001, 0xB00001]
        assert rejects.counts["bad signature"] == 1 and "unsigned packet" not in rejects.counts
