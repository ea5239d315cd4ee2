"""The Ingest stage against hostile and odd input: nothing stops it, far-away and invented ids
cost nothing, and the daemon starts and stops cleanly whenever it is asked to."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config, geo
from utm_predict.alerts import JsonlSink
from utm_predict.daemon import Daemon
from utm_predict.ingest import MAX_REMEMBERED_IDS, Ingest
from utm_predict.predict.registry import load_predictor
from reports import PARSER, T0, adsb

REPO = Path(__file__).resolve().parents[1]
CFG = config.load(overrides=["predictor=cv"])
FRAME = geo.Site.from_reference(CFG.reference).local_frame()
GAP_M, SPEED_MS = 4000.0, 50.0  # head-on: 1 nmi apart after (4000 - 1852) / 100 = 21.5 s
LOSS_AFTER_S = (GAP_M - CFG.separation.horizontal_m) / (2 * SPEED_MS)


def _head_on(k: int) -> list:
    return [adsb(FRAME, 0xA1B2C3, -GAP_M / 2 + SPEED_MS * k, 0.0, heading_deg=90.0, speed_ms=SPEED_MS),
            adsb(FRAME, 0x4D2F10, GAP_M / 2 - SPEED_MS * k, 0.0, heading_deg=270.0, speed_ms=SPEED_MS)]


def _first_raised_s(alerts_file: Path) -> float | None:
    raised = [json.loads(line)["time"] for line in alerts_file.read_text().splitlines() if '"raised"' in line]
    return min(raised) - T0 if raised else None


def _wind(direction: float, speed: float):
    return PARSER.decode(bytearray(mavlink.MAVLink_wind_message(direction, speed, 0.0).pack(
        mavlink.MAVLink(None, srcSystem=1, srcComponent=1))))


def test_the_single_point_conversion_is_the_geodetic_one() -> None:
    rng = np.random.default_rng(0)
    lat = FRAME.lat + rng.uniform(-3, 3, 500)
    lon = FRAME.lon + rng.uniform(-3, 3, 500)
    alt = rng.uniform(-500, 15000, 500)
    exact = FRAME.to_enu(lat, lon, alt)
    fast = np.array([FRAME.point_to_enu(a, b, c) for a, b, c in zip(lat, lon, alt)])
    np.testing.assert_allclose(fast, exact, atol=1e-6)


@pytest.mark.parametrize("direction, speed", [(float("inf"), 5.0), (float("-inf"), 5.0), (float("nan"), 5.0),
                                              (3e38, 5.0), (90.0, float("inf")), (90.0, 1e38)])
def test_a_wind_message_with_impossible_fields_is_counted_and_the_pair_still_alerts(tmp_path, direction,
                                                                                    speed) -> None:
    alerts_file = tmp_path / "alerts.jsonl"
    daemon = Daemon(CFG, load_predictor("cv"), sinks=[JsonlSink(str(alerts_file))])
    for k in range(25):
        daemon.handle(T0 + k, _wind(direction, speed))
        for msg in _head_on(k):
            daemon.handle(T0 + k + 0.3, msg)
    daemon.finish()
    assert daemon.rejects.counts["wind_out_of_range"] == 25
    assert "internal error" not in daemon.rejects.counts
    assert np.allclose(daemon.cycle.frame_map.velocity_to_model(daemon.ingest.wind_ms), 0.0)
    assert _first_raised_s(alerts_file) < LOSS_AFTER_S


def test_an_exception_on_one_message_is_counted_logged_once_and_the_daemon_goes_on(tmp_path, caplog) -> None:
    """A message object that no decoder can read (a field of the wrong type, as software that builds
    messages by hand can pass on): counted as internal error, one traceback in the log, and the
    head-on pair beside it still alerted before it loses separation."""
    alerts_file = tmp_path / "alerts.jsonl"
    daemon = Daemon(CFG, load_predictor("cv"), sinks=[JsonlSink(str(alerts_file))])
    for k in range(25):
        broken = adsb(FRAME, 0x777777, 0.0, 0.0)
        broken.lat = "not a number"
        daemon.handle(T0 + k, broken)
        for msg in _head_on(k):
            daemon.handle(T0 + k + 0.3, msg)
    daemon.finish()
    assert daemon.rejects.counts["internal error"] == 25
    tracebacks = [r for r in caplog.records if r.exc_info and "ADSB_VEHICLE" in r.getMessage()]
    assert len(tracebacks) == 1
    assert _first_raised_s(alerts_file) < LOSS_AFTER_S


def test_reports_far_from_the_site_are_rejected_not_tracked() -> None:
    ingest = Ingest(CFG)
    far = adsb(FRAME, 0xABCDEF, 400_000.0, 0.0)
    near = adsb(FRAME, 0xABCDEE, 250_000.0, 0.0)
    assert ingest.receive(T0, far) is None
    assert ingest.receive(T0, near) is not None
    assert ingest.rejects.counts["outside_site_area"] == 1
    assert [str(t.aircraft_id) for t in ingest.tracks] == ["ABCDEE"]


@pytest.mark.slow
def test_a_replay_at_a_site_thousands_of_km_away_tracks_nothing_and_raises_nothing(tmp_path) -> None:
    """The shipped KBTP recordings replayed with the example site's config (in Europe)."""
    alerts_file = tmp_path / "alerts.jsonl"
    done = subprocess.run([sys.executable, "-m", "utm_predict.cli", "replay",
                           str(REPO / "replay_logs" / "encounter_7days1_g24.tlog"),
                           "--config", str(REPO / "config" / "example-site.yaml"), "--alerts", str(alerts_file)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "outside_site_area" in done.stdout and "aircraft tracked: 0" in done.stdout
    assert alerts_file.read_text() == ""


def test_invented_ids_from_one_sender_are_capped_after_its_burst() -> None:
    cfg = config.load(overrides=["predictor=cv", "rate_caps.new_ids_per_sender_per_s=10",
                                 "rate_caps.new_ids_burst=50", "tracking.max_aircraft=10000"])
    ingest = Ingest(cfg)
    rng = np.random.default_rng(1)
    for second in range(10):  # 333 new addresses a second, scattered around the field
        for n in range(333):
            east, north = rng.uniform(-20_000, 20_000, 2)
            ingest.receive(T0 + second + n / 333, adsb(FRAME, 0x100000 + second * 333 + n, east, north))
    # The burst, then 10 a second: at most 50 + 10 * 10 new tracks.
    assert len(ingest.tracks) <= 150
    assert ingest.rejects.counts["rate cap: new ids"] >= 3330 - 150
    # Another sender (the real receiver on another system id) still brings its aircraft.
    other = PARSER.decode(bytearray(_reencode(adsb(FRAME, 0xA1B2C3, 0.0, 0.0), system_id=7)))
    assert ingest.receive(T0 + 10.5, other) is not None


def _reencode(msg, system_id: int) -> bytes:
    return msg.pack(mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1))


def test_aircraft_seen_is_bounded_while_counting() -> None:
    cfg = config.load(overrides=["predictor=cv", "rate_caps.new_ids_burst=1000000",
                                 "tracking.max_aircraft=100"])
    ingest = Ingest(cfg)
    ingest._remember("A00000")
    for n in range(MAX_REMEMBERED_IDS + 10):
        ingest._remember(f"rid:{n}")
    assert ingest.aircraft_seen == MAX_REMEMBERED_IDS + 11
    assert len(ingest._seen) == MAX_REMEMBERED_IDS


def test_a_report_age_above_the_track_timeout_is_a_config_error() -> None:
    with pytest.raises(config.ConfigError, match="max_report_age_s"):
        config.load(overrides=["tracking.max_report_age_s=20", "tracking.drop_after_s=10"])


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_during_start_up_exits_cleanly(tmp_path, sig) -> None:
    """SIGINT or SIGTERM while the model loads: exit 0, no traceback."""
    daemon = subprocess.Popen([sys.executable, "-m", "utm_predict.cli", "run", "--connect", "udpin:127.0.0.1:0",
                               "--alerts", str(tmp_path / "alerts.jsonl")],
                              stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 120
    for line in daemon.stderr:
        if "starting: loading the gmrnet predictor" in line or time.monotonic() > deadline:
            break
    daemon.send_signal(sig)
    err = daemon.stderr.read()
    assert daemon.wait(timeout=120) == 0, err
    assert "stopped during start-up" in err and "Traceback" not in err
