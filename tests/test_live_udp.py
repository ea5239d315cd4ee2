"""The live daemon on a real loopback UDP socket raises an alert before a real loss of separation."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from utm_predict import geo
from utm_predict.config import load

FLAGS = (mavutil.mavlink.ADSB_FLAGS_VALID_COORDS | mavutil.mavlink.ADSB_FLAGS_VALID_ALTITUDE
         | mavutil.mavlink.ADSB_FLAGS_VALID_HEADING | mavutil.mavlink.ADSB_FLAGS_VALID_VELOCITY)
SPEED_MS = 50.0
START_GAP_M = 3000.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _send_head_on_pair(link, frame: geo.LocalFrame, elapsed: float) -> None:
    """Two aircraft on one east-west line at 1,000 m MSL, closing at 2 × 50 m/s."""
    for icao, start_east, heading in ((0xA1B2C3, -START_GAP_M / 2, 90.0), (0x4D2F10, START_GAP_M / 2, 270.0)):
        east = start_east + (SPEED_MS if heading == 90.0 else -SPEED_MS) * elapsed
        lat, lon, _ = frame.to_wgs84(np.array([east, 0.0, 0.0]))
        link.mav.adsb_vehicle_send(icao, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 0,
                                   1_000_000, int(heading * 100), int(SPEED_MS * 100), 0, b"TEST",
                                   1, 1, FLAGS, 1200)


def test_live_daemon_raises_before_loss_of_separation(tmp_path: Path) -> None:
    cfg = load()
    frame = geo.LocalFrame(cfg.reference.lat, cfg.reference.lon, cfg.reference.elevation_m)
    los_after_s = (START_GAP_M - cfg.separation.horizontal_m) / (2 * SPEED_MS)
    port = _free_udp_port()
    alerts = tmp_path / "alerts.jsonl"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "utm_predict.cli", "run", "--connect", f"udpin:127.0.0.1:{port}",
         "--alerts", str(alerts), "--set", "predictor=cv"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    raised = None
    try:
        time.sleep(1.0)  # let the daemon bind its socket before the encounter starts
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < los_after_s:
            _send_head_on_pair(link, frame, elapsed)
            lines = alerts.read_text().splitlines() if alerts.exists() else []
            raised = next((json.loads(line) for line in lines if '"raised"' in line), None)
            if raised:
                break
            time.sleep(0.5)
        raised_at = time.monotonic() - start
    finally:
        daemon.send_signal(signal.SIGINT)
        out, err = daemon.communicate(timeout=20)
        link.close()
    assert daemon.returncode == 0, err
    assert raised is not None, f"no alert before the loss of separation at {los_after_s:.1f} s\n{err}"
    assert raised_at < los_after_s
    assert raised["aircraft"] == ["4D2F10", "A1B2C3"]
    assert raised["predictor"] == "cv"
    assert 0 < raised["time_to_los_s"] <= cfg.lookahead_s
    # The predicted loss of separation agrees with the true one within a few seconds.
    predicted_los = raised["time"] + raised["time_to_los_s"]
    true_los = time.time() - (time.monotonic() - start) + los_after_s
    assert abs(predicted_los - true_los) < 4.0


def test_live_daemon_on_two_links_alerts_two_low_uavs_sharing_a_system_id(tmp_path: Path) -> None:
    """Two UAVs, each system 1 on its own link, head-on at 40 m above the field: an alert names both."""
    cfg = load()
    frame = geo.LocalFrame(cfg.reference.lat, cfg.reference.lon, cfg.reference.elevation_m)
    speed, gap = 15.0, 500.0  # inside the 76.2 m UAS volume after (500 - 76) / 30 = 14 s
    ports = [_free_udp_port(), _free_udp_port()]
    alerts = tmp_path / "alerts.jsonl"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "utm_predict.cli", "run", "--connect", f"udpin:127.0.0.1:{ports[0]}",
         "--connect", f"udpin:127.0.0.1:{ports[1]}", "--alerts", str(alerts)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    links = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{p}", source_system=1, source_component=1)
             for p in ports]
    raised = None
    try:
        time.sleep(1.0)
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < (gap - cfg.separation_uas.horizontal_m) / (2 * speed):
            for link, sign in zip(links, (1.0, -1.0)):
                east = sign * (-gap / 2 + speed * elapsed)
                lat, lon, alt = frame.to_wgs84(np.array([east, 5.0 * sign, 40.0]))
                link.mav.global_position_int_send(int(elapsed * 1000), int(round(float(lat) * 1e7)),
                                                  int(round(float(lon) * 1e7)), int(round(float(alt) * 1000)),
                                                  40_000, 0, int(sign * speed * 100), 0, 65535)
            lines = alerts.read_text().splitlines() if alerts.exists() else []
            raised = next((json.loads(line) for line in lines if '"raised"' in line), None)
            if raised:
                break
            time.sleep(0.5)
    finally:
        daemon.send_signal(signal.SIGINT)
        out, err = daemon.communicate(timeout=30)
        for link in links:
            link.close()
    assert daemon.returncode == 0, err
    assert raised is not None, f"no alert before the loss of separation\n{err}"
    assert raised["aircraft"] == ["sys1", "sys1@2"] and raised["classes"] == ["uav", "uav"]
    assert raised["predictor"] == "cv" and not raised["current_los"]
