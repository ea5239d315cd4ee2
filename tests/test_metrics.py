"""The live daemon's Prometheus endpoint, scraped over HTTP while it runs on a loopback UDP port."""

from __future__ import annotations

import re
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from utm_predict import config, geo
from utm_predict.mavlink import encode_adsb_vehicle, encode_global_position_int

CFG = config.load()
SAMPLE = re.compile(r'^(\w+)(?:\{(.*)\})? (\S+)$')


def parse_metrics(text: str) -> dict[tuple[str, tuple], float]:
    """(name, ((label, value), …)) → value, from the Prometheus text format."""
    figures = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, labels, value = SAMPLE.match(line).groups()
            pairs = tuple(re.findall(r'(\w+)="((?:[^"\\]|\\.)*)"', labels or ""))
            figures[(name, pairs)] = float(value)
    return figures


def scrape(port: int, timeout_s: float = 30.0) -> dict[tuple[str, tuple], float]:
    """The figures, waiting for the endpoint to come up."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
                assert response.headers["Content-Type"].startswith("text/plain; version=0.0.4")
                return parse_metrics(response.read().decode())
        except (urllib.error.URLError, ConnectionError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.mark.slow
def test_metrics_count_messages_rejects_tracks_and_predictor(tmp_path: Path, free_port, live_daemon) -> None:
    frame = geo.LocalFrame(CFG.reference.lat, CFG.reference.lon, CFG.reference.elevation_m)
    udp, http = free_port(), free_port(socket.SOCK_STREAM)
    daemon = live_daemon("--connect", f"udpin:127.0.0.1:{udp}", "--metrics-port", str(http),
                         "--alerts", str(tmp_path / "alerts.jsonl"), "--set", "predictor=cv")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        lat, lon, alt = (float(v) for v in frame.to_wgs84(np.array([2000.0, 0.0, 500.0])))
        for k in range(3):
            sender.sendto(encode_adsb_vehicle(0xA1B2C3, lat, lon + k * 1e-4, alt, heading_deg=90.0, speed_ms=8.5),
                          ("127.0.0.1", udp))
            sender.sendto(encode_global_position_int(7, lat + 0.01, lon, alt), ("127.0.0.1", udp))
            time.sleep(1.0)
        broken = bytearray(encode_adsb_vehicle(0x4D2F10, lat, lon, alt))
        broken[-1] ^= 0xFF  # CRC
        sender.sendto(bytes(broken), ("127.0.0.1", udp))
        sender.sendto(encode_adsb_vehicle(0x4D2F10, 95.0, lon, alt), ("127.0.0.1", udp))
        time.sleep(1.5)
        figures = scrape(http)
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(f"http://127.0.0.1:{http}/other", timeout=5)
    log = daemon.stop()
    assert daemon.returncode == 0, log

    assert figures[("utm_predict_messages_total", (("type", "ADSB_VEHICLE"),))] == 4
    assert figures[("utm_predict_messages_total", (("type", "GLOBAL_POSITION_INT"),))] == 3
    assert figures[("utm_predict_rejects_total", (("reason", "crc"),))] == 1
    assert figures[("utm_predict_rejects_total", (("reason", "latitude_out_of_range"),))] == 1
    assert figures[("utm_predict_aircraft_tracked", ())] == 2
    for aircraft in ("A1B2C3", "sys7"):  # still tracked, so heard within the drop time however late the scrape
        assert 0 <= figures[("utm_predict_track_report_age_seconds", (("aircraft", aircraft),))] \
            <= CFG.tracking.drop_after_s
    assert figures[("utm_predict_alerts_total", (("event", "raised"),))] == 0
    assert figures[("utm_predict_predictor_info", (("predictor", "cv"),))] == 1
    assert figures[("utm_predict_cycles_total", ())] >= 3
    p50 = figures[("utm_predict_cycle_duration_seconds", (("quantile", "0.5"),))]
    p99 = figures[("utm_predict_cycle_duration_seconds", (("quantile", "0.99"),))]
    assert 0 < p50 <= p99  # how long a cycle takes is the machine's pace, not a behaviour
