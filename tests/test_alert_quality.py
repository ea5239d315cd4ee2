"""Alert quality against the recorded positions: episodes, detection, lead time and false alerts, counted exactly."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from utm_predict import config, geo
from utm_predict.offline.alert_quality import score
from utm_predict.mavlink import TlogWriter, encode_adsb_vehicle, encode_global_position_int

CFG = config.load()  # 609.6 m / 76.2 m, lookahead 120 s; ground below 15 m/s and 60 m
FRAME = geo.LocalFrame(CFG.reference.lat, CFG.reference.lon, CFG.reference.elevation_m)
T0 = 1_767_225_600.0
SECONDS = 61
ALT_MSL = 1000.0
# A00001 and A00002 fly head-on along north 0 at 50 m/s each from ±2000 m: 4000 − 100 t apart,
# inside 609.6 m from t = 34 to t = 46. sys7 hovers 800 m north of where they meet (t = 40):
# inside 1.5 × the threshold of both around then, never inside it. A00003 flies 10 km away.
# A00004 and A00005 are parked 10 m apart on the field.
EPISODE = (T0 + 34, T0 + 46)
AIRBORNE_SECONDS = 4 * SECONDS


def _adsb(icao: int, east: float, north: float, up: float, heading: float, speed: float) -> bytes:
    lat, lon, alt = FRAME.to_wgs84(np.array([east, north, up]))
    return encode_adsb_vehicle(icao, float(lat), float(lon), float(alt), heading_deg=heading, speed_ms=speed,
                               climb_ms=0.0)


@pytest.fixture(scope="module")
def truth(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("truth") / "encounter.tlog"
    up = ALT_MSL - CFG.reference.elevation_m
    with TlogWriter(path) as tlog:
        for t in range(SECONDS):
            time = T0 + t
            tlog.write(_adsb(0xA00001, -2000.0 + 50.0 * t, 0.0, up, 90.0, 50.0), time)
            tlog.write(_adsb(0xA00002, 2000.0 - 50.0 * t, 0.0, up, 270.0, 50.0), time)
            tlog.write(_adsb(0xA00003, -2000.0 + 50.0 * t, 10_000.0, up, 90.0, 50.0), time)
            tlog.write(_adsb(0xA00004, 500.0, 500.0, 0.0, 0.0, 0.0), time)
            tlog.write(_adsb(0xA00005, 510.0, 500.0, 0.0, 0.0, 0.0), time)
            lat, lon, alt = FRAME.to_wgs84(np.array([0.0, 800.0, up]))
            tlog.write(encode_global_position_int(7, float(lat), float(lon), float(alt), relative_alt_m=up),
                       time + 0.25)
    return path


def _alert(t: float, event: str, a: str, b: str, level: str = "caution") -> dict:
    return {"time": T0 + t, "event": event, "level": level, "aircraft": [a, b]}


def test_episode_detection_lead_time_and_false_alerts(truth: Path, tmp_path: Path) -> None:
    alerts = [
        _alert(5, "raised", "A00001", "A00003"),  # never near: false
        _alert(10, "raised", "A00001", "A00002"),  # detects the episode 24 s ahead
        _alert(12, "raised", "A00004", "A00005"),  # two parked aircraft: false
        _alert(20, "cleared", "A00001", "A00003"),
        _alert(20, "raised", "A00002", "sys7"),  # within 1.5 × at t ≈ 32 … 48: not false
        _alert(50, "cleared", "A00001", "A00002"),
    ]
    path = tmp_path / "alerts.jsonl"
    path.write_text("".join(json.dumps(a) + "\n" for a in alerts))
    result = score(CFG, path, truth)

    assert [(e.aircraft, e.start, e.end) for e in result.episodes] == [(("A00001", "A00002"), *EPISODE)]
    assert result.detected == 1 and result.detection_rate == 1.0
    assert result.lead_time_median_s == 24.0 and result.lead_time_p10_s == 24.0
    assert [(a.aircraft, a.false_alert) for a in result.alerts] == [
        (("A00001", "A00003"), True), (("A00001", "A00002"), False), (("A00004", "A00005"), True),
        (("A00002", "sys7"), False)]
    assert result.alerts[1].cleared_at == T0 + 50
    assert result.false_alerts == 2
    assert result.flight_hours == pytest.approx(AIRBORNE_SECONDS / 3600)
    assert result.false_alerts_per_flight_hour == pytest.approx(2 / (AIRBORNE_SECONDS / 3600))


THREE_LEVELS = CFG.replaced(alert_levels=(
    config.AlertLevel(name="advisory", min_probability=0.4, max_time_to_los_s=60),
    config.AlertLevel(name="caution", min_probability=0.4, max_time_to_los_s=25),
    config.AlertLevel(name="warning", min_probability=0.96, max_time_to_los_s=10)))


def test_each_level_is_scored_from_when_the_alert_reached_it(truth: Path) -> None:
    alerts = [
        _alert(10, "raised", "A00001", "A00002", "advisory"),
        _alert(25, "updated", "A00001", "A00002", "caution"),
        _alert(30, "updated", "A00001", "A00002", "warning"),
        _alert(34, "loss", "A00001", "A00002", "warning"),
        _alert(50, "updated", "A00001", "A00002", "caution"),
        _alert(55, "cleared", "A00001", "A00002", "caution"),
        # Never near, and escalated to caution: false for advisory and caution, not for warning.
        _alert(20, "raised", "A00001", "A00003", "advisory"),
        _alert(22, "updated", "A00001", "A00003", "caution"),
        _alert(40, "cleared", "A00001", "A00003", "caution"),
    ]
    by_level = {name: score(THREE_LEVELS, alerts, truth, level=name) for name in ("advisory", "caution", "warning")}
    assert {name: s.lead_time_median_s for name, s in by_level.items()} == {
        "advisory": 24.0, "caution": 9.0, "warning": 4.0}
    assert {name: s.false_alerts for name, s in by_level.items()} == {"advisory": 1, "caution": 1, "warning": 0}
    assert [a.time for a in by_level["warning"].alerts] == [T0 + 30]
    assert by_level["warning"].alerts[0].cleared_at == T0 + 50  # it fell back to caution then
    # The recording holds reports in each of its 61 seconds.
    assert by_level["advisory"].recording_hours == pytest.approx(SECONDS / 3600)
    assert by_level["advisory"].false_alerts_per_recording_hour == pytest.approx(3600 / SECONDS)
    whole = score(THREE_LEVELS, alerts, truth)
    assert whole.lead_time_median_s == 24.0 and whole.false_alerts == 1
    with pytest.raises(ValueError, match="no alert level 'alarm'"):
        score(THREE_LEVELS, alerts, truth, level="alarm")


def test_an_alert_raised_straight_at_a_severe_level_counts_for_the_lower_ones(truth: Path) -> None:
    alerts = [_alert(31, "raised", "A00001", "A00002", "warning")]
    leads = [score(THREE_LEVELS, alerts, truth, level=name).lead_time_median_s
             for name in ("advisory", "caution", "warning")]
    assert leads == [3.0, 3.0, 3.0]


@pytest.mark.parametrize("raised, cleared, lead", [
    (33, None, 1.0),  # one second ahead
    (34, None, None),  # raised as the episode began: not before it
    (10, 30, None),  # cleared before the episode began
    (10, 34, None),  # cleared at its first second
    (10, 35, 24.0),  # still active when it began
])
def test_detection_needs_an_alert_raised_before_and_still_active(truth: Path, raised, cleared, lead) -> None:
    alerts = [_alert(raised, "raised", "A00002", "A00001")]  # an unsorted pair is the same pair
    if cleared is not None:
        alerts.append(_alert(cleared, "cleared", "A00001", "A00002"))
    (episode,) = score(CFG, alerts, truth).episodes
    assert episode.lead_time_s == lead


def test_false_alert_window_is_the_lookahead(truth: Path) -> None:
    alerts = [_alert(0, "raised", "A00002", "sys7")]  # near from t = 32 on
    assert score(CFG, alerts, truth).false_alerts == 0
    assert score(config.load(overrides=["lookahead_s=20"]), alerts, truth).false_alerts == 1


def test_no_alerts_misses_every_episode_and_thresholds_come_from_the_config(truth: Path) -> None:
    result = score(CFG, [], truth)
    assert result.detected == 0 and result.detection_rate == 0.0 and math.isnan(result.lead_time_median_s)
    # With a 900 m horizontal threshold sys7 (800 m at closest) loses separation with both jets.
    wide = score(config.load(overrides=["separation.horizontal_m=900"]), [], truth)
    assert sorted(e.aircraft for e in wide.episodes) == [("A00001", "A00002"), ("A00001", "sys7"), ("A00002", "sys7")]


@pytest.mark.slow
def test_cli_prints_the_table_and_writes_json(truth: Path, tmp_path: Path) -> None:
    alerts = tmp_path / "alerts.jsonl"
    alerts.write_text(json.dumps(_alert(10, "raised", "A00001", "A00002")) + "\n")
    out = tmp_path / "score.json"
    result = subprocess.run([sys.executable, "-m", "utm_predict.cli", "score-alerts", "--alerts", str(alerts),
                             "--truth", str(truth), "--json", str(out)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "loss of separation episodes" in result.stdout
    figures = json.loads(out.read_text())
    assert figures["episodes"] == 1 and figures["detected"] == 1 and figures["lead_time_median_s"] == 24.0
    assert figures["false_alerts"] == 0 and figures["episode_list"][0]["aircraft"] == ["A00001", "A00002"]


def test_an_empty_recording_has_no_episode_and_every_alert_is_false(tmp_path: Path) -> None:
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    result = score(CFG, [_alert(0, "raised", "A00001", "A00002")], empty)
    assert result.episodes == () and result.false_alerts == 1 and result.flight_hours == 0.0
    assert math.isnan(result.detection_rate) and math.isnan(result.false_alerts_per_flight_hour)
