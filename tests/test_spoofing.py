"""Who may speak to the monitor: a forged stream cannot hide an aircraft; a link carries only its sources."""

from __future__ import annotations

import json

import pytest

from utm_predict import config, geo
from utm_predict.daemon import Daemon
from utm_predict.alerts import JsonlSink
from utm_predict.core import AircraftId
from utm_predict.mavlink.tlog import encode_global_position_int
from utm_predict.predict.registry import load_predictor
from reports import PARSER, T0, adsb

REAL, INTRUDER = 0xA1B2C3, 0x4D2F10


def test_a_forged_stream_under_a_real_address_does_not_hide_its_conflict(tmp_path) -> None:
    """Head-on at 100 m/s closing, 1 nmi apart after 21.5 s, and from 30 s before the real aircraft
    is heard, a stationary forged stream under its address 8 km away, all along."""
    cfg = config.load(overrides=["predictor=cv"])
    alerts_file = tmp_path / "alerts.jsonl"
    daemon = Daemon(cfg, load_predictor("cv"), sinks=[JsonlSink(str(alerts_file))])
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    gap, speed = 4000.0, 50.0
    for k in range(-30, 25):
        t = T0 + k
        daemon.handle(t, adsb(frame, REAL, 8000.0, 8000.0, speed_ms=0.0))  # the forgery, parked
        if k >= 0:
            daemon.handle(t + 0.3, adsb(frame, REAL, -gap / 2 + speed * k, 0.0, heading_deg=90.0, speed_ms=speed))
            daemon.handle(t + 0.5, adsb(frame, INTRUDER, gap / 2 - speed * k, 0.0, heading_deg=270.0,
                                         speed_ms=speed))
        if k == 21:
            raised_before_loss = [json.loads(line) for line in alerts_file.read_text().splitlines()
                                  if '"raised"' in line]
    daemon.finish()
    records = [json.loads(line) for line in alerts_file.read_text().splitlines()]
    conflicts = [r for r in records if r["event"] == "identity_conflict"]
    assert len(conflicts) == 1 and conflicts[0]["aircraft"] == ["A1B2C3", "A1B2C3~2"]
    assert conflicts[0]["apart_m"] > 5000
    # The real aircraft, tracked as the suspect twin, alerts against its intruder before they meet.
    assert [r["aircraft"] for r in raised_before_loss] == [["4D2F10", "A1B2C3~2"]]
    # Both tracks are live; the forged one is still where it was put.
    assert {str(t.aircraft_id) for t in daemon.tracks} == {"A1B2C3", "A1B2C3~2", "4D2F10"}
    assert abs(daemon.tracks.track(AircraftId.adsb(0xA1B2C3)).position[0] - 8000.0) < 50
    assert daemon.tracks.identity_conflicts_total == 1


def test_without_a_second_stream_a_real_jump_still_restarts_the_track() -> None:
    """One bad first fix, then the aircraft's true reports: one track, restarted where it is."""
    cfg = config.load(overrides=["predictor=cv"])
    daemon = Daemon(cfg, load_predictor("cv"), sinks=[])
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    daemon.handle(T0, adsb(frame, REAL, 8000.0, 8000.0, speed_ms=0.0))
    for k in range(1, 12):
        daemon.handle(T0 + k, adsb(frame, REAL, 50.0 * k, 0.0, heading_deg=90.0, speed_ms=50.0))
    assert [str(t.aircraft_id) for t in daemon.tracks] == ["A1B2C3"]
    assert abs(daemon.tracks.track(AircraftId.adsb(0xA1B2C3)).position[0] - 550.0) < 50
    assert daemon.tracks.identity_conflicts_total == 0


def test_a_link_reports_only_the_sources_it_may_carry() -> None:
    cfg = config.load(overrides=["predictor=cv"])
    daemon = Daemon(cfg, load_predictor("cv"), sinks=[])
    daemon.ingest.link_sources = [frozenset({"adsb"}), frozenset({"adsb", "own_uav"})]
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    lat, lon, alt = (float(v) for v in frame.to_wgs84([100.0, 0.0, 50.0]))
    uav = PARSER.decode(bytearray(encode_global_position_int(7, lat, lon, alt)))
    daemon.handle(T0, uav, 0)  # a UAV position on the ADS-B receiver's link
    assert daemon.rejects.counts["source not allowed on link"] == 1 and len(daemon.tracks) == 0
    daemon.handle(T0 + 1, uav, 1)
    daemon.handle(T0 + 1, adsb(frame, REAL, 0.0, 0.0), 0)
    assert sorted(str(t.aircraft_id) for t in daemon.tracks) == ["A1B2C3", "sys7@2"]


def test_link_settings_come_from_the_config_file_and_a_bad_source_is_named(tmp_path) -> None:
    import pytest

    good = tmp_path / "links.yaml"
    good.write_text('links:\n  "udpin:127.0.0.1:14550": {sources: [adsb]}\n')
    assert config.load(good).links["udpin:127.0.0.1:14550"].sources == frozenset({"adsb"})
    bad = tmp_path / "bad.yaml"
    bad.write_text('links:\n  "udpin:127.0.0.1:14550": {sources: [radar]}\n')
    with pytest.raises(config.ConfigError, match=r"links\['udpin:127.0.0.1:14550'\].sources"):
        config.load(bad)


@pytest.mark.slow
def test_the_default_listens_on_the_loopback_and_every_interface_is_a_warning(tmp_path, free_port) -> None:
    import os
    import signal
    import subprocess
    import sys

    assert config.load().connect == ("udpin:127.0.0.1:14550",)
    port = free_port()
    daemon = subprocess.Popen([sys.executable, "-m", "utm_predict.cli", "run", "--connect", f"udpin:0.0.0.0:{port}",
                               "--alerts", str(tmp_path / "a.jsonl"), "--set", "predictor=cv"],
                              stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = []
    while not any("listening on udpin" in line for line in lines):
        lines.append(daemon.stderr.readline())
        assert lines[-1], "the daemon stopped before listening"
    daemon.send_signal(signal.SIGINT)
    daemon.communicate(timeout=30)
    assert any("listening on every network interface" in line for line in lines)


def test_a_flood_from_one_sender_is_capped_and_the_others_still_get_through(tmp_path) -> None:
    """Replayed as `replay` reads a tlog: the caps act where the packets are read."""
    from utm_predict.mavlink import TlogWriter, encode_adsb_vehicle
    from utm_predict.mavlink.source import open_source

    cfg = config.load(overrides=["predictor=cv", "rate_caps.per_sender_per_s=50"])
    daemon = Daemon(cfg, load_predictor("cv"), sinks=[])
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    lat, lon, alt = (float(v) for v in frame.to_wgs84([3000.0, 0.0, 600.0]))
    flood = encode_adsb_vehicle(0xC00001, lat, lon, alt, heading_deg=90.0, speed_ms=50.0)  # system 1, 2,000 a second
    lat, lon, alt = (float(v) for v in frame.to_wgs84([100.0, 0.0, 50.0]))
    path = tmp_path / "flood.tlog"
    with TlogWriter(path) as tlog:
        for k in range(5):
            for n in range(2000):
                tlog.write(flood, T0 + k + n / 2000)
            tlog.write(encode_global_position_int(7, lat, lon + k * 1e-5, alt, seq=k), T0 + k + 0.9999)  # not the flood
    with open_source(str(path), daemon.rejects, caps=daemon.ingest.caps) as source:
        for time, msg in source:
            daemon.handle(time, msg)
    assert daemon.rejects.counts["rate cap: sender"] == 5 * (2000 - 50)
    assert "sys7" in {str(t.aircraft_id) for t in daemon.tracks}
    assert daemon.times.count >= 4
