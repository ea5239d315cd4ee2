"""Signed links with real pymavlink signing on both sides, over a real UDP socket."""

from __future__ import annotations

import contextlib
import hashlib
import json
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config, geo
from utm_predict.alerts import AlertEvent
from utm_predict.config import Link
from utm_predict.core import AircraftId
from utm_predict.mavlink.collision import CollisionSink
from utm_predict.mavlink.signing import link_signing, signing_timestamp
from utm_predict.mavlink.source import MultiLinkSource
from utm_predict.rejects import Rejects

KEY = hashlib.sha256(b"correct horse battery staple").digest()
WRONG_KEY = hashlib.sha256(b"a forger's guess").digest()
YEAR_S = 365 * 86400.0
# Ticks (one each TICK_S) to wait for an expected message before a test gives up.
PATIENCE_TICKS = 20


def _key_file(tmp_path, text="correct horse battery staple", mode=0o600):
    path = tmp_path / "link.key"
    path.write_text(text + "\n")
    path.chmod(mode)
    return path


def _packer(key: bytes | None, system_id: int = 1) -> mavlink.MAVLink:
    packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
    if key is not None:
        packer.signing = link_signing(key, link_id=3)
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
def _signed_link(port: int, require_signed: bool, max_future_s: float = 60.0):
    """A live UDP link signed with KEY, its rejects, and a socket sending to it (and hearing back)."""
    url = f"udpin:127.0.0.1:{port}"
    rejects = Rejects()
    source = MultiLinkSource([url], rejects,
                             links={url: Link(sources=frozenset({"adsb"}), signing_key=KEY,
                                                   require_signed=require_signed, max_future_s=max_future_s)})
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.settimeout(5)
    sender.connect(("127.0.0.1", port))
    try:
        yield source, rejects, sender
    finally:
        sender.close()
        source.close()


def test_a_signed_link_takes_only_packets_signed_with_its_key_and_signs_its_collisions(free_port) -> None:
    with _signed_link(free_port(), require_signed=True) as (source, rejects, sender):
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
        pair = (AircraftId.adsb(0xA00001), AircraftId.adsb(0xA00002))
        sink.emit(AlertEvent(0.0, "raised", "caution", pair, 0.5, 30.0, 25.0, 400.0, 50.0, "cv", False, "abc",
                             ("light", "light")))
        checker = mavlink.MAVLink(None)
        checker.signing.secret_key = KEY  # and no unsigned packet allowed
        data, _ = sender.recvfrom(4096)
        msg = checker.parse_buffer(data)[0]
        assert msg.get_type() == "COLLISION" and data[2] & mavlink.MAVLINK_IFLAG_SIGNED


def test_without_require_signed_unsigned_packets_pass_and_bad_signatures_do_not(free_port) -> None:
    with _signed_link(free_port(), require_signed=False) as (source, rejects, sender):
        sender.send(_adsb(_packer(None), 0xB00001))
        sender.send(_adsb(_packer(hashlib.sha256(b"wrong").digest()), 0xB00002))
        sender.send(_adsb(_packer(KEY), 0xA00001))
        got = _receive(source, 2.0)
        assert sorted(m.ICAO_address for m in got) == [0xA00001, 0xB00001]
        assert rejects.counts["bad signature"] == 1 and "unsigned packet" not in rejects.counts


def _at(packer: mavlink.MAVLink, time_s: float, link_id: int = 3) -> mavlink.MAVLink:
    """`packer`, set to sign its next packet with the timestamp of Unix time `time_s` on `link_id`."""
    packer.signing.timestamp = signing_timestamp(time_s)
    packer.signing.link_id = link_id
    return packer


def _through(source: MultiLinkSource, last_icao: int) -> list[int]:
    """The ICAO addresses the source yields up to and including `last_icao`."""
    got, ticks = [], 0
    for _, msg, _ in source:
        if msg is None:
            ticks += 1
            assert ticks <= PATIENCE_TICKS, f"{last_icao:06X} never came; got {[f'{a:06X}' for a in got]}"
            continue
        got.append(msg.ICAO_address)
        if msg.ICAO_address == last_icao:
            return got


@pytest.mark.parametrize("forger_key, reason", [(WRONG_KEY, "bad signature"), (KEY, "signature from the future")])
def test_a_packet_a_year_ahead_under_the_real_ids_does_not_lock_out_the_real_sender(forger_key, reason,
                                                                                    free_port) -> None:
    # The forger copies the real sender's link id, system id and component id; once with a
    # wrong key (anyone can), once correctly signed (a leaked recording cannot be re-signed, but
    # a sender with a clock set a year ahead does the same). Neither moves the stream's timestamp.
    with _signed_link(free_port(), require_signed=True) as (source, rejects, sender):
        real = _packer(KEY)
        sender.send(_adsb(real, 0xA00001))
        assert _through(source, 0xA00001) == [0xA00001]
        sender.send(_adsb(_at(_packer(forger_key), time.time() + YEAR_S), 0xBAD001))
        for icao in (0xA00002, 0xA00003):
            sender.send(_adsb(real, icao))
        assert _through(source, 0xA00003) == [0xA00002, 0xA00003]
    assert rejects.counts == {reason: 1}


def test_forged_packets_sprayed_over_every_link_id_change_nothing(free_port) -> None:
    with _signed_link(free_port(), require_signed=True) as (source, rejects, sender):
        real = _packer(KEY)
        sender.send(_adsb(real, 0xA00001))
        assert _through(source, 0xA00001) == [0xA00001]
        forger = _packer(WRONG_KEY)
        for link_id in range(256):
            # The wall clock, and a year ahead: either would lock a stream if it were stored.
            sender.send(_adsb(_at(forger, time.time(), link_id), 0xBAD000 + link_id))
            sender.send(_adsb(_at(forger, time.time() + YEAR_S, link_id), 0xBAD100 + link_id))
        for icao in (0xA00002, 0xA00003):
            sender.send(_adsb(real, icao))
        assert _through(source, 0xA00003) == [0xA00002, 0xA00003]
    assert rejects.counts == {"bad signature": 512}


def test_the_future_margin_is_set_per_link_and_a_refused_packet_moves_no_stream(free_port) -> None:
    with _signed_link(free_port(), require_signed=True, max_future_s=10.0) as (source, rejects, sender):
        signer = _packer(KEY)
        sender.send(_adsb(_at(signer, time.time() + 60.0), 0xF00001))  # beyond the margin
        sender.send(_adsb(_at(signer, time.time() + 5.0), 0xA00001))  # within it
        sender.send(_adsb(_at(signer, time.time() + 6.0), 0xA00002))
        assert _through(source, 0xA00002) == [0xA00001, 0xA00002]
        assert rejects.counts == {"signature from the future": 1}


def test_old_signed_packets_are_replays_even_on_a_stream_not_heard_before(free_port) -> None:
    # Recorded before a restart, sent again: a stream the receiver has not heard yet may be at
    # most a minute behind its clock, as the signing spec says.
    with _signed_link(free_port(), require_signed=True) as (source, rejects, sender):
        signer = _packer(KEY)
        sender.send(_adsb(_at(signer, time.time() - 120.0, link_id=7), 0xBAD001))
        sender.send(_adsb(_at(signer, time.time() - 30.0, link_id=8), 0xA00001))
        sender.send(_adsb(_at(signer, time.time() - 31.0, link_id=8), 0xBAD002))  # behind its own stream
        sender.send(_adsb(_at(signer, time.time(), link_id=8), 0xA00002))
        assert _through(source, 0xA00002) == [0xA00001, 0xA00002]
        assert rejects.counts == {"signature replayed": 2}


def test_a_signed_packet_damaged_on_the_way_is_a_crc_error_not_a_forgery(free_port) -> None:
    with _signed_link(free_port(), require_signed=True) as (source, rejects, sender):
        damaged = bytearray(_adsb(_packer(KEY), 0xBAD001))
        damaged[20] ^= 0x10
        sender.send(bytes(damaged))
        sender.send(_adsb(_packer(KEY), 0xA00001))
        assert _through(source, 0xA00001) == [0xA00001]
        assert rejects.counts == {"crc": 1}


def test_max_future_s_is_read_per_link(tmp_path) -> None:
    key = _key_file(tmp_path)
    settings = tmp_path / "site.yaml"
    settings.write_text(f'links:\n  "udpin:127.0.0.1:14550": {{signing_key: "{key}", max_future_s: 5}}\n'
                        f'  "udpin:127.0.0.1:14551": {{signing_key: "{key}"}}\n')
    links = config.load(settings).links
    assert links["udpin:127.0.0.1:14550"].max_future_s == 5.0
    assert links["udpin:127.0.0.1:14551"].max_future_s == 60.0
    settings.write_text(f'links:\n  "udpin:127.0.0.1:14550": {{signing_key: "{key}", max_future_s: -1}}\n')
    with pytest.raises(config.ConfigError, match="max_future_s"):
        config.load(settings)


@pytest.mark.slow
def test_a_real_signed_pair_is_alerted_on_time_after_every_lock_out_attack(tmp_path, free_port, live_daemon) -> None:
    """`utm-predict run` on a signed link: a forged packet a year ahead under the real sender's ids,
    a correctly signed one a year ahead, and forgeries over all 256 link ids, then the real sender's
    head-on pair, which must be alerted before it loses separation."""
    cfg = config.load()
    frame = geo.LocalFrame(cfg.reference.lat, cfg.reference.lon, cfg.reference.elevation_m)
    gap_m, speed_ms = 3000.0, 100.0
    los_after_s = (gap_m - cfg.separation.horizontal_m) / (2 * speed_ms)
    port = free_port()
    url = f"udpin:127.0.0.1:{port}"
    settings = tmp_path / "site.yaml"
    settings.write_text(f'links:\n  "{url}": {{signing_key: "{_key_file(tmp_path)}", require_signed: true}}\n')
    alerts = tmp_path / "alerts.jsonl"
    daemon = live_daemon("--config", str(settings), "--connect", url, "--alerts", str(alerts), "--set", "predictor=cv")
    real = _packer(KEY)
    raised = None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        sender.connect(("127.0.0.1", port))
        try:
            sender.send(_adsb(_at(_packer(WRONG_KEY), time.time() + YEAR_S), 0xBAD001))
            sender.send(_adsb(_at(_packer(KEY), time.time() + YEAR_S), 0xBAD002))
            forger = _packer(WRONG_KEY)
            for link_id in range(256):
                sender.send(_adsb(_at(forger, time.time() + YEAR_S, link_id), 0xBAD100 + link_id))
            real.signing.timestamp = signing_timestamp(time.time())
            start = time.monotonic()
            while (elapsed := time.monotonic() - start) < los_after_s and raised is None:
                for icao, east, heading in ((0xA1B2C3, -gap_m / 2 + speed_ms * elapsed, 90.0),
                                            (0x4D2F10, gap_m / 2 - speed_ms * elapsed, 270.0)):
                    lat, lon, _ = frame.to_wgs84(np.array([east, 0.0, 0.0]))
                    msg = mavlink.MAVLink_adsb_vehicle_message(
                        icao, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 0, 1_000_000,
                        int(heading * 100), int(speed_ms * 100), 0, b"TEST", 1, 1,
                        mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
                        | mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY, 0)
                    sender.send(bytes(msg.pack(real)))
                lines = alerts.read_text().splitlines() if alerts.exists() else []
                raised = next((json.loads(line) for line in lines if '"raised"' in line), None)
                time.sleep(0.5)
        finally:
            err = daemon.stop()
    assert daemon.returncode == 0, err
    assert raised is not None and raised["aircraft"] == ["4D2F10", "A1B2C3"], err
    assert "signature from the future: 1" in err and "bad signature: 257" in err
    assert "signature replayed" not in err
